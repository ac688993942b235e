"""Declared faults of a run, in sim time: `arbiter-down@20s:3s` makes the arbiter unreachable for 3 sim seconds."""

from __future__ import annotations

import re
from dataclasses import dataclass

_FAULT = re.compile(r"^(?P<kind>arbiter-down)@(?P<start>\d+(?:\.\d+)?)s:(?P<length>\d+(?:\.\d+)?)s$")
KINDS = ("arbiter-down",)


class FaultSpecError(ValueError):
    """A fault schedule that cannot be read; the message names the entry."""


@dataclass(frozen=True)
class Outage:
    """The arbiter is unreachable from sim time `start_s` for `length_s` (steps [first, end) on the run's grid)."""

    start_s: float
    length_s: float

    def steps(self, dt_s: float) -> range:
        first = round(self.start_s / dt_s)
        return range(first, first + round(self.length_s / dt_s))


@dataclass(frozen=True)
class FaultPlan:
    """Every declared outage of a run; the same plan and seed give the same run, byte for byte."""

    outages: tuple[Outage, ...] = ()
    text: str = ""  # as it was given (what the run's manifest records)

    def arbiter_down(self, step: int, dt_s: float) -> bool:
        return any(step in o.steps(dt_s) for o in self.outages)

    def __bool__(self) -> bool:
        return bool(self.outages)


def parse_faults(text: str) -> FaultPlan:
    """`"arbiter-down@20s:3s,arbiter-down@40.5s:1s"` -> FaultPlan; "" -> no faults; FaultSpecError otherwise."""
    outages: list[Outage] = []
    for position, entry in enumerate((e.strip() for e in text.split(",")), start=1):
        if not entry:
            continue
        match = _FAULT.match(entry)
        if match is None:
            raise FaultSpecError(
                f"entry {position} {entry!r} is not KIND@STARTs:LENGTHs (kinds: {', '.join(KINDS)}; "
                "e.g. arbiter-down@20s:3s)"
            )
        length = float(match["length"])
        if length <= 0:
            raise FaultSpecError(f"entry {position} {entry!r} lasts no time")
        outages.append(Outage(float(match["start"]), length))
    return FaultPlan(tuple(outages), text.strip() if outages else "")
