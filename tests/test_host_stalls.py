"""A frozen host told from a held-up daemon: scripts/host_stalls.py sees the host's stalls and
the daemon's stats say when each missed deadline was (the soak's arithmetic on them:
test_soak_verdict)."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from teleopd.sim.loopback import loopback_config, scenario
from teleopd.sim.runner import sim_session
from tests.helpers import load_script, quiet

SOAK = load_script("soak")
PERIOD_S = 1.0 / 120.0
FREEZE_S = 0.25
SETTLE_S = 1.0
"""World seconds flown before each freeze, and after the last: ticks served in between."""


@pytest.mark.flight
def test_a_frozen_host_is_told_from_a_held_up_daemon(tmp_path: Path) -> None:
    """The daemon flies the world; twice it is stopped (SIGSTOP) for 250 ms: once with the
    probe (the whole machine frozen, as a hypervisor does), once alone (a loop held up by
    itself). Every missed deadline the stats list lies in a freeze, and the host's share is
    the first freeze's deadlines, not the second's."""

    async def fly() -> tuple[dict[str, object], dict[str, object], list[tuple[float, float]]]:
        freezes: list[tuple[float, float]] = []
        play = scenario("operation_follow")
        async with sim_session(
            loopback_config(), play, tmp_path, echo=quiet, world_telemetry=("127.0.0.1", 0)
        ) as session:
            assert session.process is not None
            daemon = session.process.pid
            await session.telemetry.wait_for(lambda s: s.robot_p is not None, timeout_s=15.0)
            world = session.world
            probe = await asyncio.create_subprocess_exec(
                sys.executable,
                str(SOAK.HOST_STALLS),
                "--seconds",
                "60",
                stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.PIPE,
            )
            assert probe.stderr is not None
            await asyncio.wait_for(probe.stderr.readline(), 10.0)  # it is probing
            for frozen in ((daemon, probe.pid), (daemon,)):
                await world.until(world.clock(time.monotonic()) + SETTLE_S)
                loop = asyncio.get_running_loop()
                start = loop.time()
                for pid in frozen:
                    os.kill(pid, signal.SIGSTOP)
                await asyncio.sleep(FREEZE_S)  # the fault's length, not a wait for an event
                for pid in frozen:
                    os.kill(pid, signal.SIGCONT)
                freezes.append((start, loop.time()))
            await world.until(world.clock(time.monotonic()) + SETTLE_S)
            probe.terminate()
            host = json.loads((await probe.communicate())[0])
        stats = json.loads((tmp_path / "daemon-stats.json").read_text())
        return stats, host, freezes

    stats, host, freezes = asyncio.run(fly())
    deadlines = stats["missed_deadlines_s"]
    assert isinstance(deadlines, list) and len(deadlines) == stats["missed_ticks"]
    in_freeze = [
        [d for d in deadlines if start - PERIOD_S <= d <= end + PERIOD_S] for start, end in freezes
    ]
    # Each freeze's deadlines are listed one period apart across it. A deadline missed
    # elsewhere is the host's own stall (a loaded CI run listed one, 59 of 60 in the freezes),
    # which the soak's probe, not this test, accounts for.
    for missed in in_freeze:
        assert len(missed) >= FREEZE_S / PERIOD_S - 3
        assert np.diff(missed) == pytest.approx(PERIOD_S, rel=0.01)
    stalls = host["stalls"]
    assert isinstance(stalls, list)
    assert SOAK.host_share(in_freeze[0], stalls, PERIOD_S) == len(in_freeze[0])
    # The probe ran through the second: at most a random host stall's couple of deadlines.
    assert SOAK.host_share(in_freeze[1], stalls, PERIOD_S) <= 2
