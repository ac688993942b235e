"""Signatures: each record's envelope, the MECs' signed checkpoints, the certificates used, a quarantine.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-17

Records stored before this revision have no envelope: they stay readable and verify as before, and /verify
says their chains are unsigned. Every new table is append-only like the others (triggers).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

TABLES = ("record_signatures", "audit_checkpoints", "certificates", "quarantine")
SQLITE_KEEP_FIRST = {
    "record_signatures": "id = NEW.id OR (mec_id = NEW.mec_id AND seq = NEW.seq)",
    "audit_checkpoints": "id = NEW.id OR (mec_id = NEW.mec_id AND seq = NEW.seq AND head_hash = NEW.head_hash "
    "AND final = NEW.final)",
    "certificates": "digest = NEW.digest",
    "quarantine": "id = NEW.id",
}


def _id_column() -> sa.Column:
    return sa.Column("id", sa.BigInteger().with_variant(sa.Integer(), "sqlite"), primary_key=True, autoincrement=True)


def upgrade() -> None:
    dialect = op.get_bind().dialect.name
    op.create_table(
        "record_signatures",
        _id_column(),
        sa.Column("mec_id", sa.Text(), nullable=False),
        sa.Column("seq", sa.BigInteger(), nullable=False),
        sa.Column("envelope", sa.Text(), nullable=False),  # the Envelope's JSON, as received
        sa.Column("cert", sa.Text(), nullable=False),
        sa.Column("stored_unix_s", sa.Float(), nullable=False),
    )
    op.create_index("uq_record_signatures_mec_seq", "record_signatures", ["mec_id", "seq"], unique=True)
    op.create_table(
        "audit_checkpoints",
        _id_column(),
        sa.Column("mec_id", sa.Text(), nullable=False),
        sa.Column("seq", sa.BigInteger(), nullable=False),
        sa.Column("head_hash", sa.Text(), nullable=False),
        sa.Column("count", sa.BigInteger(), nullable=False),
        sa.Column("final", sa.Boolean(), nullable=False),  # a run's end: the same head may be checkpointed before
        sa.Column("body", sa.Text(), nullable=False),  # the SignedCheckpoint's JSON, as received
        sa.Column("stored_unix_s", sa.Float(), nullable=False),
    )
    op.create_index(
        "uq_audit_checkpoints_key", "audit_checkpoints", ["mec_id", "seq", "head_hash", "final"], unique=True
    )
    op.create_table(
        "certificates",
        sa.Column("digest", sa.Text(), primary_key=True),
        sa.Column("subject", sa.Text(), nullable=False),
        sa.Column("role", sa.Text(), nullable=False),
        sa.Column("issuer", sa.Text(), nullable=False),
        sa.Column("body", sa.Text(), nullable=False),
        sa.Column("stored_unix_s", sa.Float(), nullable=False),
    )
    op.create_table(
        "quarantine",
        _id_column(),
        sa.Column("kind", sa.Text(), nullable=False),  # audit-record | audit-checkpoint
        sa.Column("mec_id", sa.Text(), nullable=True),  # what the message claims (may be a lie)
        sa.Column("seq", sa.BigInteger(), nullable=True),
        sa.Column("signer", sa.Text(), nullable=True),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("detail", sa.Text(), nullable=False),
        sa.Column("body", sa.Text(), nullable=False),  # the message as received
        sa.Column("received_unix_s", sa.Float(), nullable=False),
    )
    op.create_index("ix_quarantine_mec_seq", "quarantine", ["mec_id", "seq"])
    if dialect == "sqlite":
        for table in TABLES:
            for operation in ("UPDATE", "DELETE"):
                op.execute(
                    f"CREATE TRIGGER {table}_refuse_{operation.lower()} BEFORE {operation} ON {table} "
                    f"BEGIN SELECT RAISE(ABORT, '{table} is append-only: {operation} refused'); END"
                )
            op.execute(
                f"CREATE TRIGGER {table}_keep_first BEFORE INSERT ON {table} "
                f"WHEN EXISTS (SELECT 1 FROM {table} WHERE {SQLITE_KEEP_FIRST[table]}) "
                "BEGIN SELECT RAISE(IGNORE); END"
            )
        return
    for table in TABLES:  # audit_refuse_change() comes from revision 0001
        op.execute(
            f"CREATE TRIGGER {table}_refuse_change BEFORE UPDATE OR DELETE OR TRUNCATE ON {table} "
            f"FOR EACH STATEMENT EXECUTE FUNCTION audit_refuse_change('{table}')"
        )


def downgrade() -> None:
    raise NotImplementedError("the audit store is append-only: there is no downgrade that keeps the evidence")
