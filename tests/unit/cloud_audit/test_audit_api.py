"""Unit tests of the HTTP API against a store on SQLite, in process through httpx's ASGI transport."""

from __future__ import annotations

import json

import anyio
import httpx
import pytest
from cloud_audit.api import create_app
from cloud_audit.replay import ReplayRefused, ReplayUnavailable
from cloud_audit.samples import sample_frames, sample_manifest, sample_records, sample_result
from cloud_audit.store import AuditStore
from mindcavs_proto import AckDecision, AuditRecord, NackDecision, PlanDecision, RunManifest, compute_hash

READ, ADMIN = "read-token", "admin-token"
TOKENS = {READ: "read", ADMIN: "admin"}


class Client:
    """A synchronous face on httpx.AsyncClient + ASGITransport (starlette's TestClient warns about httpx)."""

    def __init__(self, app, token: str | None = None) -> None:
        self.transport = httpx.ASGITransport(app=app)
        self.token = token

    def request(self, method: str, path: str, token: str | None = "default", **params) -> httpx.Response:
        token = self.token if token == "default" else token
        headers = {"Authorization": f"Bearer {token}"} if token else {}

        async def _call() -> httpx.Response:
            async with httpx.AsyncClient(transport=self.transport, base_url="http://audit.test") as client:
                return await client.request(method, path, headers=headers, params=params or None)

        return anyio.run(_call)

    def get(self, path: str, token: str | None = "default", **params) -> httpx.Response:
        return self.request("GET", path, token, **params)

    def post(self, path: str, token: str | None = "default") -> httpx.Response:
        return self.request("POST", path, token)


class FakeReplayer:
    """Answers like the arbiter would: the recorded decision, unless told otherwise per seq."""

    def __init__(self) -> None:
        self.changes: dict[int, dict] = {}
        self.refuse: set[int] = set()
        self.unavailable = False
        self.asked: list[int] = []

    def redecide(self, record: AuditRecord):
        self.asked.append(record.seq)
        if self.unavailable:
            raise ReplayUnavailable("no answer on mindcavs/@v1/test/arbiter/replay within 2 s")
        if record.seq in self.refuse:
            raise ReplayRefused("internal_error: cannot rebuild the context")
        fields = dict(
            request_id=record.request_id,
            run_id=record.run_id,
            vehicle_id=record.vehicle_id,
            mec_id=record.mec_id,
            decided_step=record.step,
            effective_step=record.effective_step,
            modelled_latency_s=0.3,
            rationale=record.rationale,
            reasoner=record.reasoner,
            verdict=record.verdict,
        ) | self.changes.get(record.seq, {})
        if record.kind == "NACK":
            return NackDecision(**fields)
        cls = AckDecision if record.kind == "ACK" else PlanDecision
        return cls(approved_plan=fields.pop("approved_plan", record.approved_plan), **fields)


@pytest.fixture
def replayer() -> FakeReplayer:
    return FakeReplayer()


@pytest.fixture
def client(store: AuditStore, replayer: FakeReplayer) -> Client:
    """A client of an app with tokens, holding the read token."""
    return Client(create_app(store, tokens=TOKENS, replayer=replayer), token=READ)  # type: ignore[arg-type]


@pytest.fixture
def open_client(store: AuditStore, replayer: FakeReplayer) -> Client:
    """A client of an app without tokens (local use)."""
    return Client(create_app(store, replayer=replayer))  # type: ignore[arg-type]


@pytest.fixture
def run(store: AuditStore) -> list[AuditRecord]:
    """Run run-1: manifest, result, 12 records of mec-1, 30 telemetry frames."""
    records = sample_records("run-1", 12)
    store.upsert_run(sample_manifest("run-1", scenario="S2", seed=4))
    store.add_result(sample_result("run-1", scenario="S2", seed=4))
    store.append_records(records)
    store.add_frames("run-1", sample_frames("run-1", 30))
    return records


# --- auth ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "path", ["/health", "/runs", "/runs/run-1", "/runs/run-1/records", "/records/x", "/runs/run-1/verify"]
)
def test_no_or_unknown_token_is_401_with_a_bearer_challenge(client: Client, path: str) -> None:
    for token in (None, "wrong"):
        response = client.get(path, token=token)
        assert response.status_code == 401, (path, token)
        assert response.headers["www-authenticate"] == "Bearer"


def test_a_read_token_cannot_replay_but_an_admin_token_can(client: Client, run: list[AuditRecord]) -> None:
    assert client.post("/runs/run-1/replay").status_code == 403
    assert client.post("/runs/run-1/replay", token=ADMIN).status_code == 200
    assert client.get("/runs", token=ADMIN).status_code == 200  # admin implies read


