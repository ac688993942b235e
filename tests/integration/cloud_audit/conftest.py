"""Fixtures of the cloud-audit integration tests: a throw-away schema on the real PostgreSQL."""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import pytest
from cloud_audit.store import AuditStore
from sqlalchemy import text

PG_HOST, PG_PORT, PG_USER, PG_DATABASE = "127.0.0.1", 5432, "postgres", "test"


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    """URL of a uniquely named schema in database `test` (dropped after the session); skips if no server."""
    psycopg = pytest.importorskip("psycopg")
    conninfo = f"host={PG_HOST} port={PG_PORT} user={PG_USER} dbname={PG_DATABASE} connect_timeout=3"
    try:
        admin = psycopg.connect(conninfo, autocommit=True)
    except psycopg.OperationalError as exc:
        pytest.skip(f"PostgreSQL on {PG_HOST}:{PG_PORT} is unreachable: {' '.join(str(exc).split())}")
    schema = f"audit_test_{uuid.uuid4().hex[:12]}"
    admin.execute(f'CREATE SCHEMA "{schema}"')
    try:
        # search_path puts every table of this session's stores into the schema, with no change to the store.
        yield f"postgresql+psycopg://{PG_USER}@{PG_HOST}:{PG_PORT}/{PG_DATABASE}?options=-csearch_path%3D{schema}"
    finally:
        admin.execute(f'DROP SCHEMA "{schema}" CASCADE')
        admin.close()


@pytest.fixture
def pg_store(postgres_url: str) -> Iterator[AuditStore]:
    """An empty store in the session's schema (tables emptied before each test)."""
    with AuditStore(postgres_url) as store:
        with store.engine.begin() as conn:
            conn.execute(text("TRUNCATE audit_records, runs"))
        yield store
