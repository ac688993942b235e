"""Identities and signed envelopes: a trust root, certificates, a Signer and a Verifier in IEEE 1609.2 order.

New keys are ECDSA P-256 with deterministic (RFC 6979) signatures, as 1609.2's; Ed25519 keys of earlier key sets
still verify (docs/security.md says why). A certificate names a participant (`subject`), its role,
its permissions and its validity, and is signed by the deployment's root. An envelope carries the signer,
the digest of its certificate, a generation time, a per-signer sequence number and the signature over a
domain-separated input (`kind` of message, the envelope fields and the message digest), so a signature
made for one kind of message can never be passed off as another.
"""

from __future__ import annotations

import base64
import hashlib
import json
import logging
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.asymmetric.utils import decode_dss_signature, encode_dss_signature
from pydantic import Field, ValidationError

from .base import WireModel

log = logging.getLogger(__name__)

SIGNING_DOMAIN = b"mindcavs/@v1/signed\x00"
DIGEST_CHARS = 16  # a certificate digest is the first 8 bytes of its SHA-256, as 1609.2's HashedId8
REPLAY_WINDOW = 4096  # sequence numbers remembered per signer (out-of-order delivery inside it is fine)
PERMISSION_EMERGENCY = "emergency"  # a vehicle may claim the emergency priority class


class Role(StrEnum):
    ROOT = "root"
    VEHICLE = "vehicle"
    MEC = "mec"
    CONDUCTOR = "conductor"
    CLOUD_AUDIT = "cloud-audit"
    RERUN_BRIDGE = "rerun-bridge"


class Reason(StrEnum):
    """Why a verification failed, in the order they are checked."""

    UNKNOWN_SIGNER = "unknown_signer"  # no certificate with that digest, or it names another subject
    BAD_CERTIFICATE = "bad_certificate"  # not signed by the trust root
    EXPIRED_CERTIFICATE = "expired_certificate"  # outside its validity
    NOT_PERMITTED = "not_permitted"  # the signer's role may not say this kind of message
    WRONG_SUBJECT = "wrong_subject"  # a vehicle (or MEC) speaking for another id
    STALE = "stale"  # generated too long ago
    FUTURE = "future"  # generated too far in the future
    REPLAY = "replay"  # this signer's sequence number was seen already (or fell out of the window)
    BAD_SIGNATURE = "bad_signature"
    BAD_CONTENT = "bad_content"  # an audit record whose content does not hash to the hash its MEC signed
    UNSIGNED = "unsigned"  # no envelope where one is required


@dataclass(frozen=True)
class Rule:
    """Who may sign a kind of message and how it is checked.

    `own_subject`: the message names a subject (vehicle id, MEC id) that must be the signer's own.
    `past_s`/`future_s`: the generation-time window (None: not checked, for stored evidence resent later).
    `replay`: the per-signer sequence number must be new.
    """

    roles: frozenset[Role]
    own_subject: bool = False
    past_s: float | None = 2.0
    future_s: float | None = 0.04
    replay: bool = True


# Lockstep messages (ticks, controls, requests, decisions, directives) are verified when they arrive, and
# replays inside a run are stopped by the sequence window. Their freshness window is wider than a CAM's: on a
# loaded machine a subscriber thread can be starved for seconds, and dropping one genuine tick would stall the
# lockstep, so the run's outcome would depend on the machine's load. 30 s still refuses a message recorded in
# an earlier run and replayed to a verifier that restarted (and so forgot its window).
LOCKSTEP_PAST_S = 30.0
LOCKSTEP_FUTURE_S = 1.0  # clocks of one host or of NTP-synced hosts; 1609.2 assumes synchronised time