def test_without_tokens_reading_is_open_and_replay_is_disabled(open_client: Client, run: list[AuditRecord]) -> None:
    assert open_client.get("/runs").status_code == 200
    response = open_client.post("/runs/run-1/replay")
    assert response.status_code == 403 and "AUDIT_API_TOKENS" in response.json()["detail"]


def test_docs_and_the_openapi_schema_need_no_token(client: Client) -> None:
    assert client.get("/docs", token=None).status_code == 200
    schema = client.get("/openapi.json", token=None).json()
    assert "HTTPBearer" in schema["components"]["securitySchemes"]


# --- health and runs -------------------------------------------------------------------------------------


def test_health_reports_dialect_counts_revision_and_chains(client: Client, store: AuditStore) -> None:
    body = client.get("/health").json()
    assert (body["status"], body["database"], body["records"], body["chains_ok"]) == ("ok", "sqlite", 0, True)
    assert body["schema_revision"] == store.revision and body["chains"] == [] and body["issues"] == {}

    records = sample_records("run-1", 6)
    store.append_records([r for r in records if r.seq != 3])
    body = client.get("/health").json()
    assert body["records"] == 5 and body["chains_ok"] is False
    assert body["chains"] == [
        {
            "mec_id": "mec-1",
            "records": 5,
            "highest_seq": 5,
            "stored_through_seq": 2,
            "missing": [{"first": 3, "last": 3}],
            "missing_count": 1,
            "conflicts": [],
        }
    ]
    store.append_records([records[3].model_copy(update={"rationale": "forged"})])  # bad hash, fills the gap
    body = client.get("/health").json()
    assert body["chains"][0]["missing_count"] == 0 and body["issues"] == {"bad_hash": 1}
    assert body["chains_ok"] is False


def test_health_is_503_when_the_database_fails(client: Client, store: AuditStore) -> None:
    def broken() -> int:
        raise RuntimeError("disk on fire")

    store.count_records = broken  # type: ignore[method-assign]
    response = client.get("/health")
    assert response.status_code == 503
    body = response.json()
    assert (body["status"], body["database"], body["records"]) == ("unavailable", "sqlite", None)


def test_runs_lists_each_run_with_counts(client: Client, store: AuditStore) -> None:
    assert client.get("/runs").json() == []
    store.upsert_run(sample_manifest("run-1", scenario="S3", mode="mind", seed=4))
    store.append_records(sample_records("run-1", 5))
    store.append_records(sample_records("run-2", 1, mec_id="mec-2"))

    body = client.get("/runs").json()

    assert [r["run_id"] for r in body] == ["run-1", "run-2"]
    first = body[0]
    assert (first["scenario"], first["mode"], first["seed"], first["records"]) == ("S3", "mind", 4, 5)
    assert first["counts"] == {"ACK": 2, "PLAN": 2, "NACK": 1}
    assert body[1]["scenario"] is None and body[1]["counts"] == {"ACK": 1, "PLAN": 0, "NACK": 0}


def test_run_detail_carries_manifest_metrics_and_frame_count(client: Client, run: list[AuditRecord]) -> None:
    response = client.get("/runs/run-1")

    assert response.status_code == 200
    body = response.json()
    assert RunManifest.model_validate(body["manifest"]) == sample_manifest("run-1", scenario="S2", seed=4)
    assert body["metrics"]["completion_time_s"] == 12.3 and body["telemetry_frames"] == 30
    assert body["records"] == 12 and body["counts"]["PLAN"] == 4


@pytest.mark.parametrize(
    "path",
    [
        "/runs/nope",
        "/runs/nope/records",
        "/runs/nope/telemetry",
        "/runs/nope/verify",
        "/runs/nope/export",
        "/records/nope",
        "/runs/nope/vehicles/V1/explain?t_s=1",
    ],
)
def test_unknown_ids_are_404_naming_them(client: Client, path: str) -> None:
    response = client.get(path)
    assert response.status_code == 404
    assert "nope" in response.json()["detail"]


def test_unknown_run_replay_is_404(client: Client) -> None:
    assert client.post("/runs/nope/replay", token=ADMIN).status_code == 404


# --- records and telemetry -------------------------------------------------------------------------------


