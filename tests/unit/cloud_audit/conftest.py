"""Fixtures of the cloud-audit unit tests: a store on a fresh SQLite file."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from cloud_audit.store import AuditStore


@pytest.fixture
def store(tmp_path: Path) -> Iterator[AuditStore]:
    """An empty store in a temporary SQLite file, closed after the test."""
    with AuditStore(f"sqlite:///{tmp_path / 'audit.sqlite'}") as s:
        yield s
