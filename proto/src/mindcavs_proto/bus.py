"""Small typed Zenoh glue: open a session from settings, publish / subscribe / query / serve models."""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import zenoh

from .codec import ENCODING, DecodeError, decode, encode
from .intent import ErrorReply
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


def publish(session: zenoh.Session, key: str, message: Any, *, block: bool = False) -> None:
    """Put one wire model on `key`; `block` waits instead of dropping when a link's queue is full."""
    if block:
        session.put(key, encode(message), encoding=ENCODING, congestion_control=zenoh.CongestionControl.BLOCK)
    else:
        session.put(key, encode(message), encoding=ENCODING)


def declare_lockstep_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher for messages the lockstep cannot lose (ticks, controls): never dropped under congestion."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)


def subscribe(
    session: zenoh.Session,
    key: str,
    message_type: Any,
    on_message: Callable[[Any, str], None],
) -> zenoh.Subscriber:
    """Subscribe to `key`; each decoded message is passed with its concrete key. Bad payloads are logged."""

    def _callback(sample: zenoh.Sample) -> None:
        try:
            message = decode(message_type, sample.payload.to_bytes())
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


def query(
    session: zenoh.Session,
    key: str,
    request: Any,
    reply_type: Any,
    timeout_s: float,
) -> Any | None:
    """Send one request (None: no payload) and wait for the first reply; None when nobody answered in time."""
    payload = encode(request) if request is not None else None
    replies = session.get(key, payload=payload, encoding=ENCODING, timeout=timeout_s)
    for reply in replies:
        return _read_reply(reply, reply_type)
    return None


def query_async(
    session: zenoh.Session,
    key: str,
    request: Any,
    reply_type: Any,
    timeout_s: float,
    on_reply: Callable[[Any | None, QueryError | None], None],
) -> None:
    """Send one request without blocking; `on_reply(message, error)` runs once on a Zenoh thread.

    It is called with (None, None) when no reply came within `timeout_s`.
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
            _finish(_read_reply(reply, reply_type), None)
        except QueryError as exc:
            _finish(None, exc)

    session.get(
        key,
        zenoh.handlers.Callback(_on_reply, lambda: _finish(None, None)),
        payload=encode(request),
        encoding=ENCODING,
        timeout=timeout_s,
    )


def _read_reply(reply: zenoh.Reply, reply_type: Any) -> Any:
    if reply.ok is not None:
        try:
            return decode(reply_type, reply.ok.payload.to_bytes())
        except DecodeError as exc:
            raise QueryError(ErrorReply(code="internal_error", message=str(exc))) from None
    raw = reply.err.payload.to_bytes() if reply.err is not None else b""
    try:
        raise QueryError(decode(ErrorReply, raw))
    except DecodeError:
        raise QueryError(ErrorReply(code="internal_error", message=raw.decode("utf-8", "replace"))) from None


def reply(query_: zenoh.Query, message: Any) -> None:
    """Answer a query with a wire model on the query's own key."""
    query_.reply(query_.key_expr, encode(message), encoding=ENCODING)


def reply_error(query_: zenoh.Query, code: str, message: str) -> None:
    """Answer a query with an ErrorReply (the requester sees a QueryError)."""
    query_.reply_err(encode(ErrorReply(code=code, message=message)), encoding=ENCODING)  # type: ignore[arg-type]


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
