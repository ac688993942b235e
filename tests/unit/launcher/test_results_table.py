"""The run table `mindcavs run` prints: every column's header whole on an 80-column terminal."""

from __future__ import annotations

from rich.console import Console

from mindcavs.cli import results_table

RUN = {
    "run_id": "S4-mind-s7",
    "completed": True,
    "completion_time_s": 30.8,
    "gap_violations": 0,
    "unnecessary_braking": 0,
    "unnecessary_braking_windowed": 0,
    "decisions": {"ACK": 6, "PLAN": 8, "NACK": 12},
}


def test_the_table_keeps_every_header_whole_at_80_columns():
    console = Console(width=80, record=True)
    console.print(results_table([RUN]))
    text = console.export_text()
    assert "…" not in text  # nothing cut short
    for word in ("completed", "viol.", "ACK /", "PLAN /", "NACK"):
        assert word in text
    assert "6/8/12" in text and "30.8" in text
