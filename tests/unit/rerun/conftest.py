"""Fixtures of the Rerun unit tests: synthetic runs and a bridge writing into a temporary folder."""

from __future__ import annotations

from pathlib import Path

import pytest
from rerun_bridge.node import Bridge
from rerun_bridge.sink import SinkSpec
from rerun_bridge.synthetic import SyntheticRun, synthetic_run


class FakeClock:
    """A monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def s1_run() -> SyntheticRun:
    """S1 over 60 steps (ticks 0..60, the last final) with a PLAN for V1 and an ACK for V2."""
    return synthetic_run(60)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def make_bridge(tmp_path: Path, clock: FakeClock):
    """Build a bridge that saves into tmp_path/out; recordings still open are closed after the test."""
    bridges: list[Bridge] = []

    def _make(linger_s: float = 0.0) -> Bridge:
        bridge = Bridge(tmp_path / "out", SinkSpec("save"), linger_s=linger_s, clock=clock)
        bridges.append(bridge)
        return bridge

    yield _make
    for bridge in bridges:
        bridge.close_all()