def test_records_are_filtered_and_paginated(client: Client, run: list[AuditRecord]) -> None:
    body = client.get("/runs/run-1/records", limit=5, offset=5).json()
    assert (body["total"], body["limit"], body["offset"]) == (12, 5, 5)
    assert [AuditRecord.model_validate(r) for r in body["records"]] == run[5:10]

    body = client.get("/runs/run-1/records", vehicle_id="V1", kind="ACK").json()
    assert [r["seq"] for r in body["records"]] == [0, 6] and body["total"] == 2
    body = client.get("/runs/run-1/records", from_s=0.2, to_s=0.4).json()
    assert [r["seq"] for r in body["records"]] == [1, 2, 3]
    assert client.get("/runs/run-1/records", vehicle_id="V7").json()["total"] == 0


@pytest.mark.parametrize(
    ("params", "reason"),
    [
        ({"kind": "MAYBE"}, "kind"),
        ({"limit": 0}, "limit"),
        ({"limit": 1001}, "limit"),
        ({"offset": -1}, "offset"),
        ({"from_s": "soon"}, "from_s"),
        ({"from_s": "nan"}, "from_s"),
        ({"from_s": 3, "to_s": 1}, "to_s"),
    ],
)
def test_bad_record_query_parameters_are_422_with_the_reason(
    client: Client, run: list[AuditRecord], params: dict, reason: str
) -> None:
    response = client.get("/runs/run-1/records", **params)
    assert response.status_code == 422
    assert reason in json.dumps(response.json()["detail"])


def test_one_record_by_id_verifies(client: Client, run: list[AuditRecord]) -> None:
    body = client.get(f"/records/{run[4].record_id}").json()
    record = AuditRecord.model_validate(body)
    assert record == run[4] and compute_hash(record) == record.hash


def test_telemetry_window(client: Client, run: list[AuditRecord]) -> None:
    body = client.get("/runs/run-1/telemetry", from_s=1.0, to_s=1.2).json()
    assert [f["step"] for f in body["frames"]] == [10, 11, 12] and body["total"] == 3
    assert client.get("/runs/run-1/telemetry").json()["total"] == 30
    assert client.get("/runs/run-1/telemetry", from_s=2, to_s=1).status_code == 422


# --- verify, replay, explain, export ---------------------------------------------------------------------


def test_verify_a_sound_run(client: Client, run: list[AuditRecord]) -> None:
    body = client.get("/runs/run-1/verify").json()
    assert (body["ok"], body["records"], body["first_bad_seq"], body["problems"]) == (True, 12, None, [])
    assert body["chains"] == [
        {"mec_id": "mec-1", "records": 12, "first_seq": 0, "last_seq": 11, "head_hash": run[-1].hash,
         "authenticated": False}  # unsigned records, no trusted root configured
    ]
    assert (body["authenticated"], body["checkpoints"]) == (False, [])
    assert client.get("/runs/run-1/verify", deep="true").json()["ok"] is True


def test_verify_reports_a_forged_record_and_a_gap_with_their_seqs(client: Client, store: AuditStore) -> None:
    records = sample_records("run-1", 10)
    forged = records[4].model_copy(update={"rationale": "forged"})
    store.append_records([*records[:4], forged, *records[5:8]])  # 8 and 9 never arrive: no gap visible yet
    store.append_records(sample_records("run-1", 1, start_seq=10, prev_hash="e" * 64))  # seq 10: 8, 9 missing

    body = client.get("/runs/run-1/verify").json()

    assert body["ok"] is False and body["first_bad_seq"] == 4 and body["first_bad_mec_id"] == "mec-1"
    assert [(p["seq"], p["problem"]) for p in body["problems"]] == [(4, "bad_hash"), (8, "missing")]
    assert body["missing"] == [{"mec_id": "mec-1", "first": 8, "last": 9}]


def test_replay_matches_every_decision_the_arbiter_repeats(
    client: Client, run: list[AuditRecord], replayer: FakeReplayer
) -> None:
    body = client.post("/runs/run-1/replay", token=ADMIN).json()
    assert (body["total"], body["matched"], body["mismatches"]) == (12, 12, [])
    assert replayer.asked == list(range(12))


def test_replay_lists_mismatches_field_by_field_and_refusals(
    client: Client, run: list[AuditRecord], replayer: FakeReplayer
) -> None:
    replayer.changes[3] = {"effective_step": 99}
    replayer.refuse.add(5)

    body = client.post("/runs/run-1/replay", token=ADMIN).json()

    assert (body["total"], body["matched"]) == (12, 10)
    first, second = body["mismatches"]
    assert (first["seq"], first["differences"]) == (
        3,
        [{"field": "effective_step", "recorded": run[3].effective_step, "replayed": 99}],
    )
    assert second["seq"] == 5 and "cannot rebuild" in second["error"]


