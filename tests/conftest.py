"""Shared fixtures: a real Zenoh router on a free loopback port, and settings pointing at it."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import pytest
from mindcavs_proto.bus import open_session
from mindcavs_proto.settings import ZenohSettings


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def free_port():
    """Callable returning a TCP port that was free a moment ago on 127.0.0.1."""
    return _free_port


@pytest.fixture
def zenoh_endpoint() -> Iterator[str]:
    """Start a Zenoh router (zenoh-python in router mode) and yield its `tcp/127.0.0.1:PORT` endpoint."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = open_session(ZenohSettings(zenoh_mode="router", zenoh_listen=endpoint))
    try:
        yield endpoint
    finally:
        router.close()


@pytest.fixture
def zenoh_settings(zenoh_endpoint: str) -> ZenohSettings:
    """Client settings for the test router, in a region of its own."""
    return ZenohSettings(zenoh_connect=zenoh_endpoint, region="test")


@pytest.fixture
def zenoh_session(zenoh_settings: ZenohSettings):
    """A client session on the test router, closed after the test (an unclosed session hangs exit)."""
    session = open_session(zenoh_settings)
    try:
        yield session
    finally:
        session.close()
