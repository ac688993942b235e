"""Durable local state of the arbiter: an append-only JSON-lines journal of D and the audit chain position."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from .journal import ChainEntry, JournalEntry, JournalError, SnapshotEntry, from_line, to_line

log = logging.getLogger(__name__)

COMPACT_AFTER = 5000  # entries; then the journal is rewritten as one snapshot
COMPACT_AFTER_BYTES = 32 * 1024 * 1024  # or this much appended (staged audit records are 1 kB to 0.3 MB each)


class StateJournal:
    """`<dir>/<mec_id>-state.jsonl`: one entry (`mec_arbiter.journal`) per line, applied in order by the service.

    Entries: `SnapshotEntry` (everything, written at start, at every run start and on compaction),
    `DecisionEntry` (what one decision changed in D, written before the reply leaves the process), `StagedEntry`
    (its sealed audit records, also before the reply), `ChainEntry` (the audit chain position, written once the
    batch's records are spooled, before they are published), `DropEntry` (a vehicle left).
    Appends are flushed to the OS (they survive the process being killed); a snapshot is written to a
    temporary file, fsynced and renamed over the journal, so a crash leaves either the old or the new one.
    A torn last line (the process died mid-write) is ignored on load.
    """

    def __init__(self, directory: Path, mec_id: str) -> None:
        self.path = directory / f"{mec_id}-state.jsonl"
        self._legacy = directory / f"{mec_id}-chain.json"
        directory.mkdir(parents=True, exist_ok=True)
        self._file = None
        self._lines = 0
        self._appended_bytes = 0

    def load(self) -> list[JournalEntry]:
        """Every readable entry, in order (a pre-journal chain file counts as one `ChainEntry`)."""
        entries: list[JournalEntry] = []
        if self._legacy.is_file() and not self.path.is_file():
            state = json.loads(self._legacy.read_text(encoding="utf-8"))
            entries.append(ChainEntry(int(state["next_seq"]), str(state["last_hash"])))
        if self.path.is_file():
            with self.path.open(encoding="utf-8") as f:
                for number, line in enumerate(f, start=1):
                    try:
                        entries.append(from_line(line))
                    except json.JSONDecodeError:
                        log.warning("%s:%d: unreadable journal line ignored (torn write?)", self.path, number)
                    except JournalError as exc:
                        log.warning("%s:%d: journal line ignored: %s", self.path, number, exc)
        return entries

    def rewrite(self, snapshot: SnapshotEntry) -> None:
        """Replace the journal by one snapshot entry (atomically)."""
        self.close()
        tmp = self.path.with_suffix(".tmp")
        with tmp.open("w", encoding="utf-8") as f:
            f.write(to_line(snapshot))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        self._lines = 1
        self._appended_bytes = 0

    def append(self, entry: JournalEntry) -> None:
        """Append one entry and flush it to the OS."""
        if self._file is None:
            self._file = self.path.open("a", encoding="utf-8")
        line = to_line(entry)
        self._file.write(line)
        self._file.flush()
        self._lines += 1
        self._appended_bytes += len(line)

    @property
    def needs_compaction(self) -> bool:
        return self._lines > COMPACT_AFTER or self._appended_bytes > COMPACT_AFTER_BYTES

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
