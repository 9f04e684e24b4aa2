"""Free loopback ports for side-by-side worlds: below the kernel's ephemeral range, never twice."""

from __future__ import annotations

import socket

import pytest

from teleopd.sim import ports


def test_free_ports_are_distinct_bindable_and_below_the_ephemeral_range() -> None:
    """Every port is one the kernel would not give a socket bound to port 0 or connected."""
    first_ephemeral = int(ports.EPHEMERAL_RANGE.read_text().split()[0])
    picked = [ports.free_udp_port() for _ in range(50)]
    assert len(set(picked)) == len(picked)
    assert all(ports.LOWEST_PORT <= port < first_ephemeral for port in picked)
    for port in picked:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind(("127.0.0.1", port))


def test_a_port_in_use_is_passed_over(monkeypatch: pytest.MonkeyPatch) -> None:
    """A port something is bound to is not handed out; the next pick is."""
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe,
    ):
        taken.bind(("127.0.0.1", 0))
        probe.bind(("127.0.0.1", 0))
        busy, free = taken.getsockname()[1], probe.getsockname()[1]
        probe.close()
        picks = iter([busy, free])
        monkeypatch.setattr(ports._RANDOM, "choice", lambda _: next(picks))
        assert ports.free_udp_port() == free
