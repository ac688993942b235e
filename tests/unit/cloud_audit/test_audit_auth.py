"""Unit tests of token parsing and the access policy (401 / 403 decisions)."""

from __future__ import annotations

import pytest
from cloud_audit.auth import AccessPolicy, TokenFormatError, parse_tokens


def test_tokens_parse_into_scopes() -> None:
    assert parse_tokens("") == {}
    assert parse_tokens(" r1:read , a1:admin,, ") == {"r1": "read", "a1": "admin"}
    assert parse_tokens("with:colon:admin") == {"with:colon": "admin"}  # the scope is after the last colon


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("justatoken", "entry 1 is not token:scope"),
        (":read", "entry 1 is not token:scope"),
        ("t:write", "scope 'write'"),
        ("a:read,b c:admin", "entry 2: a token cannot contain white space"),
        ("t:read,t:admin", "two scopes"),
    ],
)
def test_malformed_tokens_are_refused_naming_the_entry_not_the_token(value: str, message: str) -> None:
    with pytest.raises(TokenFormatError, match=message):
        parse_tokens(value)


def test_with_tokens_every_route_needs_a_known_token_with_its_scope() -> None:
    policy = AccessPolicy({"r": "read", "a": "admin"})
    assert policy.check(None, "read").status == 401
    assert policy.check("", "read").status == 401
    assert policy.check("nope", "read").status == 401
    assert policy.check("r", "read") is None and policy.check("a", "read") is None  # admin implies read
    assert policy.check("r", "admin").status == 403
    assert policy.check("a", "admin") is None


def test_without_tokens_reading_is_open_and_admin_disabled() -> None:
    policy = AccessPolicy({})
    assert policy.open
    assert policy.check(None, "read") is None and policy.check("anything", "read") is None
    denied = policy.check("anything", "admin")
    assert denied is not None and denied.status == 403 and "AUDIT_API_TOKENS" in denied.reason


def test_without_tokens_and_without_open_reads_every_route_answers_401() -> None:
    policy = AccessPolicy({}, open_reads=False)
    for token in (None, "", "anything"):
        for needed in ("read", "admin"):
            denied = policy.check(token, needed)
            assert denied is not None and denied.status == 401 and "AUDIT_API_TOKENS" in denied.reason
    assert AccessPolicy({"r": "read"}, open_reads=False).check("r", "read") is None  # tokens work as ever
