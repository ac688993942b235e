"""SQLite: the trigger that keeps a stored record first reads the record's generated columns, not its body.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-17

`audit_records_keep_first` (revision 0001) turns an insert over an existing record into a no-op, so that an
INSERT OR REPLACE cannot delete the stored one. It found the record's id and key with three json_extract
calls over the new body, on top of the nine that fill the generated columns: a third of the cost of storing
a record. In a BEFORE INSERT trigger SQLite already gives the generated columns of NEW, so the trigger reads
those; what it refuses is unchanged (tests: an INSERT OR REPLACE still cannot overwrite a record).
PostgreSQL has no such trigger (its rules refuse changes per statement): nothing to do there.
"""

from __future__ import annotations

from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

KEEP_FIRST_BY_BODY = (
    "id = NEW.id OR record_id = json_extract(NEW.body, '$.record_id') "
    "OR (mec_id = json_extract(NEW.body, '$.mec_id') AND seq = json_extract(NEW.body, '$.seq'))"
)
KEEP_FIRST_BY_COLUMNS = "id = NEW.id OR record_id = NEW.record_id OR (mec_id = NEW.mec_id AND seq = NEW.seq)"


def _replace_trigger(condition: str) -> None:
    op.execute("DROP TRIGGER IF EXISTS audit_records_keep_first")
    op.execute(
        "CREATE TRIGGER audit_records_keep_first BEFORE INSERT ON audit_records "
        f"WHEN EXISTS (SELECT 1 FROM audit_records WHERE {condition}) "
        "BEGIN SELECT RAISE(IGNORE); END"
    )


def upgrade() -> None:
    if op.get_bind().dialect.name == "sqlite":
        _replace_trigger(KEEP_FIRST_BY_COLUMNS)


def downgrade() -> None:
    if op.get_bind().dialect.name == "sqlite":
        _replace_trigger(KEEP_FIRST_BY_BODY)
