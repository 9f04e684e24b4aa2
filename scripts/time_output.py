"""The daemon's per-tick MAVLink work, in one process: a setpoint out, a datagram of attitude in.

Times ``Daemon._send`` of one actuator setpoint (encode and hand to the link), the encode and
hand-over alone (``floor_us``: what any way of sending costs), ``Daemon._on_mavlink`` of one
ATTITUDE_QUATERNION (monitor, start-up check, decoder, estimator) and, where the tree has it, the
start-up check's share of that (``check_us``), with the link replaced by a stub that keeps
nothing. The figures are taken in turn, repeat by repeat, so that a machine's changing load
falls on all of them alike. It runs against whichever teleopd PYTHONPATH points at (an A/B of
two trees):

    PYTHONPATH=. python scripts/time_output.py
    PYTHONPATH=/path/to/other/tree python scripts/time_output.py
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from protocol.mavlink import MAV_AUTOPILOT_PX4, MAV_TYPE_QUADROTOR, MavlinkCodec
from teleopd.config import Config
from teleopd.daemon import Daemon
from teleopd.pilot import ActuatorSetpoint


class _Link:
    """A MAVLink link that accepts every datagram and keeps none."""

    def send(self, data: bytes) -> bool:
        """Take a datagram."""
        return True

    def close(self) -> None:
        """Nothing to close."""


def _per_call_us(calls: dict[str, Callable[[], Any]], count: int, repeats: int) -> dict[str, float]:
    """Per call, the smallest over repeats of the mean time of one call, in microseconds (the
    least disturbed by whatever else the machine runs, as timeit reports)."""
    best = dict.fromkeys(calls, float("inf"))
    for _ in range(repeats):
        for name, call in calls.items():
            start = time.perf_counter()
            for _ in range(count):
                call()
            best[name] = min(best[name], (time.perf_counter() - start) / count * 1e6)
    return best


async def _daemon() -> Daemon:
    """A daemon whose MAVLink link (and output, where there is one) is the stub."""
    daemon = Daemon(Config())
    daemon._mavlink = _Link()  # type: ignore[assignment]
    if hasattr(daemon, "profile"):  # a tree with output profiles
        from teleopd.outputs import OutputLinks

        links = OutputLinks(
            daemon.config, daemon._mavlink, daemon.codec, daemon.pilot.on_imu, daemon._now
        )  # type: ignore[arg-type]
        daemon._output = await daemon.profile.open(links)
    return daemon


def main() -> None:
    """Print the two figures (JSON with --json)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    daemon = asyncio.run(_daemon())
    setpoint = ActuatorSetpoint(
        1.0, np.full(4, 7.45), np.array([0.1, -0.1, 0.05, -0.05]), None, 1.0
    )
    fc = MavlinkCodec(1, 1, mav_type=MAV_TYPE_QUADROTOR, autopilot=MAV_AUTOPILOT_PX4)
    attitude = fc.attitude_quaternion((1.0, 0.0, 0.0, 0.0), (0.01, 0.02, 0.03), 1.0)
    messages = daemon.codec.receive(attitude, 1.0)
    clock = iter(range(10**9))
    link, codec, robot = daemon._mavlink, daemon.codec, daemon.config.robot
    assert link is not None
    calls: dict[str, Callable[[], Any]] = {
        "send_us": lambda: daemon._send(setpoint),
        "floor_us": lambda: link.send(
            codec.actuator_setpoint(setpoint.thrust, setpoint.servo, robot, setpoint.t)
        ),
        "on_attitude_us": lambda: daemon._on_mavlink(messages, 1.0 + next(clock) * 1e-3),
    }
    check = getattr(daemon, "autopilot", None)
    if check is not None:
        calls["check_us"] = lambda: check.on_message(messages[0], 1.0)
    figures = _per_call_us(calls, args.calls, args.repeats)
    if args.json:
        print(json.dumps(figures, sort_keys=True))
    else:
        for name, value in figures.items():
            print(f"{name}: {value:.2f}")


if __name__ == "__main__":
    main()
