"""The audit spool: committed records survive a reopen, acks drop exactly what they cover, resend order is seq order."""

from __future__ import annotations

import sqlite3
import time

import pytest
from mec_arbiter.spool import AuditSpool, acknowledged
from mindcavs_proto import AuditAck, SeqRange

from .test_arbiter_replay import _decided


def _ack(highest, missing=(), through=None, **kw) -> AuditAck:
    if through is None:
        through = (missing[0][0] - 1) if missing else (highest if highest is not None else -1)
    return AuditAck(
        mec_id="mec-1",
        stored_through_seq=through,
        highest_seq=highest,
        missing=tuple(SeqRange(first=a, last=b) for a, b in missing),
        records=0,
        wall_time_unix_s=time.time(),
        **kw,
    )


@pytest.fixture
def records(build):
    """Four sealed records (seq 0..3) of a real arbiter, with the bytes that would be published."""
    out = [record for _, record in _decided(build)]
    assert [r.seq for r in out] == [0, 1, 2, 3]
    return out


def _bodies(records):
    return [r.model_dump_json().encode() for r in records]


def test_put_is_committed_and_survives_a_reopen(tmp_path, records):
    path = tmp_path / "mec-1-spool.sqlite"
    spool = AuditSpool(path)
    spool.put(records, _bodies(records))
    # another connection (another process) sees the rows at once: the transaction is committed
    with sqlite3.connect(path) as other:
        assert [s for (s,) in other.execute("SELECT seq FROM records ORDER BY seq")] == [0, 1, 2, 3]
        assert other.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    spool.close()
    again = AuditSpool(path)
    assert again.seqs() == [0, 1, 2, 3] and again.last() == (3, records[-1].hash)
    assert [p.body for p in again.pending()] == _bodies(records)
    again.close()


@pytest.mark.parametrize(
    ("ack", "expected"),
    [
        (_ack(None, through=-1), []),
        (_ack(5), [0, 1, 2, 3, 4, 5]),
        (_ack(5, [(1, 2)]), [0, 3, 4, 5]),
        (_ack(3, [(0, 0), (3, 3)]), [1, 2]),
        (_ack(5, [(1, 1)], missing_truncated=True), [0]),  # after the last listed range nothing is known
        (_ack(5, [(4, 4)], missing_truncated=True), [0, 1, 2, 3]),
    ],
)
def test_acknowledged_is_what_the_ack_covers(ack, expected):
    assert acknowledged(ack, [0, 1, 2, 3, 4, 5, 6, 7]) == expected


def test_acknowledge_drops_covered_records_and_keeps_missing_ones(records):
    spool = AuditSpool(None)
    spool.put(records, _bodies(records))
    result = spool.acknowledge(_ack(2, [(1, 1)]))
    assert result.dropped == 2 and spool.seqs() == [1, 3]
    assert spool.acknowledge(_ack(2, [(1, 1)])).dropped == 0  # the same ack again changes nothing
    assert spool.acknowledge(_ack(None, through=-1)).dropped == 0
    assert spool.acknowledge(_ack(3)).dropped == 2 and spool.count() == 0


def test_a_refused_conflicting_copy_is_kept_aside_and_a_fork_is_reported(tmp_path, records):
    path = tmp_path / "s.sqlite"
    spool = AuditSpool(path)
    spool.put(records, _bodies(records))
    result = spool.acknowledge(_ack(3, conflicts=(2,), stored_through_hash="f" * 64))
    assert result.conflicts == (2,) and result.fork_at == 3 and spool.count() == 0
    with sqlite3.connect(path) as other:
        assert [s for (s,) in other.execute("SELECT seq FROM conflicts")] == [2]
    spool.close()


def test_pending_is_in_seq_order_and_can_skip_what_was_sent_recently(records):
    spool = AuditSpool(None)
    spool.put(list(reversed(records)), list(reversed(_bodies(records))))
    assert [p.seq for p in spool.pending()] == [0, 1, 2, 3]
    assert [p.seq for p in spool.pending(after_seq=1)] == [2, 3]
    assert [p.seq for p in spool.pending(limit=3)] == [0, 1, 2]
    spool.mark_sent([0, 2], at=100.0)
    spool.mark_sent([1], at=200.0)
    assert [p.seq for p in spool.pending(sent_before=150.0)] == [0, 2, 3]  # 3 was never sent
    assert [p.seq for p in spool.pending(sent_before=150.0, limit=1, after_seq=0)] == [2]
