"""Alembic migrations of the audit store (run by `cloud-audit migrate` or at start; see cloud_audit.migrate)."""
