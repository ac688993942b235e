"""Bearer-token access to the API: tokens from AUDIT_API_TOKENS, scopes `read` and `admin` (admin implies read)."""

from __future__ import annotations

import hmac
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

Scope = Literal["read", "admin"]
SCOPES: tuple[Scope, ...] = ("read", "admin")


class TokenFormatError(ValueError):
    """AUDIT_API_TOKENS is not a comma-separated list of token:scope pairs."""


def parse_tokens(value: str) -> dict[str, Scope]:
    """`"tok1:read,tok2:admin"` -> {token: scope}; empty -> {} (no authentication, see AccessPolicy)."""
    tokens: dict[str, Scope] = {}
    for position, pair in enumerate((p.strip() for p in value.split(",")), start=1):
        if not pair:
            continue
        token, sep, scope = pair.rpartition(":")
        if not sep or not token:
            raise TokenFormatError(f"entry {position} is not token:scope")
        if scope not in SCOPES:
            raise TokenFormatError(f"entry {position} has scope {scope!r}; scopes are read and admin")
        if any(c.isspace() for c in token):
            raise TokenFormatError(f"entry {position}: a token cannot contain white space")
        if tokens.get(token, scope) != scope:
            raise TokenFormatError(f"entry {position}: the same token is given two scopes")
        tokens[token] = scope  # type: ignore[assignment]
    return tokens


@dataclass(frozen=True)
class Denied:
    """Why a request is refused: 401 (who are you?) or 403 (not allowed)."""

    status: Literal[401, 403]
    reason: str


class AccessPolicy:
    """Decides each request from its bearer token.

    With tokens configured every route needs a valid token (401 without or with an unknown one) with the
    route's scope (403 otherwise). With none configured (local use: the launcher binds 127.0.0.1) reading is
    open to anyone and admin routes are disabled (403), since nobody could prove to be an admin; unless
    `open_reads` is off (compose), then every route answers 401.
    """

    def __init__(self, tokens: Mapping[str, Scope], *, open_reads: bool = True) -> None:
        self._tokens = dict(tokens)
        self._open_reads = open_reads  # False: no tokens means nobody may read (AUDIT_API_OPEN_READS=false)

    @property
    def open(self) -> bool:
        return not self._tokens

    def scope_of(self, token: str) -> Scope | None:
        # Compare every configured token in constant time, so timing does not reveal a prefix.
        found: Scope | None = None
        for known, scope in self._tokens.items():
            if hmac.compare_digest(known.encode(), token.encode()):
                found = scope
        return found

    def check(self, token: str | None, needed: Scope) -> Denied | None:
        """None when the request may go on."""
        if self.open:
            if not self._open_reads:
                return Denied(401, "reading needs a bearer token, and AUDIT_API_TOKENS configures none")
            if needed == "admin":
                return Denied(403, "admin routes are disabled: AUDIT_API_TOKENS configures no admin token")
            return None
        if not token:
            return Denied(401, "missing bearer token (Authorization: Bearer <token>)")
        scope = self.scope_of(token)
        if scope is None:
            return Denied(401, "unknown bearer token")
        if needed == "admin" and scope != "admin":
            return Denied(403, "this token has the read scope; the route needs admin")
        return None
