"""Alembic environment of the audit store: migrates the connection it is handed, or the URL given with `-x url=`."""

from __future__ import annotations

import os

from alembic import context
from sqlalchemy import create_engine, text
from sqlalchemy.engine import Connection

# Any constant will do: it only has to be the same for every cloud-audit process migrating one database.
PG_MIGRATION_LOCK = 0x4D494E44  # "MIND"


def _migrate(connection: Connection) -> None:
    context.configure(
        connection=connection,
        render_as_batch=connection.dialect.name == "sqlite",  # SQLite can only ALTER by copying the table
        transaction_per_migration=False,
    )
    with context.begin_transaction():
        if connection.dialect.name == "postgresql":
            # Two replicas starting at once must not both create the tables: the second waits, then finds them.
            connection.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": PG_MIGRATION_LOCK})
        context.run_migrations()


def run_migrations_online() -> None:
    connection = context.config.attributes.get("connection")
    if connection is not None:
        _migrate(connection)
        return
    url = context.get_x_argument(as_dictionary=True).get("url") or os.environ.get("AUDIT_DATABASE_URL")
    if not url:
        raise SystemExit("give the database with -x url=... or AUDIT_DATABASE_URL")
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            _migrate(conn)
            conn.commit()
    finally:
        engine.dispose()


if context.is_offline_mode():
    raise SystemExit("offline (--sql) migrations are not supported: the triggers differ per dialect")
run_migrations_online()
