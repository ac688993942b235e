"""POST /replay over a real Zenoh router, against a fake replay queryable standing in for the arbiter."""

from __future__ import annotations

from pathlib import Path

import anyio
import httpx
import pytest
import zenoh
from cloud_audit.api import create_app
from cloud_audit.replay import ArbiterReplayer
from cloud_audit.samples import sample_manifest, sample_records
from cloud_audit.store import AuditStore
from mindcavs_proto import AuditRecord, Keys, decode, make_decision
from mindcavs_proto.bus import open_session, reply, reply_error
from mindcavs_proto.settings import ZenohSettings

ADMIN = {"Authorization": "Bearer admin"}


def redecide(record: AuditRecord):
    """What an arbiter that reproduces its decisions answers."""
    fields = dict(
        request_id=record.request_id,
        run_id=record.run_id,
        vehicle_id=record.vehicle_id,
        mec_id=record.mec_id,
        decided_step=record.step,
        effective_step=record.effective_step,
        modelled_latency_s=0.335,
        rationale=record.rationale,
        reasoner=record.reasoner,
        verdict=record.verdict,
    )
    return make_decision(kind=record.kind, approved_plan=record.approved_plan, **fields)


class FakeArbiter:
    """A replay queryable on Keys.arbiter_replay(): decodes the AuditRecord, answers a Decision."""

    def __init__(self, session: zenoh.Session, keys: Keys, drift_seq: int | None = None, fail_seq: int | None = None):
        self.seen: list[int] = []
        self.drift_seq, self.fail_seq = drift_seq, fail_seq
        self.queryable = session.declare_queryable(keys.arbiter_replay(), self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        record = decode(AuditRecord, query.payload.to_bytes())
        self.seen.append(record.seq)
        if record.seq == self.fail_seq:
            reply_error(query, "internal_error", "cannot rebuild the context of this record")
            return
        decision = redecide(record)
        if record.seq == self.drift_seq:
            decision = decision.model_copy(update={"effective_step": decision.effective_step + 1})
        reply(query, decision)

    def close(self) -> None:
        self.queryable.undeclare()


def post_replay(store: AuditStore, replayer: ArbiterReplayer, run_id: str) -> httpx.Response:
    app = create_app(store, tokens={"admin": "admin"}, replayer=replayer)

    async def call() -> httpx.Response:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://audit.test") as client:
            return await client.post(f"/runs/{run_id}/replay", headers=ADMIN)

    return anyio.run(call)


@pytest.fixture
def run_store(tmp_path: Path):
    with AuditStore(f"sqlite:///{tmp_path / 'audit.sqlite'}") as store:
        store.upsert_run(sample_manifest("S2-mind-s0", scenario="S2"))
        store.append_records(sample_records("S2-mind-s0", 9))
        yield store


def test_replay_asks_the_arbiter_for_every_record_and_compares(
    run_store: AuditStore, zenoh_session, zenoh_settings: ZenohSettings
) -> None:
    keys = Keys(zenoh_settings.region)
    arbiter = FakeArbiter(zenoh_session, keys, drift_seq=4, fail_seq=7)
    try:
        with open_session(zenoh_settings) as session:
            response = post_replay(run_store, ArbiterReplayer(session, keys, timeout_s=5.0), "S2-mind-s0")
    finally:
        arbiter.close()

    assert response.status_code == 200, response.text
    body = response.json()
    assert (body["total"], body["matched"]) == (9, 7)
    assert arbiter.seen == list(range(9))
    drift, failure = body["mismatches"]
    assert drift["seq"] == 4 and [d["field"] for d in drift["differences"]] == ["effective_step"]
    assert failure["seq"] == 7 and "cannot rebuild" in failure["error"]


def test_replay_is_503_with_a_clear_message_when_no_arbiter_answers(
    run_store: AuditStore, zenoh_settings: ZenohSettings
) -> None:
    keys = Keys(zenoh_settings.region)
    with open_session(zenoh_settings) as session:
        response = post_replay(run_store, ArbiterReplayer(session, keys, timeout_s=0.5), "S2-mind-s0")
    assert response.status_code == 503
    detail = response.json()["detail"]
    assert keys.arbiter_replay() in detail and "mec-arbiter" in detail