# Every kind of signed message and its rule. Audit records and checkpoints are evidence: the spool resends
# them long after they were made, and a second copy is a duplicate the store skips, so neither time nor
# sequence is checked on them.
RULES: Mapping[str, Rule] = {
    "audit-record": Rule(frozenset({Role.MEC}), own_subject=True, past_s=None, future_s=None, replay=False),
    "audit-checkpoint": Rule(frozenset({Role.MEC}), own_subject=True, past_s=None, future_s=None, replay=False),
    "audit-ack": Rule(frozenset({Role.CLOUD_AUDIT}), past_s=60.0, future_s=1.0),
    "decision": Rule(frozenset({Role.MEC}), past_s=LOCKSTEP_PAST_S, future_s=LOCKSTEP_FUTURE_S),
    "error-reply": Rule(frozenset({Role.MEC}), past_s=LOCKSTEP_PAST_S, future_s=LOCKSTEP_FUTURE_S),
    "status": Rule(frozenset({Role.MEC}), past_s=LOCKSTEP_PAST_S, future_s=LOCKSTEP_FUTURE_S),
    "directive": Rule(frozenset({Role.MEC}), past_s=LOCKSTEP_PAST_S, future_s=LOCKSTEP_FUTURE_S),
    # a region's boundary plans: only that region's MEC (the key names the region, `handover_signer` its MEC)
    "handover": Rule(frozenset({Role.MEC}), own_subject=True, past_s=LOCKSTEP_PAST_S, future_s=LOCKSTEP_FUTURE_S),
    "tick": Rule(frozenset({Role.CONDUCTOR}), past_s=LOCKSTEP_PAST_S, future_s=LOCKSTEP_FUTURE_S),
    # what the conductor sends the store: resent after an audit outage, and the store keeps the first copy
    "run-result": Rule(frozenset({Role.CONDUCTOR}), past_s=None, future_s=None, replay=False),
    "manifest": Rule(frozenset({Role.CONDUCTOR}), past_s=None, future_s=None, replay=False),
    "telemetry": Rule(frozenset({Role.CONDUCTOR}), past_s=None, future_s=None, replay=False),
    "intent": Rule(frozenset({Role.VEHICLE}), own_subject=True, past_s=LOCKSTEP_PAST_S, future_s=LOCKSTEP_FUTURE_S),
    "request": Rule(frozenset({Role.VEHICLE}), own_subject=True, past_s=LOCKSTEP_PAST_S,
                    future_s=LOCKSTEP_FUTURE_S),
    "control": Rule(frozenset({Role.VEHICLE}), own_subject=True, past_s=LOCKSTEP_PAST_S,
                    future_s=LOCKSTEP_FUTURE_S),
}


# One signature serves a decision and its audit record: the arbiter seals the record before it replies, so it
# signs the pair (the reply's payload digest, the record's hash) once, as this kind, and the same envelope goes
# with the reply and with the record. A receiver checks its own half (PAIR_HALF[kind]) against what it holds and
# applies its own kind's rule (a vehicle: "decision", fresh and not replayed; cloud-audit: "audit-record").
PAIR_KIND = "decision-record"
PAIR_HALF: Mapping[str, int] = {"decision": 0, "audit-record": 1}
_PAIR_TAG = b"mindcavs/@v1/decision-record\x00"


def pair_digest(decision_digest: bytes, record_digest_: bytes) -> bytes:
    """What a paired envelope signs: both halves, in order, under their own tag."""
    return hashlib.sha256(_PAIR_TAG + decision_digest + record_digest_).digest()


class SecurityError(ValueError):
    """A key, certificate or bundle file that cannot be used; the message names the file."""


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _unb64(text: str) -> bytes:
    return base64.b64decode(text.encode("ascii"), validate=True)


def canonical_json(data: object) -> bytes:
    return json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode("utf-8")


def message_digest(message: WireModel) -> bytes:
    """SHA-256 of a message's canonical JSON (what an envelope signs for every kind but audit records)."""
    return hashlib.sha256(canonical_json(message.model_dump(mode="json"))).digest()


def payload_digest(payload: bytes) -> bytes:
    """SHA-256 of the exact bytes sent (what the envelope attached to a bus message signs)."""
    return hashlib.sha256(payload).digest()


def record_digest(record_hash: str) -> bytes:
    """An audit record is signed through its chain hash, which covers every other field (check it first)."""
    return bytes.fromhex(record_hash)


class Algorithm(StrEnum):
    """Signature algorithms a certificate may name."""

    ED25519 = "ed25519"
    P256 = "ecdsa-p256"  # ECDSA over NIST P-256 with SHA-256, signatures r || s (64 bytes), as IEEE 1609.2


