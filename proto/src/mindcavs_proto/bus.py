"""Small typed Zenoh glue: open a session from settings, publish / subscribe / query / serve models."""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import zenoh

from .codec import ENCODING, DecodeError, decode, encode
from .intent import ErrorReply
from .security import OPEN, Identity, message_digest
from .settings import ZenohSettings

T = TypeVar("T")
log = logging.getLogger(__name__)


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """Build a zenoh.Config from settings: mode, endpoints, multicast scouting off, the usrpwd login if set."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.zenoh_mode))
    if settings.zenoh_mode != "router":
        conf.insert_json5("connect/endpoints", json.dumps(settings.connect_endpoints))
    if settings.listen_endpoints:
        conf.insert_json5("listen/endpoints", json.dumps(settings.listen_endpoints))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if settings.zenoh_tls_root_ca_file:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(settings.zenoh_tls_root_ca_file))
    if settings.zenoh_username:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(settings.zenoh_username))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(settings.zenoh_password))
    return conf


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a Zenoh session; the caller must close it (use it as a context manager) or exit hangs."""
    return zenoh.open(zenoh_config(settings))


def publish(
    session: zenoh.Session, key: str, message: Any, *, block: bool = False, identity: Identity = OPEN,
    kind: str | None = None,
) -> None:
    """Put one wire model on `key`, signed as `kind` when given; `block` waits instead of dropping when congested."""
    payload = encode(message)
    attachment = identity.seal(kind, payload) if kind else None
    if block:
        session.put(key, payload, encoding=ENCODING, attachment=attachment,
                    congestion_control=zenoh.CongestionControl.BLOCK)
    else:
        session.put(key, payload, encoding=ENCODING, attachment=attachment)


def declare_lockstep_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher for messages the lockstep cannot lose (ticks, controls): never dropped under congestion."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)


def put_signed(publisher: zenoh.Publisher, message: Any, *, identity: Identity = OPEN, kind: str) -> None:
    """Put one wire model through a declared publisher, with this participant's envelope as the attachment."""
    payload = encode(message)
    publisher.put(payload, attachment=identity.seal(kind, payload))


def _attachment(carrier: Any) -> bytes | None:
    attachment = carrier.attachment
    return attachment.to_bytes() if attachment is not None else None


