"""The step desk: which held request belongs to which run and step, and when one is refused (no Zenoh, no clock)."""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass
from typing import Generic, TypeVar

from mindcavs_proto import IntentRequest, Tick

from .admission import (
    DUPLICATE,
    STEPS_AHEAD_ON_ARRIVAL,
    TOO_MANY_HELD,
    UNKNOWN_RUN,
    UNLISTED_RATE,
    Refusal,
    RunAdmission,
    UnlistedBudget,
    key_mismatch,
    step_outside_window,
)

H = TypeVar("H")  # the adapter's reply handle (a Zenoh query in the node, anything in tests): never looked into


@dataclass(frozen=True)
class Held(Generic[H]):
    """A request waiting at the desk, with the handle its answer goes to."""

    handle: H
    request: IntentRequest
    received_s: float  # monotonic time at arrival (the adapter's clock)
    key_vehicle_id: str | None = None  # the vehicle id of the key it was sent on (None: not checked)


@dataclass(frozen=True)
class Refuse(Generic[H]):
    """Answer `held` with an error reply (`code`): no decision is made and nothing is audited."""

    held: Held[H]
    code: str  # malformed_request | unknown_run | refused
    message: str
    reason: str = ""  # the refusal counter (`admission` reasons); empty: not counted

    @classmethod
    def of(cls, held: Held[H], refusal: Refusal) -> Refuse[H]:
        return cls(held, refusal.code, refusal.message, refusal.reason)


@dataclass(frozen=True)
class Reject(Generic[H]):
    """NACK `held` without arbitrating it (a decision of the arbiter itself, audited like any other)."""

    held: Held[H]
    reason: str
    decided_step: int


@dataclass(frozen=True)
class Decide(Generic[H]):
    """Decide this batch (the requests a tick listed, in the tick's order) at `decided_step`."""

    decided_step: int
    batch: tuple[Held[H], ...]


@dataclass(frozen=True)
class Drop(Generic[H]):
    """Answer nothing: the request was lost in a declared outage (the arbiter was unreachable when it was sent)."""

    held: Held[H]


@dataclass(frozen=True)
class Report:
    """Something the adapter should log."""

    level: int  # a `logging` level
    message: str


@dataclass(frozen=True)
class Collect:
    """A tick closed a step: wait up to `wait_s` for the listed requests not held yet, then call `collected`."""

    tick: Tick
    request_ids: tuple[str, ...]
    wait_s: float


Action = Refuse[H] | Reject[H] | Decide[H] | Drop[H] | Report

RUN_CHANGED = "the run ended before the request was decided"
RUN_FINAL = "the run ended (final tick) before the request was listed by a tick"
MAX_HELD_PER_VEHICLE = 8  # an agent has at most two requests in flight; more is a flood
MAX_EARLY = 256  # requests of runs not started yet, all vehicles together


