"""The paper's published Table I (CARLA, 10 runs each; mean ± std), used as a reference column."""

from __future__ import annotations

# {metric: {scenario: {mode: (mean, std)}}}; mode keys are ours (ia, fcfs, marl, mind).
PAPER_TABLE_I: dict[str, dict[str, dict[str, tuple[float, float]]]] = {
    "completion_time_s": {
        "S1": {"fcfs": (40.15, 3.30), "ia": (38.57, 2.70), "marl": (40.87, 5.23), "mind": (29.10, 1.17)},
        "S2": {"fcfs": (46.13, 7.53), "ia": (44.69, 5.25), "marl": (44.88, 5.46), "mind": (39.46, 4.84)},
        "S3": {"fcfs": (42.04, 5.67), "ia": (40.73, 4.71), "marl": (41.32, 8.64), "mind": (39.56, 2.49)},
    },
    "gap_violations": {
        "S1": {"fcfs": (0.30, 0.95), "ia": (0.20, 0.63), "marl": (0.40, 0.84), "mind": (0.00, 0.00)},
        "S2": {"fcfs": (0.20, 0.63), "ia": (0.20, 0.63), "marl": (0.20, 0.63), "mind": (0.20, 0.63)},
        "S3": {"fcfs": (1.20, 1.03), "ia": (1.60, 0.84), "marl": (1.00, 1.05), "mind": (0.20, 0.63)},
    },
    "unnecessary_braking": {
        "S1": {"fcfs": (1.10, 0.74), "ia": (1.40, 0.97), "marl": (1.50, 0.71), "mind": (0.00, 0.00)},
        "S2": {"fcfs": (0.30, 0.48), "ia": (1.70, 1.16), "marl": (1.50, 1.08), "mind": (0.40, 0.70)},
        "S3": {"fcfs": (1.30, 1.06), "ia": (1.60, 2.07), "marl": (0.90, 1.37), "mind": (0.60, 0.84)},
    },
}
