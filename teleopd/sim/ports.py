"""Free loopback UDP ports, so that several simulated worlds and daemons can run side by side."""

from __future__ import annotations

import functools
import random
import socket
from pathlib import Path

from teleopd.config import Config

LOWEST_PORT = 10000
"""Free ports are picked from here up to below the kernel's ephemeral range."""
EPHEMERAL_RANGE = Path("/proc/sys/net/ipv4/ip_local_port_range")
_PICKS = 1000  # tries before giving up on the range and taking a port the kernel picks
_RANDOM = random.SystemRandom()  # not the shared generator: forked workers inherit its state
_handed_out: set[int] = set()


@functools.cache
def _below_ephemeral() -> range:
    """Ports the kernel never hands out on its own (to a bind to port 0 or a connect)."""
    try:
        first = int(EPHEMERAL_RANGE.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        first = 32768  # Linux's default
    return range(LOWEST_PORT, max(LOWEST_PORT + 1, first))


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing is bound to right now and that this process has not
    handed out before.

    It comes from below the kernel's ephemeral range: a port the kernel picked for a probe is
    its to give again, to any socket bound to port 0 or connected before ours binds it (a
    test's world once found its Motive port so taken).
    """
    ports = _below_ephemeral()
    for _ in range(_PICKS):
        port = _RANDOM.choice(ports)
        if port not in _handed_out and _probe(port) is not None:
            _handed_out.add(port)
            return port
    picked = _probe(0)  # the kernel's pick, as a last resort
    if picked is None:
        raise OSError("no free UDP port on 127.0.0.1")
    return picked


def _probe(port: int) -> int | None:
    """The UDP port a bind to 127.0.0.1:port gets (port 0: the kernel picks), released again;
    None if something is bound to it."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return None
        bound: int = probe.getsockname()[1]
        return bound


def on_free_ports(config: Config) -> Config:
    """config with Motive, the glove and the flight controller on free loopback ports, and no
    telemetry target (the world adds its own): one world and daemon that collide with no other."""
    return config.model_copy(
        update={
            "mocap": config.mocap.model_copy(
                update={"command_port": free_udp_port(), "data_port": free_udp_port()}
            ),
            "glove": config.glove.model_copy(update={"port": free_udp_port()}),
            "mavlink": config.mavlink.model_copy(
                update={"url": f"udpout:127.0.0.1:{free_udp_port()}"}
            ),
            "telemetry": config.telemetry.model_copy(update={"targets": []}),
        }
    )
