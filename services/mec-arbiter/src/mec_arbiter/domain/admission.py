"""Input admission of the arbiter: which requests are refused before the desk holds them, and refusal counts."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Protocol

from mindcavs_proto import IntentRequest, RunInfo
from mindcavs_proto.security import PERMISSION_EMERGENCY

# Refusal reasons (the counters of the arbiter's status); docs/security.md says what each guards against.
MALFORMED = "malformed"  # not a valid IntentRequest (strict types), too large
VEHICLE_MISMATCH = "vehicle_mismatch"  # body names another vehicle than the key it was sent on
STEP_OUTSIDE_WINDOW = "step_outside_window"  # `step` is not the step the current tick window expects
UNKNOWN_VEHICLE = "unknown_vehicle"  # the run's scenario has no such connected vehicle
EMERGENCY_NOT_PERMITTED = "emergency_not_permitted"  # emergency class claimed by a vehicle not permitted it
DUPLICATE = "duplicate"  # a request id already held
UNKNOWN_RUN = "unknown_run"  # a run that is over or never started
TOO_MANY_HELD = "too_many_held"  # more requests of one vehicle (or of unknown runs) waiting than any client needs
UNLISTED_RATE = "unlisted_rate"  # unlisted requests beyond the per-vehicle audit budget: answered, not sealed

# A request of step k is sent after Tick(k) and listed by Tick(k + 1); it may arrive a tick early (its Tick(k) is
# still queued here) or a little late. Anything further from the listing tick is no request of this run's clock.
STEPS_BEHIND = 2
STEPS_AHEAD = 1
# On arrival the last tick this process has seen can lag the vehicles' by several steps (its tick subscriber
# starved on a loaded machine: 5 steps measured), so a request ahead of it is held, not refused, up to this
# bound: refusing it would make a run's outcome depend on the machine's load. The tick that lists it applies
# the exact window above; held requests are capped per vehicle, and one no tick lists times out.
STEPS_AHEAD_ON_ARRIVAL = 600


class EmergencyPermission(Protocol):
    """Who may use the emergency priority class (the one port a certificate's permission replaces)."""

    def may_use_emergency(self, vehicle_id: str) -> bool: ...


@dataclass(frozen=True)
class ScenarioEmergencyPermission:
    """The vehicles the run's scenario declares emergency class (`priority_class = "emergency"`).

    Until vehicles carry certificates this is the only trustworthy statement of who is an emergency vehicle:
    the conductor's run info, which every participant sees on the run's first tick.
    """

    vehicle_ids: frozenset[str]

    @classmethod
    def of(cls, run: RunInfo) -> ScenarioEmergencyPermission:
        return cls(frozenset(v.vehicle_id for v in run.scenario.vehicles if v.priority_class == "emergency"))

    def may_use_emergency(self, vehicle_id: str) -> bool:
        return vehicle_id in self.vehicle_ids


class _PermissionRegistry(Protocol):
    def permits(self, subject: str, permission: str) -> bool: ...


@dataclass(frozen=True)
class CertificateEmergencyPermission:
    """The vehicles whose certificate (chained to the trust root, valid now) grants the emergency permission."""

    certificates: _PermissionRegistry

    def may_use_emergency(self, vehicle_id: str) -> bool:
        return self.certificates.permits(vehicle_id, PERMISSION_EMERGENCY)


@dataclass(frozen=True)
class Refusal:
    """Why a request is refused: the counter's reason, the error reply's code and a message for the client."""

    reason: str
    code: str  # ErrorReply code
    message: str


@dataclass(frozen=True)
class RunAdmission:
    """What a run admits: its scenario's connected vehicles, emergency class only where `permission` grants it."""

    vehicle_ids: frozenset[str]
    permission: EmergencyPermission

    @classmethod
    def of(cls, run: RunInfo, permission: EmergencyPermission | None = None) -> RunAdmission:
        ids = frozenset(run.scenario.connected_vehicle_ids)  # background traffic has no agent to ask
        return cls(ids, permission if permission is not None else ScenarioEmergencyPermission.of(run))

    def refusal(self, request: IntentRequest) -> Refusal | None:
        if request.vehicle_id not in self.vehicle_ids:
            return Refusal(UNKNOWN_VEHICLE, "refused", f"run {request.run_id!r} has no vehicle {request.vehicle_id!r}")
        if request.intent.priority_class == "emergency" and not self.permission.may_use_emergency(request.vehicle_id):
            return Refusal(
                EMERGENCY_NOT_PERMITTED, "refused",
                f"vehicle {request.vehicle_id!r} is not permitted the emergency priority class",
            )
        return None


def key_mismatch(request: IntentRequest, key_vehicle_id: str | None) -> Refusal | None:
    """A request must name the vehicle whose key it was sent on (`…/arbiter/request/<vehicle id>`)."""
    if key_vehicle_id is None or request.vehicle_id == key_vehicle_id:
        return None
    return Refusal(
        VEHICLE_MISMATCH, "refused",
        f"request sent on the key of {key_vehicle_id!r} names vehicle {request.vehicle_id!r}",
    )


def step_outside_window(request: IntentRequest, last_step: int, ahead: int = STEPS_AHEAD) -> Refusal | None:
    """`request.step` must lie in [last tick - STEPS_BEHIND, last tick + `ahead`]."""
    lo, hi = max(0, last_step - STEPS_BEHIND), last_step + ahead
    if lo <= request.step <= hi:
        return None
    return Refusal(
        STEP_OUTSIDE_WINDOW, "refused",
        f"request step {request.step} is outside the current tick window [{lo}, {hi}]",
    )


class Refusals:
    """Refusal counts by reason, and which (reason, offender) pairs were seen, so each is logged once.

    At most `max_offenders` pairs are remembered: a flood of made-up offenders cannot grow this without bound
    (the counts still grow, they are integers).
    """

    def __init__(self, max_offenders: int = 1024) -> None:
        self.counts: Counter[str] = Counter()
        self._seen: set[tuple[str, str]] = set()
        self._max_offenders = max_offenders
        self.forgotten = 0  # refusals of offenders beyond the memory (never logged individually)

    def count(self, reason: str, offender: str) -> bool:
        """Count one refusal; True if it is the first of this offender for this reason (log it then)."""
        self.counts[reason] += 1
        pair = (reason, offender)
        if pair in self._seen:
            return False
        if len(self._seen) >= self._max_offenders:
            self.forgotten += 1
            return self.forgotten == 1  # logged once: "too many offenders"
        self._seen.add(pair)
        return True

    def as_dict(self) -> dict[str, int]:
        return dict(sorted(self.counts.items()))


@dataclass
class UnlistedBudget:
    """Per-vehicle token bucket, in sim steps, of requests that no tick listed and are still sealed as NACKs.

    Such a request is no decision of the run; its NACK is audited so that a vehicle's lost request leaves a
    trace, but only `burst` of them per vehicle, refilled by one every `refill_steps` ticks. Beyond that the
    request is answered with an error reply (`unlisted_rate`), counted and not sealed: a flood of them cannot
    grow the real audit chain faster than burst + steps / refill_steps records per vehicle.
    """

    burst: int = 4
    refill_steps: int = 50

    def __post_init__(self) -> None:
        self._tokens: dict[str, tuple[float, int]] = {}  # vehicle -> (tokens, step of the last refill)

    def take(self, vehicle_id: str, step: int) -> bool:
        tokens, since = self._tokens.get(vehicle_id, (float(self.burst), step))
        tokens = min(float(self.burst), tokens + max(0, step - since) / self.refill_steps)
        if tokens < 1.0:
            self._tokens[vehicle_id] = (tokens, step)
            return False
        self._tokens[vehicle_id] = (tokens - 1.0, step)
        return True

    def reset(self) -> None:
        self._tokens.clear()
