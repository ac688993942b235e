"""MARL baseline tooling: the multi-agent environment, the DQN trainer and the evaluation loop.

A composition tool (DESIGN.md §2): it imports the conductor's world (`sim_conductor.domain`) and the vehicle
agent's perception and MARL policy (`vehicle_agent.domain`, `vehicle_agent.marl_policy`), which no service does.
"""
