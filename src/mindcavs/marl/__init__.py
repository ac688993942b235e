"""MARL baseline tooling: the multi-agent environment, the DQN trainer and the evaluation loop.

A composition tool (DESIGN.md §2): it uses the conductor's world and the vehicle agent's perception and MARL
policy in-process, through their public module APIs only (`sim_conductor.public`, `vehicle_agent.public`; see
docs/architecture.md), which no service does.
"""
