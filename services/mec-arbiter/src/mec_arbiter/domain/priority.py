"""Lexicographic priority of requests (paper §V-B): emergency class, then submission time, then vehicle id."""

from __future__ import annotations

from collections.abc import Iterable

from mindcavs_proto import IntentRequest


def priority_key(request: IntentRequest) -> tuple[int, float, str]:
    """Sort key: smaller is decided first. (0 if emergency else 1, submission sim time, vehicle id)."""
    return (0 if request.intent.priority_class == "emergency" else 1, request.sim_time_s, request.vehicle_id)


def in_priority_order(requests: Iterable[IntentRequest]) -> list[IntentRequest]:
    """Requests sorted by `priority_key`; the request id breaks a full tie so input order never matters."""
    return sorted(requests, key=lambda r: (priority_key(r), r.request_id))
