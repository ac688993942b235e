"""Vehicle goals: structured form and the short English phrases users may write instead."""

from __future__ import annotations

import re
from typing import Annotated, Literal

from pydantic import Field

from .base import WireModel


class GoalPhraseError(ValueError):
    """A goal phrase that the parser does not understand."""


class ReachLaneGoal(WireModel):
    """Reach a lane: an explicit number (1 = leftmost) or the leftmost / rightmost lane."""

    kind: Literal["reach_lane"] = "reach_lane"
    lane: int | Literal["leftmost", "rightmost"]

    def target_lane(self, lanes_count: int) -> int:
        """The goal lane in paper numbering (1 = leftmost) on a road with `lanes_count` lanes."""
        if self.lane == "leftmost":
            return 1
        if self.lane == "rightmost":
            return lanes_count
        return int(self.lane)


class TakeExitGoal(WireModel):
    """Leave the highway by the exit on the given side within a deadline."""

    kind: Literal["take_exit"] = "take_exit"
    side: Literal["right"] = "right"
    within_s: float | None = Field(default=None, gt=0)


class KeepLaneGoal(WireModel):
    """Stay in the current lane at the current cruising speed."""

    kind: Literal["keep_lane"] = "keep_lane"


Goal = Annotated[ReachLaneGoal | TakeExitGoal | KeepLaneGoal, Field(discriminator="kind")]

_NUMBER = r"(\d+(?:\.\d+)?)"
_SECONDS = rf"{_NUMBER}\s*(?:s|sec|secs|second|seconds)"
_PHRASES: list[tuple[re.Pattern[str], object]] = [
    (re.compile(r"(?:keep|stay in|hold)\s+(?:the\s+|my\s+|current\s+|your\s+)?lane"), lambda m: KeepLaneGoal()),
    (
        re.compile(r"(?:move|change|go|merge)\s+(?:in)?to\s+the\s+(leftmost|rightmost)\s+lane"),
        lambda m: ReachLaneGoal(lane=m.group(1)),
    ),
    (
        re.compile(r"(?:move|change|go|merge)\s+(?:in)?to\s+lane\s+(\d+)"),
        lambda m: ReachLaneGoal(lane=int(m.group(1))),
    ),
    (
        re.compile(rf"take\s+the\s+(?:exit\s+on\s+the\s+right|right\s+exit|exit)(?:\s+within\s+{_SECONDS})?"),
        lambda m: TakeExitGoal(within_s=float(m.group(1)) if m.group(1) else None),
    ),
]

UNDERSTOOD_PHRASES = (
    "keep lane",
    "move to the rightmost lane",
    "move to the leftmost lane",
    "move to lane N",
    "take the exit on the right within N s",
)


def parse_goal_phrase(phrase: str) -> Goal:
    """Turn a short English goal ("move to the rightmost lane") into a structured goal.

    Raises GoalPhraseError naming the phrase and the forms that are understood.
    """
    normalized = " ".join(phrase.strip().lower().rstrip(".!").split())
    for pattern, build in _PHRASES:
        match = pattern.fullmatch(normalized)
        if match:
            return build(match)  # type: ignore[operator]
    raise GoalPhraseError(
        f"goal phrase {phrase!r} is not understood; understood forms: " + "; ".join(UNDERSTOOD_PHRASES)
    )


def coerce_goal(value: object) -> object:
    """Pydantic before-validator: accept a phrase string wherever a structured goal is expected."""
    if isinstance(value, str):
        return parse_goal_phrase(value)
    return value
