"""The last resort in the real daemon loop: a broken robot injected into the simulated world
must be stopped within STOP_WITHIN_M of where the fault began.

Each test runs `teleopd run` (its own process) against the world (tests/test_daemon_sim.py's
way) on operation_follow's idle start at (0, 0, 1) m, lets the MPC fly the sound robot for
SOUND_FLIGHT_S, then breaks it: a reversed servo, a rotor at half thrust, or the world's
open-loop start with a 1 cm horizontal CoG offset replayed mid-flight. It then waits, bounded,
for the robot to be stopped: for the broken actuators, at rest (slower than AT_REST_M_S for
STOPPED_FOR_S) after a rung of the last resort was shown; for the open-loop start (which ends on
the floor, nothing for the ladder to catch), for WATCH_S of world time, and it is only held to
the bound: it may still tumble there, its rotors driven by the MPC (docs/failsafe.md, Left).
The figures are printed (pytest -s); docs/failsafe.md has them.

STOP_WITHIN_M, and why: the ladder fires at the latest when the robot is measured
geofence_margin_m (0.3 m) outside the geofence (tracking_diverged may not come first: every
robot pose lost and found again re-seeds the target at the robot, so on a loaded machine a
runaway can reach the fence first), at most hypot(3.8, 3.3, 1.3) = 5.2 m from (0, 0, 1); the
hover and the landing each let it go at most last_resort_escape_m (1 m) further before the next
rung (plus a mode tick's motion); then the rotors are off and it falls at most 2.3 m, sliding
on at the speed it had (runaways measured at up to 4 m/s: 2.7 m in a 0.68 s fall). 5.2 + 2 +
2.7 = 9.9, so 10 m.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import signal
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from protocol.mavlink import MAV_CMD_NAV_LAND, MavlinkCodec
from protocol.telemetry import (
    LAST_RESORT_TERMINATE,
    ROBOT_OUTSIDE_GEOFENCE,
    TRACKING_DIVERGED,
    Status,
)
from teleopd.config import Config, load_config
from teleopd.last_resort import FAULT_OF_STAGE
from teleopd.links.mavlink import open_link, parse_url
from teleopd.recording import load_session
from teleopd.sim.faultproxy import PASS, Faults, proxied_session
from teleopd.sim.loopback import loopback_config, scenario
from teleopd.sim.plant import BODY_HALF_HEIGHT_M, PlantState
from teleopd.sim.runner import FLIGHT_LOGS, SimSession, TelemetryLog, sim_session
from teleopd.sim.world import LAND_SPEED_M_S, World
from tests.helpers import quiet

pytestmark = pytest.mark.flight  # starts processes or flies the simulated world


ANY_PORT = ("127.0.0.1", 0)
SOUND_FLIGHT_S = 1.0
"""How long the MPC flies the sound robot before a fault is injected."""
RUNAWAY_FAULTS = (ROBOT_OUTSIDE_GEOFENCE, TRACKING_DIVERGED)
AT_REST_M_S = 0.02
"""The robot counts as stopped once it has moved slower than this for STOPPED_FOR_S (lying on
the floor, or held by the last resort's hover)."""
STOPPED_FOR_S = 1.0
CRAWL_M_S = 0.1
"""Without a rung the robot must move slower than this at the end: hovering, or on the floor
where the MPC still drives its rotors and it shuffles at a few cm/s (docs/failsafe.md, Left:
nothing triggers on a robot on the floor)."""
RUNAWAY_WAIT_S = 40.0
"""How long a broken actuator is given to run away and be stopped."""
WATCH_S = 8.0
"""How long the open-loop start is watched after the daemon goes on."""
STOP_WITHIN_M = 10.0
"""The robot is stopped this close to where the fault began (why: the module docstring)."""
OPEN_LOOP_S = 0.9
"""How long the world's start flies the robot open-loop (issue 15: the daemon's start-up)."""


Inject = Callable[[SimSession], Awaitable[None]]


async def _runaway(config: Config, folder: Path, inject: Inject, rung: bool) -> dict[str, Any]:
    """Fly operation_follow's idle start for SOUND_FLIGHT_S, inject the fault and wait for the
    robot to be stopped (rung: at rest after a rung of the last resort; else WATCH_S); the
    figures, times from the fault's start."""
    async with sim_session(
        config, scenario("operation_follow"), folder, echo=quiet, world_telemetry=ANY_PORT
    ) as session:
        world, telemetry = session.world, session.telemetry
        first = await telemetry.wait_for(lambda s: s.robot_p is not None, timeout_s=20.0)
        await telemetry.wait_for(lambda s: s.t >= first.t + SOUND_FLIGHT_S, timeout_s=5.0)
        fault_t, fault_p = world.clock(time.monotonic()), world.truth().p
        await inject(session)
        if rung:
            # No rung within RUNAWAY_WAIT_S: the half-thrust robot now and then sinks to the floor
            # near its target instead of running away (nothing for the ladder to catch).
            with contextlib.suppress(TimeoutError):
                await telemetry.wait_for(Stopped(world), timeout_s=RUNAWAY_WAIT_S)
        else:  # the world is a script in world time: its clock ends the watch
            await world.until(fault_t + WATCH_S)
        rest = world.truth()
        trace_t, trace_p = np.array(world.trace.t), np.array(world.trace.p)
        fc_commands = list(world.trace.fc_commands)
        rotors_off_t = world.trace.rotors_off_t
    after = trace_p[trace_t >= fault_t]
    figures: dict[str, Any] = {
        f"{fault}_s": _first(telemetry, fault) - fault_t
        for fault in (*RUNAWAY_FAULTS, *FAULT_OF_STAGE.values())
        if _first(telemetry, fault) < math.inf
    }
    figures.update(
        {
            "fc_told_s": [(command, round(t - fault_t, 3)) for command, t in fc_commands[:3]],
            "fc_commands": len(fc_commands),
            "rotors_off_s": None if rotors_off_t is None else rotors_off_t - fault_t,
            "rest_from_fault_m": float(np.linalg.norm(rest.p - fault_p)),
            "farthest_from_fault_m": float(np.max(np.linalg.norm(after - fault_p, axis=1))),
            "rest_z_m": float(rest.p[2]),
            "speed_m_s": float(np.linalg.norm(rest.v)),
            "fault_p": fault_p.round(3).tolist(),
        }
    )
    print(f"\n{folder.name}: {json.dumps(figures)}")
    return figures


class Stopped:
    """A telemetry predicate: the robot has moved slower than AT_REST_M_S for STOPPED_FOR_S,
    after a rung of the last resort was shown."""

    def __init__(self, world: World) -> None:
        self._world = world
        self._since: float | None = None

    def __call__(self, status: Status) -> bool:
        """Whether the robot is stopped as this status arrives."""
        fired = any(fault in status.faults for fault in FAULT_OF_STAGE.values())
        slow = float(np.linalg.norm(self._world.truth().v)) < AT_REST_M_S
        if not (fired and slow):
            self._since = None
            return False
        if self._since is None:
            self._since = status.t
        return status.t - self._since >= STOPPED_FOR_S


def _first(telemetry: TelemetryLog, fault: str) -> float:
    """World time of the first status that lists fault (inf: none did)."""
    for status, t in zip(telemetry.statuses, telemetry.times, strict=True):
        if fault in status.faults:
            return t
    return math.inf


def _broken(servo_sign: tuple[int, ...], scale: tuple[float, ...]) -> Inject:
    """Inject actuator faults into the world's plant."""

    async def inject(session: SimSession) -> None:
        session.world.plant.break_actuators(servo_sign, scale)

    return inject


async def _open_loop(session: SimSession) -> None:
    """The world's open-loop start with a 1 cm horizontal CoG offset, replayed mid-flight (the
    world starts open-loop today, but the daemon's start-up time is the machine's, and on a
    loaded one the robot lies on the floor before it flies): the CoG shifts and the daemon is
    stopped (SIGSTOP) while the plant flies four equal hover thrusts, untilted, for OPEN_LOOP_S,
    then it goes on (SIGCONT)."""
    world, process = session.world, session.process
    assert process is not None
    process.send_signal(signal.SIGSTOP)
    try:
        world.plant.shift_cog((0.01, 0.0, 0.0))
        now = world.plant.state().t
        hover = world.plant.true_mass * world.config.robot.gravity_m_s2 / 4.0
        world.plant.apply(np.full(4, hover), np.zeros(4), now)
        # The world is a script in world time: its clock, not a synchronisation, ends the stop.
        await world.until(now + OPEN_LOOP_S)
    finally:
        process.send_signal(signal.SIGCONT)


CASES: dict[str, tuple[Inject, bool]] = {
    "reversed_servo": (_broken((-1, 1, 1, 1), (1.0, 1.0, 1.0, 1.0)), True),
    "half_thrust_rotor": (_broken((1, 1, 1, 1), (0.5, 1.0, 1.0, 1.0)), True),
    "open_loop_cog_offset": (_open_loop, False),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_broken_robot_is_stopped_near_where_the_fault_began(case: str, tmp_path: Path) -> None:
    inject, rung = CASES[case]
    config = loopback_config()
    folder = tmp_path / case
    folder.mkdir()
    figures = asyncio.run(_runaway(config, folder, inject, rung))
    assert figures["farthest_from_fault_m"] <= STOP_WITHIN_M
    if rung and "last_resort_hover_s" in figures:
        _assert_flight_log_has_every_step(folder, figures)
    if rung:  # the open-loop start is only contained: it may still tumble on the floor
        assert figures["speed_m_s"] < CRAWL_M_S


RUNG = "last_resort_"


def _assert_flight_log_has_every_step(folder: Path, figures: dict[str, Any]) -> None:
    """Each rung telemetry showed is an event in the flight log, each command sent is
    answered there (MAV_RESULT_ACCEPTED is 0), and the flight controller got each command."""
    events = [
        record["text"]
        for record in load_session(folder / FLIGHT_LOGS).records
        if record["kind"] == "event" and record["source"] == "last_resort"
    ]
    stages = [
        stage for stage in ("hover", "land", "terminate") if f"last_resort_{stage}_s" in figures
    ]
    assert [text.split(":")[0] for text in events if not text.startswith("command")] == stages
    commands = [command for command, _ in figures["fc_told_s"]]
    assert commands == [{"land": 21, "terminate": 185}[stage] for stage in stages[1:]]
    answers = [text for text in events if text.startswith("command")]
    assert answers == [f"command {c} answered 0 after 1 send(s)" for c in commands]


def _is_command_ack(data: bytes) -> bool:
    """A datagram that starts with a MAVLink 2 COMMAND_ACK frame (message id 77)."""
    return len(data) >= 10 and data[0] == 0xFD and data[7:10] == b"\x4d\x00\x00"


def test_the_command_is_repeated_until_an_ack_gets_through(tmp_path: Path) -> None:
    """The flight controller's COMMAND_ACKs dropped (at a proxy) until it has had the
    termination three times: the daemon sent it every last_resort_resend_s (0.5 s), and no more
    once an ACK came back; the flight log says after how many sends. The geofence is put 2 m
    beside the robot, so the ladder fires at once and its hover point is 2 m off: terminate."""
    fence = {"geofence_min_m": [2.0, -3.0, 0.0], "geofence_max_m": [5.0, 3.0, 2.0]}
    config = loopback_config(safety={"last_resort_command": "terminate", **fence})

    async def run() -> list[float]:
        async with proxied_session(
            config,
            scenario("operation_follow"),
            tmp_path,
            ["mavlink"],
            echo=quiet,
            world_telemetry=ANY_PORT,
        ) as (session, proxies):
            world, telemetry = session.world, session.telemetry
            proxies["mavlink"].set_faults("to_client", Faults(drop=1.0, only=_is_command_ack))
            await telemetry.wait_for(
                lambda s: LAST_RESORT_TERMINATE in s.faults and len(world.trace.fc_commands) >= 3,
                timeout_s=40.0,
            )
            proxies["mavlink"].set_faults("to_client", PASS)
            third = world.trace.fc_commands[2][1]
            # The world is a script in world time: its clock ends the watch.
            await world.until(third + 1.6)
            return [t for _, t in world.trace.fc_commands]

    times = asyncio.run(run())
    assert len(times) in (3, 4)  # the 4th if the 3rd's ACK was still dropped in flight
    np.testing.assert_allclose(np.diff(times), 0.5, atol=0.05)
    events = [
        record["text"]
        for record in load_session(tmp_path / FLIGHT_LOGS).records
        if record["kind"] == "event" and record["text"].startswith("command")
    ]
    assert events == [f"command 185 answered 0 after {len(times)} send(s)"]


def test_the_fake_flight_controller_lands_under_its_own_loop(tmp_path: Path) -> None:
    """MAV_CMD_NAV_LAND to the world's flight controller (no daemon; the robot hovers at
    (0, 0, 1) m): an ACCEPTED ACK, a descent at LAND_SPEED_M_S straight down, and the rotors off
    once it rests on the floor."""
    config = loopback_config()

    async def run() -> tuple[list[Any], float, float, PlantState]:
        async with sim_session(
            config,
            scenario("operation_follow"),
            tmp_path,
            start_daemon=False,
            echo=quiet,
            world_telemetry=ANY_PORT,
        ) as session:
            world = session.world
            # Without a daemon the world still writes the config of the one it waits for.
            assert load_config(tmp_path / "teleopd.toml").mavlink.url == config.mavlink.url
            acks: list[Any] = []
            ours = MavlinkCodec(1, 191)
            fc = parse_url(config.mavlink.url)
            link = await open_link(
                f"udpout:{fc.host}:{fc.port}",
                ours,
                lambda messages, now: acks.extend(
                    m for m in messages if m.get_type() == "COMMAND_ACK"
                ),
            )
            try:
                sent = world.clock(time.monotonic())
                link.send(ours.command_long(MAV_CMD_NAV_LAND, (0.0,) * 7, 0, time.monotonic()))
                for _ in range(200):  # bounded: 10 s
                    if world.trace.rotors_off_t is not None:
                        break
                    await asyncio.sleep(0.05)
                off = world.trace.rotors_off_t
                assert off is not None
                await world.until(off + 0.5)
                return acks, sent, off, world.truth()
            finally:
                link.close()

    acks, sent, off, rest = asyncio.run(run())
    assert [(a.command, a.result) for a in acks] == [(MAV_CMD_NAV_LAND, 0)]
    # The ramp down takes fall_s; the PD follows a ramp kd/kp (0.875 s) behind, then settles
    # onto the floor (its poles: 2 rad/s, damping 0.875) within about a second more.
    fall_s = (1.0 - BODY_HALF_HEIGHT_M) / LAND_SPEED_M_S
    lag_s = config.fallback.kd_position_1_s / config.fallback.kp_position_1_s2
    assert fall_s < off - sent < fall_s + lag_s + 1.2
    assert abs(rest.p[2] - BODY_HALF_HEIGHT_M) < 2e-3 and float(np.linalg.norm(rest.v)) < 1e-3
    assert float(np.linalg.norm(rest.p[:2])) < 0.05
    print(f"\nlanding: rotors off {off - sent:.2f} s after the command, rest {rest.p.round(3)}")
