"""Append-only audit store: records with generated columns, runs, results, telemetry, chain issues; triggers.

Revision ID: 0001
Revises:
Create Date: 2026-12-12

A store created before migrations existed (tables `audit_records` and `runs` without an Alembic version)
is adopted: its rows are copied into the new tables and the old tables dropped.
"""

from __future__ import annotations

import time
from datetime import UTC, datetime

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

GENERATED = (
    ("record_id", sa.Text(), "text"),
    ("mec_id", sa.Text(), "text"),
    ("seq", sa.BigInteger(), "bigint"),
    ("run_id", sa.Text(), "text"),
    ("vehicle_id", sa.Text(), "text"),
    ("kind", sa.Text(), "text"),
    ("sim_time_s", sa.Float(), "double precision"),
    ("prev_hash", sa.Text(), "text"),
    ("hash", sa.Text(), "text"),
)
TABLES = ("audit_records", "runs", "run_results", "telemetry_frames", "chain_issues")
# Columns that identify a row: an INSERT OR REPLACE on them would delete the stored row on SQLite.
SQLITE_KEEP_FIRST = {
    "audit_records": "id = NEW.id OR record_id = json_extract(NEW.body, '$.record_id') "
    "OR (mec_id = json_extract(NEW.body, '$.mec_id') AND seq = json_extract(NEW.body, '$.seq'))",
    "runs": "run_id = NEW.run_id",
    "run_results": "id = NEW.id OR (run_id = NEW.run_id AND body_sha256 = NEW.body_sha256)",
    "telemetry_frames": "id = NEW.id OR (run_id = NEW.run_id AND step = NEW.step)",
    "chain_issues": "id = NEW.id OR (mec_id = NEW.mec_id AND seq = NEW.seq AND kind = NEW.kind AND found = NEW.found)",
}


def _id_column() -> sa.Column:
    return sa.Column("id", sa.BigInteger().with_variant(sa.Integer(), "sqlite"), primary_key=True, autoincrement=True)


def _generated(dialect: str, name: str, sql_type: str) -> sa.Computed:
    if dialect == "sqlite":
        return sa.Computed(f"json_extract(body, '$.{name}')", persisted=True)
    return sa.Computed(f"((body::json ->> '{name}')::{sql_type})", persisted=True)


def _create_tables(dialect: str) -> None:
    # The body is text on both engines: the exact bytes that were hashed (PostgreSQL's jsonb would reorder them).
    body_type = sa.Text()
    op.create_table(
        "audit_records",
        _id_column(),
        sa.Column("body", body_type, nullable=False),
        sa.Column("stored_unix_s", sa.Float(), nullable=False),
        *(sa.Column(name, type_, _generated(dialect, name, sql), nullable=False) for name, type_, sql in GENERATED),
    )
    op.create_index("uq_audit_records_record_id", "audit_records", ["record_id"], unique=True)
    op.create_index("uq_audit_records_mec_seq", "audit_records", ["mec_id", "seq"], unique=True)
    op.create_index("ix_audit_records_run_chain", "audit_records", ["run_id", "mec_id", "seq"])
    op.create_index("ix_audit_records_run_vehicle_time", "audit_records", ["run_id", "vehicle_id", "sim_time_s"])
    op.create_table(
        "runs",
        sa.Column("run_id", sa.Text(), primary_key=True),
        sa.Column("scenario", sa.Text(), nullable=False),
        sa.Column("mode", sa.Text(), nullable=False),
        sa.Column("seed", sa.BigInteger(), nullable=False),
        sa.Column("manifest", sa.Text(), nullable=False),
        sa.Column("created_unix_s", sa.Float(), nullable=False),
    )
    op.create_table(
        "run_results",
        _id_column(),
        sa.Column("run_id", sa.Text(), nullable=False),
        sa.Column("body_sha256", sa.Text(), nullable=False),
        sa.Column("body", sa.Text(), nullable=False),
        sa.Column("stored_unix_s", sa.Float(), nullable=False),
    )
    op.create_index("uq_run_results_run_body", "run_results", ["run_id", "body_sha256"], unique=True)
    op.create_table(
        "telemetry_frames",
        _id_column(),
        sa.Column("run_id", sa.Text(), nullable=False),
        sa.Column("step", sa.BigInteger(), nullable=False),
        sa.Column("sim_time_s", sa.Float(), nullable=False),
        sa.Column("body", sa.Text(), nullable=False),
        sa.Column("stored_unix_s", sa.Float(), nullable=False),
    )
    op.create_index("uq_telemetry_frames_run_step", "telemetry_frames", ["run_id", "step"], unique=True)
    op.create_table(
        "chain_issues",
        _id_column(),
        sa.Column("mec_id", sa.Text(), nullable=False),
        sa.Column("seq", sa.BigInteger(), nullable=False),
        sa.Column("kind", sa.Text(), nullable=False),
        sa.Column("found", sa.Text(), nullable=False),
        sa.Column("detail", sa.Text(), nullable=False),
        sa.Column("detected_unix_s", sa.Float(), nullable=False),
    )
    op.create_index("uq_chain_issues_key", "chain_issues", ["mec_id", "seq", "kind", "found"], unique=True)


