"""The vehicle agent's pure core: perception, speed governor, planner, plan executor and policies (no Zenoh)."""
