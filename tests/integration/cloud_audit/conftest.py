"""Fixtures of the cloud-audit integration tests: throw-away schemas on the real PostgreSQL, and stores on both engines.

Every PostgreSQL test gets a schema of its own (the triggers refuse TRUNCATE, so tables cannot be emptied
between tests); all of them carry this session's unique prefix and are dropped when the test ends, and any
left over by a crash are dropped at the end of the session.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from cloud_audit.store import AuditStore

PG_HOST, PG_PORT, PG_USER, PG_DATABASE = "127.0.0.1", 5432, "postgres", "test"
SESSION_PREFIX = f"audit_test_{uuid.uuid4().hex[:8]}"


def pg_url(schema: str) -> str:
    """URL of the test database with `schema` first on the search path (every table of the store goes there)."""
    return f"postgresql+psycopg://{PG_USER}@{PG_HOST}:{PG_PORT}/{PG_DATABASE}?options=-csearch_path%3D{schema}"


@pytest.fixture(scope="session")
def pg_admin() -> Iterator[object]:
    """An autocommit psycopg connection to database `test`; skips when the server is unreachable."""
    psycopg = pytest.importorskip("psycopg")
    conninfo = f"host={PG_HOST} port={PG_PORT} user={PG_USER} dbname={PG_DATABASE} connect_timeout=3"
    try:
        admin = psycopg.connect(conninfo, autocommit=True)
    except psycopg.OperationalError as exc:
        pytest.skip(f"PostgreSQL on {PG_HOST}:{PG_PORT} is unreachable: {' '.join(str(exc).split())}")
    try:
        yield admin
    finally:
        leftovers = admin.execute(
            "SELECT nspname FROM pg_namespace WHERE nspname LIKE %s", (f"{SESSION_PREFIX}%",)
        ).fetchall()
        for (schema,) in leftovers:
            admin.execute(f'DROP SCHEMA "{schema}" CASCADE')
        admin.close()


@pytest.fixture
def new_pg_url(pg_admin) -> Iterator[Callable[[], str]]:
    """Callable creating a fresh schema and returning its URL; every schema made is dropped after the test."""
    made: list[str] = []

    def make() -> str:
        schema = f"{SESSION_PREFIX}_{uuid.uuid4().hex[:8]}"
        pg_admin.execute(f'CREATE SCHEMA "{schema}"')
        made.append(schema)
        return pg_url(schema)

    try:
        yield make
    finally:
        for schema in made:
            pg_admin.execute(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE')


@pytest.fixture
def postgres_url(new_pg_url: Callable[[], str]) -> str:
    """URL of an empty schema of this test."""
    return new_pg_url()


@pytest.fixture
def pg_store(postgres_url: str) -> Iterator[AuditStore]:
    """An empty, migrated store on PostgreSQL."""
    with AuditStore(postgres_url) as store:
        yield store


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def database_url(request, tmp_path: Path) -> str:
    """The URL of an empty database on each engine: a SQLite file, then a PostgreSQL schema."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'audit.sqlite'}"
    return request.getfixturevalue("new_pg_url")()


@pytest.fixture
def any_store(database_url: str) -> Iterator[AuditStore]:
    """An empty, migrated store on each engine."""
    with AuditStore(database_url) as store:
        yield store
