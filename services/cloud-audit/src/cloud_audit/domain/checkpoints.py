"""Does the stored chain reach what its MEC signed? Checkpoints against a run's chains (pure, no database).

A checkpoint is the MEC's signed (seq, head hash, count) of its chain. Someone with the database but not
the MEC's key can delete the chain's last records (the chain then stops short of the checkpoint) or rewrite
records and recompute every hash after them (the record at the checkpoint's seq then has another hash): both
are found here. Deleting the checkpoints too is what the run's final checkpoint is for: a run whose result
is stored but of which a MEC has no final checkpoint is reported (`no_final_checkpoint`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

from mindcavs_proto import SignedCheckpoint
from mindcavs_proto.security import Certificate, Envelope, Reason, Verifier, message_digest, record_digest

from .verify import ChainSummary, Problem

KIND = "audit-checkpoint"


@dataclass(frozen=True)
class CheckpointFinding:
    """One stored checkpoint of a run, and what verification found."""

    mec_id: str
    seq: int
    head_hash: str
    count: int
    final: bool
    signature: str  # "valid", "unchecked" (no trusted root configured) or the refusal reason
    reached: bool  # the stored chain holds a record at `seq` with `head_hash`, and `count` records through it


@dataclass(frozen=True)
class CheckpointReport:
    findings: list[CheckpointFinding]
    problems: list[Problem]
    authenticated: dict[str, bool]  # per MEC of the run: its records are covered by a valid checkpoint or signature


class CheckpointJudge:
    """Verifies checkpoint signatures against the trusted roots, with the certificates the store kept."""

    def __init__(self, roots: Iterable[Certificate], certificates: Iterable[Certificate]) -> None:
        certs = list(certificates)
        self._verifiers = [Verifier(root, certs) for root in roots]

    @property
    def configured(self) -> bool:
        return bool(self._verifiers)

    def record_ok(self, envelope: Envelope | None, record_hash: str, mec_id: str) -> bool:
        """Whether a stored record's envelope verifies under a trusted root (its body was checked by the caller)."""
        if envelope is None:
            return False
        for verifier in self._verifiers:
            if verifier.authorise("audit-record", envelope, mec_id) and verifier.signature_ok(
                "audit-record", record_digest(record_hash), envelope
            ):
                return True
        return False

    def check(self, signed: SignedCheckpoint) -> str:
        if not self._verifiers:
            return "unchecked"
        reasons = []
        for verifier in self._verifiers:
            verdict = verifier.verify(KIND, message_digest(signed.checkpoint), signed.envelope,
                                      subject=signed.checkpoint.mec_id)
            if verdict:
                return "valid"
            reasons.append(verdict.reason or Reason.BAD_SIGNATURE)
        # the most telling reason: a known signer with a bad signature says more than "unknown elsewhere"
        return next((r.value for r in reasons if r is not Reason.UNKNOWN_SIGNER), Reason.UNKNOWN_SIGNER.value)


def check_run(
    chains: list[ChainSummary],
    checkpoints: dict[str, list[SignedCheckpoint]],
    judge: CheckpointJudge,
    stored_hashes: Callable[[str, list[int]], dict[int, str]],
    stored_count: Callable[[str, int], int],
    last_signature_ok: Callable[[str, int], bool],
    run_finished: bool,
) -> CheckpointReport:
    """Judge a run's chains (one per MEC) against the checkpoints its MECs signed during the run.

    `stored_hashes(mec, seqs)` gives the stored hash at those chain positions (absent: no record there),
    `stored_count(mec, seq)` how many records of the MEC are stored through seq, `last_signature_ok(mec, seq)`
    whether the stored envelope of that record verifies (covering, through the links, the records before it).
    The count is checked at the highest checkpoint only: seqs are unique, so when all of 0..n are stored, all
    of 0..m are for every m below n. A handful of queries per chain, whatever the number of checkpoints.
    """
    findings: list[CheckpointFinding] = []
    problems: list[Problem] = []
    authenticated: dict[str, bool] = {}
    for chain in chains:
        signed_all = sorted(checkpoints.get(chain.mec_id, []), key=lambda s: s.checkpoint.seq)
        hashes = stored_hashes(chain.mec_id, sorted({s.checkpoint.seq for s in signed_all}))
        signatures = [judge.check(s) for s in signed_all]
        valid = [s for s, sig in zip(signed_all, signatures, strict=True) if sig in ("valid", "unchecked")]
        top = valid[-1].checkpoint if valid else None
        top_count = stored_count(chain.mec_id, top.seq) if top is not None else 0
        for signed, signature in zip(signed_all, signatures, strict=True):
            cp = signed.checkpoint
            found = hashes.get(cp.seq)
            count_ok = cp is not top or top_count == cp.count
            reached = found == cp.head_hash and count_ok
            findings.append(CheckpointFinding(cp.mec_id, cp.seq, cp.head_hash, cp.count, cp.final, signature, reached))
            if signature not in ("valid", "unchecked"):
                problems.append(Problem(cp.mec_id, cp.seq, "bad_checkpoint", f"checkpoint signature: {signature}"))
            elif found is None or cp.seq > chain.last_seq:
                detail = (f"the MEC signed a head at seq {cp.seq} ({cp.count} records); the stored chain stops "
                          f"at seq {chain.last_seq}: records were removed")
                problems.append(Problem(cp.mec_id, min(cp.seq, chain.last_seq + 1), "truncated", detail))
            elif found != cp.head_hash:
                detail = f"the MEC signed head hash {cp.head_hash} at seq {cp.seq}; the stored record hashes to {found}"
                problems.append(Problem(cp.mec_id, cp.seq, "checkpoint_mismatch", detail))
            elif not count_ok:
                detail = f"the MEC signed {cp.count} records through seq {cp.seq}; {top_count} stored"
                problems.append(Problem(cp.mec_id, cp.seq, "checkpoint_mismatch", detail))
        trusted = valid if judge.configured else []
        if run_finished and judge.configured and not any(s.checkpoint.final for s in trusted):
            problems.append(Problem(chain.mec_id, chain.last_seq, "no_final_checkpoint",
                                    "the run is finished but this MEC's signed final checkpoint is not stored"))
        covered = any(s.checkpoint.seq == chain.last_seq for s in trusted)
        authenticated[chain.mec_id] = judge.configured and (covered or last_signature_ok(chain.mec_id, chain.last_seq))
    return CheckpointReport(findings, problems, authenticated)