# P-256 for new keys: OpenSSL verifies it about twice as fast as Ed25519 on this machine (87 vs 178 µs), and a
# verification is what every message costs its receiver; RFC 6979 nonces remove ECDSA's weak-nonce hazard.
DEFAULT_ALGORITHM = Algorithm.P256
PrivateKey = Ed25519PrivateKey | ec.EllipticCurvePrivateKey
PublicKey = Ed25519PublicKey | ec.EllipticCurvePublicKey
_ECDSA = ec.ECDSA(hashes.SHA256(), deterministic_signing=True)
_P256_HALF = 32


def generate_key(algorithm: Algorithm = DEFAULT_ALGORITHM) -> PrivateKey:
    return ec.generate_private_key(ec.SECP256R1()) if algorithm is Algorithm.P256 else Ed25519PrivateKey.generate()


def algorithm_of(key: PrivateKey | PublicKey) -> Algorithm:
    return Algorithm.ED25519 if isinstance(key, Ed25519PrivateKey | Ed25519PublicKey) else Algorithm.P256


def sign_bytes(key: PrivateKey, data: bytes) -> bytes:
    if isinstance(key, Ed25519PrivateKey):
        return key.sign(data)
    r, s = decode_dss_signature(key.sign(data, _ECDSA))
    return r.to_bytes(_P256_HALF, "big") + s.to_bytes(_P256_HALF, "big")


def verify_bytes(key: PublicKey, signature: bytes, data: bytes) -> None:
    """Raises InvalidSignature (or ValueError for a malformed one) unless `signature` is `key`'s over `data`."""
    if isinstance(key, Ed25519PublicKey):
        key.verify(signature, data)
        return
    if len(signature) != 2 * _P256_HALF:
        raise InvalidSignature
    r, s = int.from_bytes(signature[:_P256_HALF], "big"), int.from_bytes(signature[_P256_HALF:], "big")
    key.verify(encode_dss_signature(r, s), data, _ECDSA)


def public_key_bytes(key: PublicKey) -> bytes:
    """Raw Ed25519 key, or the compressed P-256 point (33 bytes)."""
    if isinstance(key, Ed25519PublicKey):
        return key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return key.public_bytes(serialization.Encoding.X962, serialization.PublicFormat.CompressedPoint)


def load_public_key(algorithm: Algorithm, raw: bytes) -> PublicKey:
    if algorithm is Algorithm.ED25519:
        return Ed25519PublicKey.from_public_bytes(raw)
    return ec.EllipticCurvePublicKey.from_encoded_point(ec.SECP256R1(), raw)


class Certificate(WireModel):
    """A participant's public key, role, permissions and validity, signed by the trust root."""

    version: int = 1
    subject: str = Field(description="Participant id: a vehicle id, a MEC id, sim-conductor, cloud-audit, ...")
    role: Role
    permissions: tuple[str, ...] = ()
    public_key: str = Field(description="The public key, base64: raw for Ed25519, the compressed point for P-256")
    # Omitted for Ed25519, so certificates issued before P-256 keep their bytes, digest and signature.
    algorithm: Algorithm = Field(default=Algorithm.ED25519, exclude_if=lambda value: value is Algorithm.ED25519)
    not_before_unix_s: float
    not_after_unix_s: float
    issuer: str = Field(description="Digest of the root certificate (the root's own: empty)")
    signature: str = Field(default="", description="The root's signature over the other fields, base64")

    def tbs(self) -> bytes:
        """The bytes the root signs: canonical JSON of every field but the signature."""
        return b"mindcavs/@v1/certificate\x00" + canonical_json(self.model_dump(mode="json", exclude={"signature"}))

    @property
    def digest(self) -> str:
        return hashlib.sha256(canonical_json(self.model_dump(mode="json"))).hexdigest()[:DIGEST_CHARS]

    def key(self) -> PublicKey:
        return load_public_key(self.algorithm, _unb64(self.public_key))

    def valid_at(self, unix_s: float) -> bool:
        return self.not_before_unix_s <= unix_s <= self.not_after_unix_s


class TrustBundle(WireModel):
    """What a verifier loads: the root certificate and every participant's certificate."""

    root: Certificate
    certificates: tuple[Certificate, ...] = ()