class StepDesk(Generic[H]):
    """The arbiter's batch protocol: holds each request until a tick lists it, and tells the adapter what to do.

    A request of the current run is held until a tick lists it; one of a run not started yet waits (`early`)
    for that run's first tick; one of a run that is over is refused. A listed request that has not arrived is
    waited for (bounded), and if it comes after its batch was decided it is rejected as late (`missed`). Requests
    of steps before the first tick this process saw were sent to a previous process (a restart): they are not
    waited for. Pure: every method takes the time it needs and returns the actions, in the order to do them.
    """

    def __init__(
        self,
        *,
        batch_wait_s: float,
        unknown_run_wait_s: float,
        unlisted_timeout_s: float,
        expiry_scan_interval_s: float,
        unlisted_budget: UnlistedBudget | None = None,
    ) -> None:
        self.batch_wait_s = batch_wait_s
        self.unknown_run_wait_s = unknown_run_wait_s
        self.unlisted_timeout_s = unlisted_timeout_s
        self.expiry_scan_interval_s = expiry_scan_interval_s
        self.unlisted_budget = unlisted_budget or UnlistedBudget()
        self.admission: RunAdmission | None = None  # what the current run admits (None: no check)
        self._clock_known = False  # a tick (or a journal) said which step the run is at
        self.run_id: str | None = None
        self._held: dict[str, Held[H]] = {}  # requests of the current run, by request id
        self._held_of: Counter[str] = Counter()  # how many of them each vehicle has
        self._early: dict[str, Held[H]] = {}  # requests of a run whose first tick has not been seen (yet)
        self._missed: dict[str, int] = {}  # listed by a tick but absent when the batch was decided -> step
        self._lost: set[str] = set()  # listed by a tick of a declared outage and not held: dropped if they come
        self._seen_runs: set[str] = set()
        self._warned_runs: set[str] = set()  # unknown runs whose ticks were reported once
        self._next_expiry_scan_s = 0.0
        self.last_step = 0
        # First step of the current run this process saw a tick of: requests of earlier steps were sent to a
        # previous process (or to nobody); a tick listing them is not waited on (they will never come).
        self.first_step: int | None = None

    @property
    def held(self) -> tuple[Held[H], ...]:
        return tuple(self._held.values())

    @property
    def early(self) -> tuple[Held[H], ...]:
        return tuple(self._early.values())

    def resume(self, run_id: str, last_step: int, admission: RunAdmission | None = None) -> None:
        """Continue a run a previous process was serving (its journal said so); its first tick here is unknown."""
        self.run_id = run_id
        self._seen_runs.add(run_id)
        self.last_step = last_step
        self.admission = admission

    # --- what arrives ----------------------------------------------------------------------------

    def receive(self, held: Held[H]) -> list[Action[H]]:
        """A decoded request arrived: hold it, or refuse or reject it at once."""
        request = held.request
        if request.request_id in self._held or request.request_id in self._early:
            return [Refuse(held, "malformed_request", f"duplicate request id {request.request_id!r}", DUPLICATE)]
        if (refusal := key_mismatch(request, held.key_vehicle_id)) is not None:
            return [Refuse.of(held, refusal)]
        if request.run_id == self.run_id:
            if request.request_id in self._lost:
                self._lost.discard(request.request_id)
                return [Drop(held)]
            if request.request_id in self._missed:
                step = self._missed.pop(request.request_id)
                return [Reject(held, f"arrived after its batch was decided at step {step}", self.last_step)]
            return self._hold(held)
        if request.run_id in self._seen_runs:
            return [Refuse(held, "unknown_run", f"run {request.run_id!r} is over", UNKNOWN_RUN)]
        if len(self._early) >= MAX_EARLY:
            return [Refuse(held, "refused", f"{MAX_EARLY} requests of runs not started yet are waiting", TOO_MANY_HELD)]
        self._early[request.request_id] = held
        return []

    def _hold(self, held: Held[H]) -> list[Action[H]]:
        """Hold a request of the current run, unless the run does not admit it (vehicle, class, step, count)."""
        request = held.request
        refusal = self.admission.refusal(request) if self.admission is not None else None
        if refusal is None and self._clock_known:
            refusal = step_outside_window(request, self.last_step, ahead=STEPS_AHEAD_ON_ARRIVAL)
        if refusal is not None:
            return [Refuse.of(held, refusal)]
        if self._held_of[request.vehicle_id] >= MAX_HELD_PER_VEHICLE:
            return [Refuse(
                held, "refused", f"{MAX_HELD_PER_VEHICLE} requests of {request.vehicle_id!r} are already waiting",
                TOO_MANY_HELD,
            )]
        self._held[request.request_id] = held
        self._held_of[request.vehicle_id] += 1
        return []

    def _release(self, request_id: str) -> Held[H]:
        held = self._held.pop(request_id)
        self._held_of[held.request.vehicle_id] -= 1
        if not self._held_of[held.request.vehicle_id]:
            del self._held_of[held.request.vehicle_id]
        return held

    def start_run(self, run_id: str, step: int, admission: RunAdmission | None = None) -> list[Action[H]]:
        """A tick starts a new run (call before the arbiter starts it): the old run's held requests are rejected.

        The requests of the new run that came early are admitted now, as if they arrived at this tick.
        """
        actions: list[Action[H]] = self._reject_all_held(RUN_CHANGED)
        self.run_id = run_id
        self._seen_runs.add(run_id)
        self._missed.clear()
        self._lost.clear()
        self.first_step = step
        self.last_step = step
        self._clock_known = True
        self.admission = admission
        self.unlisted_budget.reset()
        for request_id in [r for r, h in self._early.items() if h.request.run_id == run_id]:
            actions.extend(self._hold(self._early.pop(request_id)))
        return actions

    def tick(self, tick: Tick, current: bool) -> list[Action[H] | Collect]:
        """A tick arrived (`current`: it is of the arbiter's run). A `Collect` is followed by `collected`."""
        if not current:
            return self._unknown_tick(tick)
        if self.first_step is None:
            self.first_step = tick.step
        self.last_step = tick.step
        self._clock_known = True
        if tick.requests_closed and tick.arbiter_unreachable:
            return self._lose(tick) + self._end_if_final(tick)
        if tick.requests_closed:
            # Requests of step k are sent after Tick(k): if this process never saw Tick(k), those it lacks went
            # to a previous process or to nobody (a restart), and waiting for them would only stall the run.
            wait = self.first_step <= tick.step - 1
            return [Collect(tick, tick.requests_closed, self.batch_wait_s if wait else 0.0)]
        return self._end_if_final(tick)

    def _lose(self, tick: Tick) -> list[Action[H]]:
        """A tick of a declared outage closes a batch: the arbiter was unreachable, so none of it is decided.

        What is held of it is dropped unanswered, what comes later too: the same whatever arrived when.
        """
        actions: list[Action[H]] = []
        for request_id in dict.fromkeys(tick.requests_closed):
            if request_id in self._held:
                actions.append(Drop(self._release(request_id)))
            else:
                self._lost.add(request_id)
        return actions

    def missing(self, collect: Collect) -> list[str]:
        """The requests `collect` lists that are not held (still in flight, or never coming)."""
        return [r for r in collect.request_ids if r not in self._held]

    def collected(self, collect: Collect) -> list[Action[H]]:
        """The wait of `collect` is over: decide what is held of it; the absent ones become late if they come."""
        actions: list[Action[H]] = []
        missing = self.missing(collect)
        if missing and collect.wait_s == 0.0:
            actions.append(Report(
                logging.INFO,
                f"{len(missing)} request(s) listed for a step this process did not see open (restart): "
                "not waiting for them",
            ))
        elif missing:
            actions.extend(
                Report(logging.WARNING, f"request {r} listed by the tick never arrived within {collect.wait_s:.1f} s")
                for r in missing
            )
        for request_id in missing:
            self._missed[request_id] = self.last_step
        listed = [self._release(r) for r in dict.fromkeys(collect.request_ids) if r in self._held]
        # Tick(k + 1) lists the requests of step k: a listed request far from k is no request of this batch
        # (and its step would size what the decision allocates).
        refused = {id(h): r for h in listed if (r := step_outside_window(h.request, collect.tick.step - 1))}
        actions.extend(Refuse.of(h, refused[id(h)]) for h in listed if id(h) in refused)
        batch = tuple(h for h in listed if id(h) not in refused)
        if batch:
            actions.append(Decide(collect.tick.step, batch))
        return actions + self._end_if_final(collect.tick)

    def expire(self, now_s: float) -> list[Action[H]]:
        """Refuse early requests whose run never started, reject held ones no tick listed in time.

        Looks at most every `expiry_scan_interval_s`: the scan is O(held), and a batch of 200 requests arriving
        one by one would otherwise scan 20 000 times; the timeouts are seconds, so a scan interval late is nothing.
        """
        if now_s < self._next_expiry_scan_s:
            return []
        self._next_expiry_scan_s = now_s + self.expiry_scan_interval_s
        actions: list[Action[H]] = []
        for request_id, held in list(self._early.items()):
            if now_s - held.received_s > self.unknown_run_wait_s:
                del self._early[request_id]
                actions.append(Refuse(
                    held, "unknown_run", f"no run {held.request.run_id!r} is known to this arbiter", UNKNOWN_RUN
                ))
        for request_id, held in list(self._held.items()):
            if now_s - held.received_s > self.unlisted_timeout_s:
                self._release(request_id)
                actions.append(
                    self._unlisted(held, f"no tick listed the request within {self.unlisted_timeout_s:.1f} s")
                )
        return actions

    def _unlisted(self, held: Held[H], reason: str) -> Reject[H] | Refuse[H]:
        """A NACK (sealed) for a request no tick listed, within its vehicle's budget; else an error reply only."""
        if self.unlisted_budget.take(held.request.vehicle_id, self.last_step):
            return Reject(held, reason, self.last_step)
        return Refuse(held, "refused", f"{reason} (not audited: over the vehicle's budget of unlisted requests)",
                      UNLISTED_RATE)

    def close(self) -> list[Held[H]]:
        """Everything still waiting (shutdown): the desk forgets it, the adapter answers it."""
        waiting = [*self._held.values(), *self._early.values()]
        self._held.clear()
        self._held_of.clear()
        self._early.clear()
        return waiting

    # --- helpers ---------------------------------------------------------------------------------

    def _end_if_final(self, tick: Tick) -> list[Action[H]]:
        return self._reject_all_held(RUN_FINAL) if tick.final else []

    def _reject_all_held(self, reason: str) -> list[Action[H]]:
        actions: list[Action[H]] = [self._unlisted(held, reason) for held in self._held.values()]
        self._held.clear()
        self._held_of.clear()
        return actions

    def _unknown_tick(self, tick: Tick) -> list[Action[H]]:
        if tick.run_id in self._seen_runs or tick.run_id in self._warned_runs:
            return [Report(logging.DEBUG, f"ignoring tick of run {tick.run_id!r} (not the current run)")]
        self._warned_runs.add(tick.run_id)
        return [Report(
            logging.WARNING,
            f"ticks of run {tick.run_id!r}, whose first tick (with the run's scenario, mode and seed) this arbiter "
            "never saw: its requests are answered unknown_run",
        )]
