"""The real daemon (`teleopd run`, its own process) against the simulated world, on loopback.

Every wait is bounded and waits for a condition (a telemetry status, a process exit), never a
fixed sleep standing in for synchronisation.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import signal
import time
from contextlib import AbstractAsyncContextManager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from teleopd.config import Config
from teleopd.geometry import quat_error_angle
from teleopd.recording import load_session
from teleopd.scenario import Scenario
from teleopd.sim import scheduling
from teleopd.sim.loopback import loopback_config, scenario
from teleopd.sim.runner import FLIGHT_LOGS, SimSession, sim_session
from tests.helpers import quiet, ticks_on_their_prepared_time

pytestmark = pytest.mark.flight  # starts processes or flies the simulated world

ANY_PORT = ("127.0.0.1", 0)


def _session(
    config: Config, folder: Path, name: str | Scenario, **options: Any
) -> AbstractAsyncContextManager[SimSession]:
    """A sim session of a scenario (by name, or loaded) on the given config, telemetry to a
    free port."""
    play = scenario(name) if isinstance(name, str) else name
    return sim_session(config, play, folder, echo=quiet, world_telemetry=ANY_PORT, **options)


async def _until_world_time(session: SimSession, t: float) -> None:
    """Wait until the world clock reads t (the scenario is a script in world time)."""
    await session.world.until(t)


async def _follow(
    config: Config, folder: Path, play: str | Scenario = "operation_follow", **options: object
) -> dict[str, object]:
    """Play operation_follow (or a variant of it) and collect what the checks need."""
    async with _session(config, folder, play, **options) as session:
        telemetry = session.telemetry
        await telemetry.wait_for(lambda s: s.mode == "operation", timeout_s=15.0)
        start, _ = session.world.scenario.span("move")
        await _until_world_time(session, start)
        before = session.world.truth().p
        _, end = session.world.scenario.span("hold")
        await _until_world_time(session, end - 0.5)
        after = session.world.truth().p
        target = telemetry.statuses[-1]
        trace = session.world.trace
        window = [t for t in trace.command_times if start <= t <= end - 0.5]
        await telemetry.wait_for(lambda s: s.mode == "idle", timeout_s=10.0)
    return {
        "moved": after - before,
        "target": target,
        "setpoint_hz": (len(window) - 1) / (window[-1] - window[0]),
        "heartbeats": list(trace.heartbeats),
        "last_pose_setpoint": trace.last_pose_setpoint,
        "exit": session.process.returncode if session.process else None,
        "robot_q": session.world.truth().q,
    }


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="no scheduling policies here")
def test_the_world_yields_to_the_daemon_which_runs_as_normal(tmp_path: Path) -> None:
    """In a session with yield_cpu (teleopd sim, bench loop, the soak) the world's thread is
    SCHED_BATCH, so a datagram that wakes it never preempts the daemon (teleopd.sim.scheduling),
    and the daemon it spawned is SCHED_OTHER; after the session the caller's own policy is back.
    Without it (the tests' sessions) the world keeps its policy."""
    before = os.sched_getscheduler(0)

    async def run(yield_cpu: bool) -> tuple[int, int]:
        async with _session(
            loopback_config(), tmp_path, "operation_follow", yield_cpu=yield_cpu
        ) as session:
            await session.telemetry.wait_for(lambda s: True, timeout_s=15.0)
            assert session.process is not None
            return os.sched_getscheduler(0), os.sched_getscheduler(session.process.pid)

    assert asyncio.run(run(True)) == (os.SCHED_BATCH, os.SCHED_OTHER)
    assert os.sched_getscheduler(0) == before
    assert asyncio.run(run(False)) == (before, os.SCHED_OTHER)


def test_an_unknown_scheduling_policy_leaves_the_thread_as_it_was() -> None:
    """No such policy on this platform: the block runs, nothing raised."""
    before = os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None
    ran = False
    with scheduling.scheduled_as("SCHED_NO_SUCH_POLICY"):
        ran = True
    assert ran
    if before is not None:
        assert os.sched_getscheduler(0) == before


@pytest.mark.parametrize(
    ("mocap_rate_hz", "tick", "control_hz"),
    [(120.0, "every frame", 120.0), (200.0, "every second frame", 100.0)],
)
def test_daemon_flies_the_world_in_operation_mode(
    tmp_path: Path, mocap_rate_hz: float, tick: str, control_hz: float
) -> None:
    """Heartbeats at 1 Hz, setpoints at >= 95 Hz, Operation on a held gesture, the robot follows
    the hand's displacement (0.3, 0, 0.2) m, the exit gesture returns to idle, SIGTERM exits 0;
    with Motive at 120 Hz the control tick runs on every frame, at 200 Hz on every second one;
    either way every tick that ran on the time its MPC problem was prepared for used it."""
    result = asyncio.run(_follow(loopback_config(), tmp_path, mocap_rate_hz=mocap_rate_hz))
    locks = re.findall(
        r"phase-locked to mocap frames at ([\d.]+) Hz: (every [a-z ]*frame), ([\d.]+) Hz",
        (tmp_path / "daemon.log").read_text(),
    )
    assert locks and locks[-1][1] == tick
    assert float(locks[-1][0]) == pytest.approx(mocap_rate_hz, rel=0.02)
    assert float(locks[-1][2]) == pytest.approx(control_hz, rel=0.02)
    stats = json.loads((tmp_path / "daemon-stats.json").read_text())
    records = load_session(tmp_path / FLIGHT_LOGS).records
    # Every tick that ran on the time its QP was prepared for started from that preparation,
    # but for the rare one measured past relinearize_tolerance from it, which builds its own
    # (lockstep counts them exactly: 2 of 2160 in its seeded flight, test_lockstep). How many
    # ran on time is the host's jitter (93-99 % on a quiet VM, 84 % in a loaded CI run); half
    # only catches preparations made for times off the tick grid.
    on_time, prepared_before = ticks_on_their_prepared_time(records)
    assert 0 <= on_time - stats["prepared_setpoints"] <= 0.01 * on_time
    assert on_time >= 0.5 * prepared_before > 0
    # The control tick runs the mode tick on its own 50 Hz deadlines: in the first control tick
    # at or after each, so each interval is 20 ms give or take one control period.
    ticks = np.array([r["now"] for r in records if r["kind"] == "tick"])
    controls = np.array([r["now"] for r in records if r["kind"] == "control"])
    assert len(ticks) / (ticks[-1] - ticks[0]) == pytest.approx(50.0, rel=0.02)
    # The control ticks keep the lock's rate, counting the deadlines a stalled host made the
    # loop skip (missed_ticks: 46 of 2104 in a loaded CI run, whose ticks alone came to 117 Hz).
    served = len(controls) + stats["missed_ticks"]
    assert served / (controls[-1] - controls[0]) == pytest.approx(control_hz, rel=0.02)
    off_grid = np.abs(np.diff(ticks) - 0.02)
    assert np.percentile(off_grid, 95) <= 1.0 / control_hz + 0.001
    moved = result["moved"]
    assert isinstance(moved, np.ndarray)
    np.testing.assert_allclose(moved, [0.3, 0.0, 0.2], atol=0.03)
    assert result["setpoint_hz"] >= 95.0  # type: ignore[operator]
    beats = [t for sys_id, comp, t in result["heartbeats"] if (sys_id, comp) == (1, 191)]
    assert len(beats) >= 10
    periods = np.diff(beats)
    assert np.median(periods) == pytest.approx(1.0, abs=0.05)
    assert result["exit"] == 0


def test_pose_profile_sends_the_world_target_in_ned(tmp_path: Path) -> None:
    """Profile pose: what the flight controller decodes (NED, converted back to ENU by the fake)
    is the world-frame target the daemon reports in telemetry."""

    async def run() -> None:
        config = loopback_config(mavlink={"profile": "pose"})
        async with _session(config, tmp_path, "operation_follow") as session:
            status = await session.telemetry.wait_for(
                lambda s: s.mode == "operation", timeout_s=15.0
            )
            await session.telemetry.wait_for(lambda s: s.t > status.t + 0.5, timeout_s=5.0)
            status = session.telemetry.statuses[-1]
            pose = session.world.trace.last_pose_setpoint
            assert pose is not None
            assert status.target_p is not None and status.target_q is not None
            np.testing.assert_allclose(pose[0], status.target_p, atol=0.02)
            assert quat_error_angle(pose[1], status.target_q) < math.radians(1.0)

    asyncio.run(run())


@pytest.mark.parametrize(("transport", "version"), [("unicast", (3, 0)), ("multicast", (4, 1))])
def test_transports_and_natnet_versions(
    tmp_path: Path, transport: str, version: tuple[int, int]
) -> None:
    """Unicast with NatNet 3.0 and multicast with 4.1 both carry the robot to the daemon."""

    async def run() -> None:
        config = loopback_config(mocap={"transport": transport, "interface": "127.0.0.1"})
        async with _session(config, tmp_path, "operation_follow", natnet_version=version) as s:
            status = await s.telemetry.wait_for(
                lambda st: st.robot_p is not None and "no_state" not in st.faults, 10.0
            )
            assert status.robot_p is not None
            np.testing.assert_allclose(status.robot_p, s.world.truth().p, atol=0.02)

    try:
        asyncio.run(run())
    except OSError as error:  # no multicast route on this machine's loopback
        if transport == "multicast":
            pytest.skip(f"multicast on loopback unavailable here: {error}")
        raise


def test_motive_restart_with_another_version_is_followed(tmp_path: Path) -> None:
    """Motive restarts streaming 3.0 instead of 4.1: the daemon reconnects and decodes it."""

    async def run() -> None:
        async with _session(loopback_config(), tmp_path, "operation_follow") as session:
            telemetry = session.telemetry
            await telemetry.wait_for(lambda s: s.robot_p is not None, timeout_s=10.0)
            assert session.world.motive is not None
            session.world.motive.restart((3, 0))
            # The stream stops: the robot pose goes stale (failsafe, IMU level hover) ...
            lost = await telemetry.wait_for(lambda s: "robot_stale" in s.faults, timeout_s=5.0)
            assert lost.mode == "failsafe"
            # ... until the client reconnects, learns NatNet 3.0 and decodes frames again.
            recovered = await telemetry.wait_for(
                lambda s: (
                    not any(f.startswith("mocap_") for f in s.faults)
                    and "robot_stale" not in s.faults
                ),
                timeout_s=10.0,
            )
            assert recovered.mode == "idle"
            assert recovered.robot_p is not None
            np.testing.assert_allclose(recovered.robot_p, session.world.truth().p, atol=0.05)

    asyncio.run(run())
    assert "VersionChanged(old=(4, 1)" in (tmp_path / "daemon.log").read_text()


def test_sigterm_ends_the_daemon_within_a_second_with_a_hold_setpoint(tmp_path: Path) -> None:
    """SIGTERM: exit 0 within 1 s; the log says a hold setpoint was the last output."""

    async def run() -> float:
        async with _session(loopback_config(), tmp_path, "operation_follow") as session:
            await session.telemetry.wait_for(lambda s: s.robot_p is not None, timeout_s=10.0)
            process = session.process
            assert process is not None
            before = session.world.trace.commands
            sent = time.monotonic()
            process.send_signal(signal.SIGTERM)
            await asyncio.wait_for(process.wait(), timeout=5.0)
            took = time.monotonic() - sent
            assert process.returncode == 0
            assert session.world.trace.commands > before
            return took

    took = asyncio.run(run())
    assert took < 1.0
    log = (tmp_path / "daemon.log").read_text()
    lines = [line for line in log.splitlines() if "sent hold setpoint" in line or "stopped" in line]
    assert lines and "sent hold setpoint" in lines[0]