class Envelope(WireModel):
    """Who signed a message, with which certificate, when, as its how-many-th message, and the signature."""

    signer: str
    cert: str = Field(description="Digest of the signer's certificate")
    generation_time_us: int = Field(ge=0, description="Wall-clock generation time, microseconds since the epoch")
    seq: int = Field(ge=0, description="Per-signer sequence number, strictly increasing")
    signature: str = Field(description="The signature (64 bytes), base64")
    # Omitted unless paired, so every other envelope keeps its bytes.
    pair: tuple[str, str] | None = Field(
        default=None, exclude_if=lambda value: value is None,
        description="A decision and its audit record signed at once (kind decision-record): the decision "
                    "payload's SHA-256 and the record's hash, hex",
    )


def signing_input(kind: str, signer: str, cert: str, generation_time_us: int, seq: int, digest: bytes) -> bytes:
    """Domain tag, kind, envelope fields and the message digest, unambiguously joined (NUL cannot occur)."""
    head = "\x00".join((kind, signer, cert, str(generation_time_us), str(seq)))
    return SIGNING_DOMAIN + head.encode("utf-8") + b"\x00" + digest


class TrustRoot:
    """The deployment's root key: issues the participants' certificates (kept by `mindcavs keys init`)."""

    def __init__(self, private_key: PrivateKey, certificate: Certificate) -> None:
        self.private_key = private_key
        self.certificate = certificate

    @classmethod
    def generate(
        cls, lifetime_s: float, now_unix_s: float | None = None, algorithm: Algorithm = DEFAULT_ALGORITHM
    ) -> TrustRoot:
        now = time.time() if now_unix_s is None else now_unix_s
        key = generate_key(algorithm)
        cert = Certificate(
            subject="root", role=Role.ROOT, public_key=_b64(public_key_bytes(key.public_key())),
            algorithm=algorithm, not_before_unix_s=now, not_after_unix_s=now + lifetime_s, issuer="",
        )
        cert = cert.model_copy(update={"signature": _b64(sign_bytes(key, cert.tbs()))})
        return cls(key, cert)

    def issue(
        self, subject: str, role: Role, public_key: PublicKey, *, lifetime_s: float,
        permissions: Iterable[str] = (), now_unix_s: float | None = None,
    ) -> Certificate:
        now = time.time() if now_unix_s is None else now_unix_s
        cert = Certificate(
            subject=subject, role=role, permissions=tuple(sorted(set(permissions))),
            public_key=_b64(public_key_bytes(public_key)), algorithm=algorithm_of(public_key), not_before_unix_s=now,
            not_after_unix_s=min(now + lifetime_s, self.certificate.not_after_unix_s),
            issuer=self.certificate.digest,
        )
        return cert.model_copy(update={"signature": _b64(sign_bytes(self.private_key, cert.tbs()))})


class Signer:
    """Signs messages as one participant; thread-safe (the sequence number is taken under a lock).

    The sequence starts at the current time in microseconds, so a restarted process that keeps its key
    still counts above what verifiers remember of it (unless it signed more than a million messages a second).
    """

    def __init__(
        self, private_key: PrivateKey, certificate: Certificate, clock: Callable[[], float] = time.time
    ) -> None:
        if (algorithm_of(private_key) is not certificate.algorithm
                or public_key_bytes(private_key.public_key()) != _unb64(certificate.public_key)):
            raise SecurityError(f"the key does not belong to the certificate of {certificate.subject}")
        self.private_key = private_key
        self.certificate = certificate
        self.subject = certificate.subject
        self.cert_digest = certificate.digest
        self._clock = clock
        self._lock = threading.Lock()
        self._seq = int(clock() * 1e6)

    def sign(self, kind: str, digest: bytes) -> Envelope:
        return self._sign(kind, digest, None)

    def sign_pair(self, decision_digest: bytes, record_digest_: bytes) -> Envelope:
        """One envelope for a decision reply and its audit record (see PAIR_KIND)."""
        return self._sign(PAIR_KIND, pair_digest(decision_digest, record_digest_),
                          (decision_digest.hex(), record_digest_.hex()))

    def _sign(self, kind: str, digest: bytes, pair: tuple[str, str] | None) -> Envelope:
        with self._lock:
            self._seq += 1
            seq = self._seq
        generated = int(self._clock() * 1e6)
        data = signing_input(kind, self.subject, self.cert_digest, generated, seq, digest)
        return Envelope(
            signer=self.subject, cert=self.cert_digest, generation_time_us=generated, seq=seq,
            signature=_b64(sign_bytes(self.private_key, data)), pair=pair,
        )


