"""The declared fault plan: its syntax, its steps on the run's grid, and the setting that refuses a bad one."""

from __future__ import annotations

import pytest
from pydantic import ValidationError
from sim_conductor.domain.faults import FaultSpecError, Outage, parse_faults
from sim_conductor.settings import ConductorSettings


def test_an_outage_covers_its_sim_seconds_on_the_step_grid():
    plan = parse_faults("arbiter-down@20s:3s")
    assert plan.outages == (Outage(20.0, 3.0),) and plan.text == "arbiter-down@20s:3s"
    assert [s for s in range(400) if plan.arbiter_down(s, 0.1)] == list(range(200, 230))


def test_several_outages_and_no_outage():
    plan = parse_faults("arbiter-down@1s:0.5s, arbiter-down@2.5s:0.2s")
    assert [s for s in range(40) if plan.arbiter_down(s, 0.1)] == [10, 11, 12, 13, 14, 25, 26]
    assert not parse_faults("") and not parse_faults("").arbiter_down(0, 0.1)


@pytest.mark.parametrize("bad", ["arbiter-down@20:3s", "router-down@1s:1s", "arbiter-down@1s:0s", "x"])
def test_a_fault_that_cannot_be_read_is_refused_naming_the_entry(bad):
    with pytest.raises(FaultSpecError, match="entry 1"):
        parse_faults(bad)


def test_the_conductor_setting_refuses_a_bad_fault(monkeypatch):
    monkeypatch.setenv("CONDUCTOR_FAULT", "arbiter-down@soon")
    with pytest.raises(ValidationError, match="fault"):
        ConductorSettings()