def subscribe(
    session: zenoh.Session,
    key: str,
    message_type: Any,
    on_message: Callable[[Any, str], None],
    *,
    identity: Identity = OPEN,
    kind: str | None = None,
    subject_of_key: Callable[[str], str] | None = None,
) -> zenoh.Subscriber:
    """Subscribe to `key`; each decoded message is passed with its concrete key. Bad payloads are logged.

    With `kind`, a message is passed on only if its envelope verifies against `identity` (signed by a role
    that may say `kind`; with `subject_of_key`, by the participant it names for the concrete key, e.g.
    `last_chunk` for a vehicle's own key). Refusals are counted and logged by the verifier.
    """

    def _callback(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if kind is not None:
            subject = subject_of_key(str(sample.key_expr)) if subject_of_key is not None else None
            if not identity.admit(kind, payload, _attachment(sample), subject):
                return
        try:
            message = decode(message_type, payload)
        except DecodeError as exc:
            log.warning("dropping bad message on %s: %s", sample.key_expr, exc)
            return
        try:
            on_message(message, str(sample.key_expr))
        except Exception:  # a handler bug must not kill the zenoh callback thread silently
            log.exception("handler failed for message on %s", sample.key_expr)

    return session.declare_subscriber(key, _callback)


class QueryError(RuntimeError):
    """The queryable answered with an error reply (ErrorReply), or the reply could not be read."""

    def __init__(self, error: ErrorReply) -> None:
        super().__init__(f"{error.code}: {error.message}")
        self.error = error


@dataclass(frozen=True)
class Signed:
    """How a query is signed and how its replies are checked (the default: neither)."""

    identity: Identity = OPEN
    request_kind: str | None = None  # the envelope the request carries
    reply_kind: str | None = None  # the envelope a reply must carry (error replies: "error-reply")
    reply_matches: Callable[[Any], bool] | None = None  # a verified reply that answers another request is skipped

    @property
    def checks_replies(self) -> bool:
        return self.reply_kind is not None and self.identity.verifier is not None


UNSIGNED = Signed()


class _Skip(Exception):
    """A reply that is not the queryable's answer (not signed by the right role, or for another request)."""


def _get(session: zenoh.Session, key: str, request: Any, signed: Signed, timeout_s: float, handler: Any) -> Any:
    payload = encode(request) if request is not None else None
    attachment = signed.identity.seal(signed.request_kind, payload) if signed.request_kind and payload else None
    if not signed.checks_replies:
        return session.get(key, handler, payload=payload, encoding=ENCODING, timeout=timeout_s, attachment=attachment)
    # With replies checked, the query goes to every queryable on the key (another one declared "complete" would
    # otherwise be picked alone), every reply is delivered as it comes, and the first genuine one wins: another
    # queryable can neither outvote it (a later timestamp) nor hold the answer back until the timeout.
    return session.get(key, handler, payload=payload, encoding=ENCODING, timeout=timeout_s, attachment=attachment,
                       target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE)


def query(
    session: zenoh.Session,
    key: str,
    request: Any,
    reply_type: Any,
    timeout_s: float,
    signed: Signed = UNSIGNED,
) -> Any | None:
    """Send one request (None: no payload) and wait for the first reply; None when nobody answered in time."""
    for reply in _get(session, key, request, signed, timeout_s, None):
        try:
            return _read_reply(reply, reply_type, signed)
        except _Skip:
            continue
    return None


def query_async(
    session: zenoh.Session,
    key: str,
    request: Any,
    reply_type: Any,
    timeout_s: float,
    on_reply: Callable[[Any | None, QueryError | None], None],
    signed: Signed = UNSIGNED,
) -> None:
    """Send one request without blocking; `on_reply(message, error)` runs once on a Zenoh thread.

    It is called with (None, None) when no (genuine) reply came within `timeout_s`.
    """
    state = {"done": False}
    lock = threading.Lock()

    def _finish(message: Any | None, error: QueryError | None) -> None:
        with lock:
            if state["done"]:
                return
            state["done"] = True
        try:
            on_reply(message, error)
        except Exception:
            log.exception("reply handler failed for %s", key)

    def _on_reply(reply: zenoh.Reply) -> None:
        try:
            _finish(_read_reply(reply, reply_type, signed), None)
        except _Skip:
            pass
        except QueryError as exc:
            _finish(None, exc)

    _get(session, key, request, signed, timeout_s, zenoh.handlers.Callback(_on_reply, lambda: _finish(None, None)))


def _read_reply(reply: zenoh.Reply, reply_type: Any, signed: Signed) -> Any:
    """The reply as `reply_type`; QueryError for an error reply; _Skip for a reply that is not genuine."""
    if reply.ok is not None:
        payload = reply.ok.payload.to_bytes()
        if signed.checks_replies:
            assert signed.reply_kind is not None
            if not signed.identity.admit(signed.reply_kind, payload, _attachment(reply.ok)):
                raise _Skip
        try:
            message = decode(reply_type, payload)
        except DecodeError as exc:
            raise QueryError(ErrorReply(code="internal_error", message=str(exc))) from None
        if signed.reply_matches is not None and not signed.reply_matches(message):
            raise _Skip
        return message
    raw = reply.err.payload.to_bytes() if reply.err is not None else b""
    try:
        error = decode(ErrorReply, raw)
    except DecodeError:
        if signed.checks_replies:
            raise _Skip from None
        raise QueryError(ErrorReply(code="internal_error", message=raw.decode("utf-8", "replace"))) from None
    if signed.checks_replies:
        verifier = signed.identity.verifier
        assert verifier is not None
        if not verifier.verify("error-reply", message_digest(error.unsigned()), error.envelope):
            raise _Skip
    raise QueryError(error)


def reply(query_: zenoh.Query, message: Any, *, identity: Identity = OPEN, kind: str | None = None) -> None:
    """Answer a query with a wire model on the query's own key, signed as `kind` when given."""
    payload = encode(message)
    reply_encoded(query_, payload, identity.seal(kind, payload) if kind else None)


def reply_encoded(query_: zenoh.Query, payload: bytes, attachment: bytes | None) -> None:
    """Answer a query with an encoded wire model and the envelope made for it (or none)."""
    query_.reply(query_.key_expr, payload, encoding=ENCODING, attachment=attachment)


def reply_error(query_: zenoh.Query, code: str, message: str, *, identity: Identity = OPEN) -> None:
    """Answer a query with an ErrorReply (the requester sees a QueryError), signed when `identity` signs."""
    error = ErrorReply(code=code, message=message)  # type: ignore[arg-type]
    if identity.signer is not None:
        error = error.model_copy(update={"envelope": identity.signer.sign("error-reply", message_digest(error))})
    query_.reply_err(encode(error), encoding=ENCODING)


def declare_liveliness(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Announce that this process is alive on `key` until the token is undeclared or the session closes."""
    return session.liveliness().declare_token(key)


def alive_instances(session: zenoh.Session, key_pattern: str, timeout_s: float = 1.0) -> set[str]:
    """Concrete keys of the liveliness tokens currently matching `key_pattern`."""
    found = set()
    for rep in session.liveliness().get(key_pattern, timeout=timeout_s):
        if rep.ok is not None:
            found.add(str(rep.ok.key_expr))
    return found