@dataclass
class _Known:
    """A certificate checked against the root once, with its loaded public key (what makes verifying cheap)."""

    certificate: Certificate
    key: PublicKey | None
    chain_ok: bool


@dataclass
class _Window:
    """Sliding replay window of one signer: the highest sequence seen and which of the last ones were seen."""

    highest: int = -1
    seen: set[int] = field(default_factory=set)

    def accept(self, seq: int) -> bool:
        if seq <= self.highest - REPLAY_WINDOW or seq in self.seen:
            return False
        self.seen.add(seq)
        if seq > self.highest:
            self.highest = seq
            if len(self.seen) > 2 * REPLAY_WINDOW:
                floor = self.highest - REPLAY_WINDOW
                self.seen = {s for s in self.seen if s > floor}
        return True


@dataclass(frozen=True)
class Verdict:
    ok: bool
    reason: Reason | None = None
    detail: str = ""
    certificate: Certificate | None = None

    def __bool__(self) -> bool:
        return self.ok


class Verifier:
    """Checks envelopes against one trust root, in 1609.2 order; thread-safe.

    1. the signer is known and its certificate chains to the root (and is valid now);
    2. its role may say this kind of message, for this subject;
    3. fresh (generation time inside the kind's window);
    4. not a replay (per-signer sequence number);
    5. the signature is valid.
    A failure returns a Verdict with its reason, adds one to that reason's counter and is logged once per
    signer and reason (later ones are only counted). Nothing here raises on bad input.
    """

    def __init__(
        self, root: Certificate, certificates: Iterable[Certificate] = (), *,
        clock: Callable[[], float] = time.time, rules: Mapping[str, Rule] = RULES,
    ) -> None:
        self.root = root
        self.root_digest = root.digest
        self._root_key = root.key()
        if not self._root_signed(root):
            raise SecurityError("the root certificate is not self-signed by its key")
        self._clock = clock
        self.rules = rules
        self._lock = threading.Lock()
        self._known: dict[str, _Known] = {}
        self._windows: dict[str, _Window] = {}
        self._logged: set[tuple[str, Reason]] = set()
        self.counts: dict[str, int] = {}
        self.accepted = 0
        for cert in certificates:
            self.add(cert)

    @classmethod
    def from_bundle(cls, bundle: TrustBundle, **kwargs: Any) -> Verifier:
        return cls(bundle.root, bundle.certificates, **kwargs)

    def add(self, cert: Certificate) -> bool:
        """Learn a certificate (checked against the root once); False if the root did not sign it."""
        try:
            key: PublicKey | None = cert.key()
        except ValueError:
            key = None
        chain_ok = key is not None and cert.issuer == self.root_digest and self._root_signed(cert)
        with self._lock:
            self._known[cert.digest] = _Known(cert, key, chain_ok)
        return chain_ok

    def _root_signed(self, cert: Certificate) -> bool:
        try:
            verify_bytes(self._root_key, _unb64(cert.signature), cert.tbs())
        except (InvalidSignature, ValueError):
            return False
        return True

    def certificate(self, digest: str) -> Certificate | None:
        with self._lock:
            known = self._known.get(digest)
        return known.certificate if known is not None else None

    def permits(self, subject: str, permission: str) -> bool:
        """Whether a certificate of `subject` that chains to the root and is valid now grants `permission`."""
        now = self._clock()
        with self._lock:
            known = list(self._known.values())
        return any(k.chain_ok and k.certificate.subject == subject and permission in k.certificate.permissions
                   and k.certificate.valid_at(now) for k in known)

    def snapshot(self) -> dict[str, int]:
        """Failures per reason so far, and `accepted` (for health and status answers)."""
        with self._lock:
            return {**self.counts, "accepted": self.accepted}

    def count_accepted(self, n: int) -> None:
        """Messages a caller accepted through `authorise` and `signature_ok` (batch checks)."""
        with self._lock:
            self.accepted += n

    def fail(self, reason: Reason, signer: str, kind: str, detail: str = "") -> Verdict:
        """Count and (once per signer and reason) log a refusal; also used by callers for their own checks."""
        with self._lock:
            self.counts[reason.value] = self.counts.get(reason.value, 0) + 1
            first = (signer, reason) not in self._logged
            if first:
                self._logged.add((signer, reason))
        if first:
            log.warning("refused %s signed by %r: %s%s (further ones only counted)", kind, signer, reason.value,
                        f" ({detail})" if detail else "")
        return Verdict(False, reason, detail)

    def authorise(self, kind: str, envelope: Envelope, subject: str | None = None) -> Verdict:
        """Steps 1 and 2 only: known signer chained to the root, valid now, permitted for kind and subject."""
        rule = self.rules.get(kind)
        with self._lock:
            known = self._known.get(envelope.cert)
        if known is None or known.certificate.subject != envelope.signer:
            return self.fail(Reason.UNKNOWN_SIGNER, envelope.signer, kind, f"certificate {envelope.cert}")
        cert = known.certificate
        if not known.chain_ok:
            return self.fail(Reason.BAD_CERTIFICATE, envelope.signer, kind, "not signed by the trust root")
        if rule is None or cert.role not in rule.roles:
            return self.fail(Reason.NOT_PERMITTED, envelope.signer, kind, f"role {cert.role.value}")
        if rule.own_subject and subject != cert.subject:
            return self.fail(Reason.WRONG_SUBJECT, envelope.signer, kind, f"speaks for {subject!r}")
        # Evidence (untimed kinds) is judged by when it was made: a record signed last month by a certificate
        # that has expired since is still that MEC's record. Live messages need a certificate valid now.
        timed = rule.past_s is not None
        if not cert.valid_at(envelope.generation_time_us / 1e6) or (timed and not cert.valid_at(self._clock())):
            return self.fail(Reason.EXPIRED_CERTIFICATE, envelope.signer, kind)
        return Verdict(True, certificate=cert)

    def signature_ok(self, kind: str, digest: bytes, envelope: Envelope) -> bool:
        """Step 5 only (the signer must have been authorised): no counting, no logging."""
        with self._lock:
            known = self._known.get(envelope.cert)
        if known is None or known.key is None:
            return False
        if envelope.pair is not None:
            half = PAIR_HALF.get(kind)
            if half is None or envelope.pair[half] != digest.hex():
                return False
            try:
                halves = bytes.fromhex(envelope.pair[0]), bytes.fromhex(envelope.pair[1])
            except ValueError:
                return False
            kind, digest = PAIR_KIND, pair_digest(*halves)
        data = signing_input(kind, envelope.signer, envelope.cert, envelope.generation_time_us, envelope.seq, digest)
        try:
            verify_bytes(known.key, _unb64(envelope.signature), data)
        except (InvalidSignature, ValueError):
            return False
        return True

    def verify(self, kind: str, digest: bytes, envelope: Envelope | None, subject: str | None = None) -> Verdict:
        """All five steps; the replay window only advances for a message whose signature is valid."""
        if envelope is None:
            return self.fail(Reason.UNSIGNED, "?", kind)
        verdict = self.authorise(kind, envelope, subject)
        if not verdict:
            return verdict
        rule = self.rules[kind]
        generated_s = envelope.generation_time_us / 1e6
        now = self._clock()
        if rule.past_s is not None and generated_s < now - rule.past_s:
            return self.fail(Reason.STALE, envelope.signer, kind, f"{now - generated_s:.3f} s old")
        if rule.future_s is not None and generated_s > now + rule.future_s:
            return self.fail(Reason.FUTURE, envelope.signer, kind, f"{generated_s - now:.3f} s ahead")
        if rule.replay:
            with self._lock:
                window = self._windows.get(envelope.signer)
                fresh = window is None or (
                    envelope.seq > window.highest - REPLAY_WINDOW and envelope.seq not in window.seen
                )
            if not fresh:
                return self.fail(Reason.REPLAY, envelope.signer, kind, f"seq {envelope.seq}")
        if not self.signature_ok(kind, digest, envelope):
            return self.fail(Reason.BAD_SIGNATURE, envelope.signer, kind)
        with self._lock:
            if rule.replay and not self._windows.setdefault(envelope.signer, _Window()).accept(envelope.seq):
                replayed = True  # a copy verified on another thread between the check and here
            else:
                replayed = False
                self.accepted += 1
        if replayed:
            return self.fail(Reason.REPLAY, envelope.signer, kind, f"seq {envelope.seq}")
        return verdict


