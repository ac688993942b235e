"""Durable audit spool of the never-lost protocol: every record kept in SQLite (WAL) until the cloud acknowledges it."""

from __future__ import annotations

import logging
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from mindcavs_proto import AuditAck, AuditRecord

log = logging.getLogger(__name__)

SCHEMA = """
CREATE TABLE IF NOT EXISTS records (
    seq INTEGER PRIMARY KEY,
    record_id TEXT NOT NULL,
    hash TEXT NOT NULL,
    body BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS conflicts (
    seq INTEGER PRIMARY KEY,
    record_id TEXT NOT NULL,
    hash TEXT NOT NULL,
    body BLOB NOT NULL,
    noted_unix_s REAL NOT NULL
);
"""


@dataclass(frozen=True)
class Spooled:
    """One spooled record: its sequence number, hash and the exact bytes that are (re)published."""

    seq: int
    hash: str
    body: bytes


@dataclass(frozen=True)
class AckResult:
    """What one acknowledgement did to the spool."""

    dropped: int
    conflicts: tuple[int, ...] = ()
    fork_at: int | None = None  # a seq whose stored hash is not ours (the chains differ from there on)


def acknowledged(ack: AuditAck, seqs: list[int]) -> list[int]:
    """Which of `seqs` the ack says are stored: <= highest_seq and in none of the missing ranges.

    With `missing_truncated` only the listed ranges are known, so nothing after the last listed range counts
    (beyond the gap-free prefix `stored_through_seq`, which is always stored).
    """
    if ack.highest_seq is None:
        return [s for s in seqs if s <= ack.stored_through_seq]
    bound = ack.highest_seq
    if ack.missing_truncated and ack.missing:
        bound = min(bound, max(r.last for r in ack.missing))
    ranges = sorted((r.first, r.last) for r in ack.missing)
    out = []
    for seq in seqs:
        if seq <= ack.stored_through_seq:
            out.append(seq)
        elif seq <= bound and not any(a <= seq <= b for a, b in ranges):
            out.append(seq)
    return out


class AuditSpool:
    """`<dir>/<mec_id>-spool.sqlite` (or in memory without a folder): records not yet acknowledged by the cloud.

    `put` commits (WAL, synchronous=FULL) before it returns, so a record that was published is on disk first.
    `acknowledge` drops what an AuditAck covers; a seq the cloud holds a different copy of (`conflicts`) moves
    to the `conflicts` table (kept as evidence, never resent). Thread-safe: one connection behind a lock.
    The in-memory send times decide what a periodic resend repeats (a new process has sent nothing yet).
    """

    def __init__(self, path: Path | None) -> None:
        self.path = path
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(str(path) if path is not None else ":memory:", check_same_thread=False)
        self._lock = threading.Lock()
        with self._lock:
            if path is not None:
                self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(SCHEMA)
            self._db.commit()
        self._sent: dict[int, float] = {}  # seq -> time.monotonic() of its last (re)publication

    @property
    def durable(self) -> bool:
        return self.path is not None

    def put(self, records: list[AuditRecord], bodies: list[bytes]) -> None:
        """Store records (with the bytes that will be published) in one committed transaction."""
        rows = [(r.seq, r.record_id, r.hash, b) for r, b in zip(records, bodies, strict=True)]
        with self._lock:
            with self._db:  # one transaction, committed (and synced) on exit
                self._db.executemany(
                    "INSERT OR REPLACE INTO records (seq, record_id, hash, body) VALUES (?, ?, ?, ?)", rows
                )

    def mark_sent(self, seqs: list[int], at: float | None = None) -> None:
        now = time.monotonic() if at is None else at
        with self._lock:
            for seq in seqs:
                self._sent[seq] = now

    def acknowledge(self, ack: AuditAck) -> AckResult:
        """Drop every spooled record the ack covers; move refused conflicting copies aside; detect a fork."""
        bound = max(ack.stored_through_seq, ack.highest_seq if ack.highest_seq is not None else -1)
        with self._lock:
            rows = self._db.execute("SELECT seq, hash FROM records WHERE seq <= ? ORDER BY seq", (bound,)).fetchall()
            ours = dict(rows)
            fork_at = None
            if ack.stored_through_hash is not None and ack.stored_through_seq in ours:
                if ours[ack.stored_through_seq] != ack.stored_through_hash:
                    fork_at = ack.stored_through_seq
            conflicts = tuple(s for s in ack.conflicts if s in ours)
            drop = acknowledged(ack, list(ours))
            with self._db:
                if conflicts:
                    now = time.time()
                    self._db.executemany(
                        "INSERT OR REPLACE INTO conflicts SELECT seq, record_id, hash, body, ? "
                        "FROM records WHERE seq = ?",
                        [(now, s) for s in conflicts],
                    )
                self._db.executemany("DELETE FROM records WHERE seq = ?", [(s,) for s in drop])
            for seq in drop:
                self._sent.pop(seq, None)
        return AckResult(len(drop), conflicts, fork_at)

    def pending(self, after_seq: int = -1, limit: int = 256, sent_before: float | None = None) -> list[Spooled]:
        """Up to `limit` spooled records with seq > `after_seq`, in seq order.

        With `sent_before` only those not (re)published since that time (time.monotonic()) are returned.
        """
        out: list[Spooled] = []
        cursor = after_seq
        while len(out) < limit:
            with self._lock:
                rows = self._db.execute(
                    "SELECT seq, hash, body FROM records WHERE seq > ? ORDER BY seq LIMIT ?", (cursor, limit)
                ).fetchall()
                sent = dict(self._sent) if sent_before is not None else {}
            if not rows:
                break
            for seq, hash_, body in rows:
                if sent_before is None or sent.get(seq, float("-inf")) < sent_before:
                    out.append(Spooled(int(seq), str(hash_), bytes(body)))
                    if len(out) == limit:
                        break
            cursor = int(rows[-1][0])
        return out

    def count(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM records").fetchone()[0])

    def seqs(self) -> list[int]:
        with self._lock:
            return [int(s) for (s,) in self._db.execute("SELECT seq FROM records ORDER BY seq")]

    def last(self) -> tuple[int, str] | None:
        """(seq, hash) of the highest spooled record, if any (a restart resumes the chain after it)."""
        with self._lock:
            row = self._db.execute("SELECT seq, hash FROM records ORDER BY seq DESC LIMIT 1").fetchone()
        return (int(row[0]), str(row[1])) if row else None

    def close(self) -> None:
        with self._lock:
            self._db.close()
