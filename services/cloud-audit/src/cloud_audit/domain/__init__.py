"""Pure core of cloud-audit (no Zenoh, no database): chain bookkeeping, verification, replay comparison, explain."""