def verify_attached(
    verifier: Verifier, kind: str, payload: bytes, attachment: bytes | None, subject: str | None = None
) -> Verdict:
    """Verify an envelope sent beside `payload` (a Zenoh attachment): missing or unreadable counts as unsigned."""
    if not attachment:
        return verifier.fail(Reason.UNSIGNED, "?", kind)
    try:
        envelope = Envelope.model_validate_json(attachment, strict=True)
    except ValidationError:
        return verifier.fail(Reason.UNSIGNED, "?", kind, "unreadable envelope")
    return verifier.verify(kind, payload_digest(payload), envelope, subject)



# --- files ---------------------------------------------------------------------------------------------------

def save_private_key(path: Path, key: PrivateKey) -> None:
    """PKCS#8 PEM, unencrypted, readable by its owner only (the folder is the secret: see docs/security.md)."""
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    path.parent.mkdir(parents=True, exist_ok=True)
    path.touch(mode=0o600, exist_ok=True)
    path.chmod(0o600)
    path.write_bytes(pem)


def load_private_key(path: Path) -> PrivateKey:
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise SecurityError(f"cannot read the private key {path}: {exc}") from None
    if not (isinstance(key, Ed25519PrivateKey)
            or (isinstance(key, ec.EllipticCurvePrivateKey) and isinstance(key.curve, ec.SECP256R1))):
        raise SecurityError(f"{path} is not an ECDSA P-256 or Ed25519 private key")
    return key


