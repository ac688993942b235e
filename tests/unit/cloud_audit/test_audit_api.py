"""Unit tests of the HTTP API against a store on SQLite, in process through httpx's ASGI transport."""

from __future__ import annotations

import anyio
import httpx
import pytest
from cloud_audit.api import create_app
from cloud_audit.samples import sample_manifest, sample_records
from cloud_audit.store import AuditStore
from mindcavs_proto import RunManifest


class Client:
    """A synchronous face on httpx.AsyncClient + ASGITransport (starlette's TestClient warns about httpx)."""

    def __init__(self, store: AuditStore) -> None:
        self.transport = httpx.ASGITransport(app=create_app(store))

    def get(self, path: str) -> httpx.Response:
        async def _get() -> httpx.Response:
            async with httpx.AsyncClient(transport=self.transport, base_url="http://audit.test") as client:
                return await client.get(path)

        return anyio.run(_get)


@pytest.fixture
def client(store: AuditStore) -> Client:
    return Client(store)


def test_health_reports_dialect_and_record_count(client: Client, store: AuditStore) -> None:
    assert client.get("/health").json() == {"status": "ok", "database": "sqlite", "records": 0}
    store.append_records(sample_records("run-1", 4))
    assert client.get("/health").json()["records"] == 4


def test_health_is_503_when_the_database_fails(client: Client, store: AuditStore) -> None:
    def broken() -> int:
        raise RuntimeError("disk on fire")

    store.count_records = broken  # type: ignore[method-assign]
    response = client.get("/health")
    assert response.status_code == 503
    assert response.json() == {"status": "unavailable", "database": "sqlite", "records": None}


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


def test_run_detail_carries_the_manifest(client: Client, store: AuditStore) -> None:
    manifest = sample_manifest("run-1", scenario="S2")
    store.upsert_run(manifest)
    store.append_records(sample_records("run-1", 2))

    response = client.get("/runs/run-1")

    assert response.status_code == 200
    body = response.json()
    assert RunManifest.model_validate(body["manifest"]) == manifest
    assert body["records"] == 2 and body["counts"]["PLAN"] == 1


def test_unknown_run_is_404(client: Client) -> None:
    response = client.get("/runs/nope")
    assert response.status_code == 404
    assert "nope" in response.json()["detail"]


def test_openapi_documents_the_routes(client: Client) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    assert set(paths) == {"/health", "/runs", "/runs/{run_id}"}
    assert paths["/runs/{run_id}"]["get"]["summary"] == "Get Run"
    assert paths["/runs"]["get"]["description"].startswith("Every known run")
