"""Pure core of the simulation conductor: world, goals and metrics (no zenoh, no rerun)."""