def load_certificate(path: Path) -> Certificate:
    try:
        return Certificate.model_validate_json(path.read_bytes())
    except (OSError, ValidationError) as exc:
        raise SecurityError(f"cannot read the certificate {path}: {' '.join(str(exc).split())[:200]}") from None


def load_bundle(path: Path) -> TrustBundle:
    try:
        return TrustBundle.model_validate_json(path.read_bytes())
    except (OSError, ValidationError) as exc:
        raise SecurityError(f"cannot read the trust bundle {path}: {' '.join(str(exc).split())[:200]}") from None


def load_signer(key_path: Path, cert_path: Path) -> Signer:
    return Signer(load_private_key(key_path), load_certificate(cert_path))


def load_verifier(bundle_path: Path) -> Verifier:
    return Verifier.from_bundle(load_bundle(bundle_path))


# --- a deployment's keys (`mindcavs keys init`) ----------------------------------------------------------------

ROOT_CERT = "root.cert.json"
ROOT_KEY = "root.key.pem"
BUNDLE = "trust.json"
PARTICIPANTS = "participants"
DEFAULT_LIFETIME_S = 30 * 86_400.0  # a certificate's life unless told otherwise (rotation: docs/security.md)


@dataclass(frozen=True)
class Participant:
    subject: str
    role: Role
    permissions: tuple[str, ...] = ()


@dataclass(frozen=True)
class IdentityFiles:
    """Where one participant's key and certificate, and the deployment's trust bundle, are."""

    key_file: Path
    cert_file: Path
    trust_bundle: Path


def identity_files(folder: Path, subject: str) -> IdentityFiles:
    base = folder / PARTICIPANTS
    return IdentityFiles(base / f"{subject}.key.pem", base / f"{subject}.cert.json", folder / BUNDLE)