def test_replay_is_503_when_the_arbiter_does_not_answer(
    client: Client, run: list[AuditRecord], replayer: FakeReplayer, store: AuditStore
) -> None:
    replayer.unavailable = True
    response = client.post("/runs/run-1/replay", token=ADMIN)
    assert response.status_code == 503 and "arbiter unreachable" in response.json()["detail"]

    without = Client(create_app(store, tokens=TOKENS), token=ADMIN)  # type: ignore[arg-type]
    response = without.post("/runs/run-1/replay")
    assert response.status_code == 503 and "Zenoh" in response.json()["detail"]


def test_explain_why_a_vehicle_was_told_to_wait(client: Client, run: list[AuditRecord]) -> None:
    nack = run[5]  # NACK for V2 decided at step 6 (0.6 s), effective at step 10 (1.0 s)
    body = client.get("/runs/run-1/vehicles/V2/explain", t_s=1.0).json()
    assert body["decision"]["record_id"] == nack.record_id and body["decision"]["kind"] == "NACK"
    assert body["rationale"] == nack.rationale
    assert [p["vehicle_id"] for p in body["conflicting_plans"]] == ["V9"]
    assert body["telemetry"]["step"] == 10 and body["vehicle"]["vehicle_id"] == "V2"
    assert body["dt_s"] == 0.1 and "NACK" in body["summary"]


@pytest.mark.parametrize(
    ("path", "status"),
    [
        ("/runs/run-1/vehicles/V2/explain", 422),  # t_s is required
        ("/runs/run-1/vehicles/V2/explain?t_s=-1", 422),
        ("/runs/run-1/vehicles/V2/explain?t_s=inf", 422),
        ("/runs/run-1/vehicles/V42/explain?t_s=1", 404),
    ],
)
def test_explain_refuses_bad_times_and_unknown_vehicles(
    client: Client, run: list[AuditRecord], path: str, status: int
) -> None:
    assert client.get(path).status_code == status


def test_export_streams_the_run_as_jsonl(client: Client, run: list[AuditRecord]) -> None:
    response = client.get("/runs/run-1/export")

    assert response.status_code == 200
    assert response.headers["content-type"].startswith("application/x-ndjson")
    assert 'filename="run-1.jsonl"' in response.headers["content-disposition"]
    lines = [json.loads(line) for line in response.text.splitlines()]
    assert [line["type"] for line in lines[:3]] == ["header", "manifest", "result"]
    records = [AuditRecord.model_validate(line["record"]) for line in lines if line["type"] == "record"]
    assert records == run
    assert sum(line["type"] == "telemetry" for line in lines) == 30


def test_issues_lists_what_ingest_detected(client: Client, store: AuditStore) -> None:
    records = sample_records("run-1", 3)
    store.append_records([records[0], records[1].model_copy(update={"rationale": "x"}), records[2]])
    body = client.get("/issues").json()
    assert [(i["seq"], i["kind"]) for i in body] == [(1, "bad_hash")]
    assert client.get("/issues", mec_id="mec-2").json() == []


def test_openapi_documents_every_route(client: Client) -> None:
    paths = client.get("/openapi.json", token=None).json()["paths"]
    assert set(paths) == {
        "/health",
        "/runs",
        "/runs/{run_id}",
        "/runs/{run_id}/records",
        "/records/{record_id}",
        "/runs/{run_id}/telemetry",
        "/runs/{run_id}/verify",
        "/runs/{run_id}/replay",
        "/runs/{run_id}/vehicles/{vehicle_id}/explain",
        "/runs/{run_id}/export",
        "/issues",
    }
    assert set(paths["/runs/{run_id}/replay"]) == {"post"}
    assert {"401", "403", "404", "503"} <= set(paths["/runs/{run_id}/replay"]["post"]["responses"])
    assert paths["/runs"]["get"]["description"].startswith("Every known run")


def test_unknown_or_repeated_query_parameters_are_422(client: Client, run: list[AuditRecord]) -> None:
    typo = client.get("/runs/run-1/records", vehicle="V2")
    assert typo.status_code == 422 and "unknown query parameter 'vehicle'" in typo.text
    assert "vehicle_id" in typo.text  # the message lists what the route takes
    twice = client.get("/runs/run-1/records?kind=ACK&kind=NACK")
    assert twice.status_code == 422 and "more than once" in twice.text
    assert client.get("/health", verbose=1).status_code == 422
