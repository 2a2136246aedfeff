"""Shared fixtures: a free TCP port and Zenoh settings for an isolated loopback network."""

from __future__ import annotations

import socket
from collections.abc import Callable, Iterable

import pytest

from apc_common.zenoh_settings import ZenohSettings


def loopback_endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@pytest.fixture
def free_port() -> Callable[[], int]:
    """Call to get a TCP port on 127.0.0.1 that was free a moment ago (one per call)."""

    def pick() -> int:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    return pick


@pytest.fixture
def zenoh_loopback() -> Callable[..., ZenohSettings]:
    """Factory of peer settings on loopback with multicast scouting off:
    zenoh_loopback(listen=port) and/or zenoh_loopback(connect=[port, ...])."""

    def make(listen: int | None = None, connect: Iterable[int] = ()) -> ZenohSettings:
        return ZenohSettings(
            mode="peer",
            listen=[loopback_endpoint(listen)] if listen is not None else [],
            connect=[loopback_endpoint(p) for p in connect],
            multicast_scouting=False,
        )

    return make