def issue_deployment(
    folder: Path, participants: Iterable[Participant], *, lifetime_s: float = DEFAULT_LIFETIME_S,
    now_unix_s: float | None = None, algorithm: Algorithm = DEFAULT_ALGORITHM,
) -> TrustBundle:
    """A new root and a key and certificate for every participant, written under `folder`; returns the bundle.

    Layout: root.key.pem (keep it offline in a real deployment), root.cert.json, trust.json (the root and
    every certificate: what a verifier loads), participants/<id>.key.pem and participants/<id>.cert.json.
    """
    now = time.time() if now_unix_s is None else now_unix_s
    wanted = list(participants)
    subjects = [p.subject for p in wanted]
    if len(set(subjects)) != len(subjects):
        raise SecurityError("participant ids must be unique: " + ", ".join(sorted(subjects)))
    root = TrustRoot.generate(lifetime_s=lifetime_s, now_unix_s=now, algorithm=algorithm)
    folder.mkdir(parents=True, exist_ok=True)
    save_private_key(folder / ROOT_KEY, root.private_key)
    (folder / ROOT_CERT).write_text(root.certificate.model_dump_json(indent=2), encoding="utf-8")
    certificates = []
    for p in wanted:
        key = generate_key(algorithm)
        cert = root.issue(p.subject, p.role, key.public_key(), lifetime_s=lifetime_s, permissions=p.permissions,
                          now_unix_s=now)
        files = identity_files(folder, p.subject)
        save_private_key(files.key_file, key)
        files.cert_file.write_text(cert.model_dump_json(indent=2), encoding="utf-8")
        certificates.append(cert)
    bundle = TrustBundle(root=root.certificate, certificates=tuple(certificates))
    (folder / BUNDLE).write_text(bundle.model_dump_json(indent=2), encoding="utf-8")
    return bundle


@dataclass(frozen=True)
class Identity:
    """What one service signs with and verifies against (either may be None: security off for it)."""

    signer: Signer | None
    verifier: Verifier | None
    extra_roots: tuple[Certificate, ...] = ()

    def seal(self, kind: str, payload: bytes) -> bytes | None:
        """The envelope (JSON bytes) to attach to `payload`; None when this participant signs nothing."""
        if self.signer is None:
            return None
        return self.signer.sign(kind, payload_digest(payload)).model_dump_json().encode("utf-8")

    def seal_with_record(self, payload: bytes, record_hash: str) -> Envelope | None:
        """One envelope for a decision reply (`payload`) and its sealed audit record; None when this signs nothing."""
        if self.signer is None:
            return None
        return self.signer.sign_pair(payload_digest(payload), record_digest(record_hash))

    def admit(self, kind: str, payload: bytes, attachment: bytes | None, subject: str | None = None) -> Verdict:
        """Check the envelope attached to `payload`; everything is admitted when this participant checks nothing."""
        if self.verifier is None:
            return Verdict(True)
        return verify_attached(self.verifier, kind, payload, attachment, subject)

    @property
    def trusted_roots(self) -> tuple[Certificate, ...]:
        """The roots whose signatures count: this key set's and earlier ones' (for stored evidence)."""
        return (*([self.verifier.root] if self.verifier is not None else []), *self.extra_roots)


OPEN = Identity(None, None)  # security off: signs nothing, admits everything


def load_identity(key_file: str, cert_file: str, trust_bundle: str, trusted_roots: str = "") -> Identity:
    """A service's identity from its settings; SecurityError naming the file when one cannot be used."""
    if bool(key_file) != bool(cert_file):
        raise SecurityError("key_file and cert_file go together: set both or neither")
    signer = load_signer(Path(key_file), Path(cert_file)) if key_file else None
    verifier = load_verifier(Path(trust_bundle)) if trust_bundle else None
    roots = []
    for path in (p.strip() for p in trusted_roots.split(",") if p.strip()):
        root = load_certificate(Path(path))
        if root.role is not Role.ROOT:
            raise SecurityError(f"{path} is not a root certificate")
        try:
            Verifier(root)  # self-signed by its key, or refused here rather than on the first /verify
        except SecurityError:
            raise SecurityError(f"{path}: the root certificate is not self-signed by its key") from None
        roots.append(root)
    if signer is not None and verifier is not None and signer.certificate.issuer != verifier.root_digest:
        raise SecurityError(f"{cert_file} was not issued by the root of {trust_bundle}")
    return Identity(signer, verifier, tuple(roots))