def _install_triggers(dialect: str) -> None:
    if dialect == "sqlite":
        for table in TABLES:
            for operation in ("UPDATE", "DELETE"):
                op.execute(
                    f"CREATE TRIGGER {table}_refuse_{operation.lower()} BEFORE {operation} ON {table} "
                    f"BEGIN SELECT RAISE(ABORT, '{table} is append-only: {operation} refused'); END"
                )
            # INSERT OR REPLACE deletes the conflicting row without firing DELETE triggers (unless the connection
            # enables recursive_triggers); this makes any insert over an existing row a silent no-op instead.
            op.execute(
                f"CREATE TRIGGER {table}_keep_first BEFORE INSERT ON {table} "
                f"WHEN EXISTS (SELECT 1 FROM {table} WHERE {SQLITE_KEEP_FIRST[table]}) "
                "BEGIN SELECT RAISE(IGNORE); END"
            )
        return
    op.execute(
        """
        CREATE FUNCTION audit_refuse_change() RETURNS trigger LANGUAGE plpgsql AS $$
        BEGIN
            RAISE EXCEPTION '% is append-only: % refused', TG_TABLE_NAME, TG_OP USING ERRCODE = 'restrict_violation';
        END
        $$
        """
    )
    for table in TABLES:
        # Statement level: refused even when no row matches, and for INSERT ... ON CONFLICT DO UPDATE as a whole.
        op.execute(
            f"CREATE TRIGGER {table}_refuse_change BEFORE UPDATE OR DELETE OR TRUNCATE ON {table} "
            "FOR EACH STATEMENT EXECUTE FUNCTION audit_refuse_change()"
        )


def _adopt_legacy(dialect: str) -> bool:
    """Rename the tables of a pre-migration store (and free their index names); True when there was one."""
    inspector = sa.inspect(op.get_bind())
    if not inspector.has_table("audit_records"):
        return False
    has_runs = inspector.has_table("runs")
    op.execute("ALTER TABLE audit_records RENAME TO legacy_audit_records")
    if has_runs:
        op.execute("ALTER TABLE runs RENAME TO legacy_runs")
    # Index names are per schema (PostgreSQL) or per database (SQLite), not per table: free them for the new tables.
    op.execute("DROP INDEX IF EXISTS ix_audit_records_run")
    op.execute("DROP INDEX IF EXISTS ix_audit_records_run_kind")
    if dialect == "postgresql":
        op.execute("ALTER TABLE legacy_audit_records DROP CONSTRAINT IF EXISTS uq_audit_records_mec_seq")
        op.execute("ALTER INDEX IF EXISTS audit_records_pkey RENAME TO legacy_audit_records_pkey")
        op.execute("ALTER INDEX IF EXISTS runs_pkey RENAME TO legacy_runs_pkey")
    return True


def _copy_legacy() -> None:
    bind = op.get_bind()
    now = time.time()
    bodies = bind.execute(sa.text("SELECT body FROM legacy_audit_records ORDER BY mec_id, seq")).scalars().all()
    if bodies:
        bind.execute(
            sa.text("INSERT INTO audit_records (body, stored_unix_s) VALUES (:body, :now)"),
            [{"body": body, "now": now} for body in bodies],
        )
    if sa.inspect(bind).has_table("legacy_runs"):
        rows = bind.execute(sa.text("SELECT run_id, scenario, mode, seed, manifest, created FROM legacy_runs")).all()
        for row in rows:
            created = row.created
            if isinstance(created, str):  # SQLite keeps DateTime as text
                created = datetime.fromisoformat(created)
            if created.tzinfo is None:
                created = created.replace(tzinfo=UTC)
            bind.execute(
                sa.text(
                    "INSERT INTO runs (run_id, scenario, mode, seed, manifest, created_unix_s) "
                    "VALUES (:run_id, :scenario, :mode, :seed, :manifest, :created)"
                ),
                {**row._asdict(), "created": created.timestamp()},
            )
        op.drop_table("legacy_runs")
    op.drop_table("legacy_audit_records")


def upgrade() -> None:
    dialect = op.get_bind().dialect.name
    legacy = _adopt_legacy(dialect)
    _create_tables(dialect)
    if legacy:
        _copy_legacy()
    _install_triggers(dialect)


def downgrade() -> None:
    raise NotImplementedError("the audit store is append-only: there is no downgrade that keeps the evidence")
