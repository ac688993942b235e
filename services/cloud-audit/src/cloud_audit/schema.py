"""Tables of the audit store as SQLAlchemy Core metadata (for queries); the DDL itself lives in the migrations.

Every table is append-only: the migrations install triggers that make the database refuse UPDATE and
DELETE (and TRUNCATE on PostgreSQL). The indexed fields of an audit record are computed by the database
from the record's canonical JSON `body`, so they can never disagree with it: not even someone who disables
the triggers can change `kind` without changing the hashed body. On SQLite they are generated columns of
the table `audit_records`; on PostgreSQL `audit_records` is a view over `audit_record_rows`, whose one
generated composite column holds them (see the migration). Queries read `audit_records` on both.
"""

from __future__ import annotations

from sqlalchemy import (
    BigInteger,
    Boolean,
    Column,
    Computed,
    Float,
    Integer,
    MetaData,
    Table,
    Text,
)

metadata = MetaData()


def _generated(field: str) -> Computed:
    # Only a marker telling SQLAlchemy never to insert these columns: the migration writes the real DDL per dialect.
    return Computed(f"json_extract(body, '$.{field}')", persisted=True)


audit_records = Table(
    "audit_records",
    metadata,
    Column("id", BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True),
    Column("body", Text, nullable=False),
    Column("stored_unix_s", Float, nullable=False),
    Column("record_id", Text, _generated("record_id"), nullable=False),
    Column("mec_id", Text, _generated("mec_id"), nullable=False),
    Column("seq", BigInteger, _generated("seq"), nullable=False),
    Column("run_id", Text, _generated("run_id"), nullable=False),
    Column("vehicle_id", Text, _generated("vehicle_id"), nullable=False),
    Column("kind", Text, _generated("kind"), nullable=False),
    Column("sim_time_s", Float, _generated("sim_time_s"), nullable=False),
    Column("prev_hash", Text, _generated("prev_hash"), nullable=False),
    Column("hash", Text, _generated("hash"), nullable=False),
)

runs = Table(
    "runs",
    metadata,
    Column("run_id", Text, primary_key=True),
    Column("scenario", Text, nullable=False),
    Column("mode", Text, nullable=False),
    Column("seed", BigInteger, nullable=False),
    Column("manifest", Text, nullable=False),
    Column("created_unix_s", Float, nullable=False),
)

run_results = Table(
    "run_results",
    metadata,
    Column("id", BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True),
    Column("run_id", Text, nullable=False),
    Column("body_sha256", Text, nullable=False),
    Column("body", Text, nullable=False),
    Column("stored_unix_s", Float, nullable=False),
)

telemetry_frames = Table(
    "telemetry_frames",
    metadata,
    Column("id", BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True),
    Column("run_id", Text, nullable=False),
    Column("step", BigInteger, nullable=False),
    Column("sim_time_s", Float, nullable=False),
    Column("body", Text, nullable=False),
    Column("stored_unix_s", Float, nullable=False),
)

chain_issues = Table(
    "chain_issues",
    metadata,
    Column("id", BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True),
    Column("mec_id", Text, nullable=False),
    Column("seq", BigInteger, nullable=False),
    Column("kind", Text, nullable=False),
    Column("found", Text, nullable=False),
    Column("detail", Text, nullable=False),
    Column("detected_unix_s", Float, nullable=False),
)

# Revision 0002: the envelope of each signed record, the MECs' signed checkpoints, the certificates that signed
# what is stored, and what was refused (kept for forensics, never in a chain).
record_signatures = Table(
    "record_signatures",
    metadata,
    Column("id", BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True),
    Column("mec_id", Text, nullable=False),
    Column("seq", BigInteger, nullable=False),
    Column("envelope", Text, nullable=False),
    Column("cert", Text, nullable=False),
    Column("stored_unix_s", Float, nullable=False),
)

audit_checkpoints = Table(
    "audit_checkpoints",
    metadata,
    Column("id", BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True),
    Column("mec_id", Text, nullable=False),
    Column("seq", BigInteger, nullable=False),
    Column("head_hash", Text, nullable=False),
    Column("count", BigInteger, nullable=False),
    Column("final", Boolean, nullable=False),
    Column("body", Text, nullable=False),
    Column("stored_unix_s", Float, nullable=False),
)

certificates = Table(
    "certificates",
    metadata,
    Column("digest", Text, primary_key=True),
    Column("subject", Text, nullable=False),
    Column("role", Text, nullable=False),
    Column("issuer", Text, nullable=False),
    Column("body", Text, nullable=False),
    Column("stored_unix_s", Float, nullable=False),
)

quarantine = Table(
    "quarantine",
    metadata,
    Column("id", BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True),
    Column("kind", Text, nullable=False),
    Column("mec_id", Text, nullable=True),
    Column("seq", BigInteger, nullable=True),
    Column("signer", Text, nullable=True),
    Column("reason", Text, nullable=False),
    Column("detail", Text, nullable=False),
    Column("body", Text, nullable=False),
    Column("received_unix_s", Float, nullable=False),
)

APPEND_ONLY_TABLES = (
    "audit_records", "runs", "run_results", "telemetry_frames", "chain_issues",
    "record_signatures", "audit_checkpoints", "certificates", "quarantine",
)
_PG_PHYSICAL = {"audit_records": "audit_record_rows"}


def physical_table(dialect: str, table: str) -> str:
    """The table that holds the rows of `table` on `dialect` (its triggers live there)."""
    return _PG_PHYSICAL.get(table, table) if dialect == "postgresql" else table
