"""Soak: the daemon flies the simulated world for a long time; report what drifted.

The scenario is one cycle, repeated to fill ``--minutes``: engage Operation, move the hand
0.3 m forward and 0.2 m up and back (the robot follows and returns), switch to Locking, exit to
idle. Reported at the end (and written to the run folder as soak.json):

- the control loop: missed ticks, latency, compute and jitter percentiles (daemon-stats.json);
- memory: the daemon's resident set at start and end, and sampled every ``--sample-s``;
- modes: the sequence seen, against the cycle's (operation, locking, idle) repeated;
- every fault raised, with how often and when first and last (from telemetry), and every
  warning or error line of the daemon's log.

Exit 1 if the daemon died, the modes were not as expected (a failsafe, say), the daemon missed
more control ticks by itself than the goal allows, or memory grew by more than
``--max-growth-mb``. The goal is 99.9 % of ticks on time over 10 minutes, so the budget is
0.1 % of the run's ticks, and at least the 60 of a 10-minute run: a shorter run with more
misses than that fails every 10 minutes that contain it, one with fewer fails none by itself.

Missed by itself: beside the daemon runs ``scripts/host_stalls.py``, a real-time sleeper that
only the kernel or the hypervisor can hold up. A missed deadline d (the daemon's stats list
when each was) is the host's if that sleeper was stalled at some time in [d, d + one period):
the virtual machine itself did not run then. The report gives the missed ticks
(``missed_ticks``), the host's share (``missed_ticks_host``; the budget takes the rest), and
the host's stalls and steal time. Where the sleeper cannot run real-time (not root), nothing
is the host's.
(On the project's VM, CI soaks missed 1 to 290 ticks on the same code, the high counts with
the daemon's compute p99 four times its usual: docs/performance.md#soak.)
Faults that do not change the mode (mpc_overrun: one tick flown by the fallback;
blind_level_hover: a tick without a fresh estimate) are reported, not failed: on a loaded
machine they happen.

    .venv/bin/python scripts/soak.py --minutes 10 --out runs/soak
"""

from __future__ import annotations

import argparse
import asyncio
import bisect
import contextlib
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from protocol.telemetry import Status
from teleopd.config import load_world
from teleopd.scenario import load_scenario
from teleopd.sim.loopback import loopback_config
from teleopd.sim.runner import DEFAULT_WORLD, sim_session
from teleopd.sim.summary import mode_sequence

CYCLE = """
[[segments]]
name = "rest"
duration_s = 2.0

[[segments]]
name = "engage"
duration_s = 3.5
gesture = "operation"
expect_mode = "operation"

[[segments]]
name = "relax"
duration_s = 1.0

[[segments]]
name = "out"
duration_s = 4.0
move_s = 3.0
hand_m = [[0.6, 0.0, 0.1]]

[[segments]]
name = "back"
duration_s = 4.0
move_s = 3.0
hand_m = [[0.3, 0.0, -0.1]]

[[segments]]
name = "lock"
duration_s = 3.5
gesture = "locking"
expect_mode = "locking"

[[segments]]
name = "exit"
duration_s = 3.5
gesture = "exit"
expect_mode = "idle"
"""
CYCLE_S = 21.5
HEADER = """name = "soak"
description = "Operation out and back, Locking, exit; repeated"

[world]
robot_start_m = [0.0, 0.0, 1.0]

[operator]
shoulder_m = [-2.5, 0.0, 1.4]
hand_m = [0.3, 0.0, -0.1]
"""
STARTUP_S = 5.0
"""Faults in the first seconds (no robot pose yet, the links coming up) are expected."""
MISSED_TICKS_ALLOWED = 1e-3
"""The goal: at most 0.1 % of the control ticks missed ..."""
GOAL_WINDOW_TICKS = 10 * 60 * 100
"""... over 10 minutes at 100 Hz."""


HOST_STALLS = Path(__file__).with_name("host_stalls.py")


def host_share(deadlines: list[float], stalls: list[list[float]], period_s: float) -> int:
    """How many missed deadlines d had a host stall (scheduled, woke) overlapping [d, d + period).

    The stalls are disjoint and in order, so the last one scheduled before d + period is the
    only one that can still be running at d."""
    starts = [s for s, _ in stalls]
    host = 0
    for d in deadlines:
        i = bisect.bisect_left(starts, d + period_s) - 1
        host += i >= 0 and stalls[i][1] > d
    return host


def rss_mb(pid: int) -> float:
    """Resident memory of a process, in MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise ValueError(f"no VmRSS for {pid}")


def faults_seen(statuses: list[Status], times: list[float]) -> dict[str, dict[str, Any]]:
    """Each fault: how often it was raised, and the world times it was first and last raised."""
    seen: dict[str, dict[str, Any]] = {}
    active: set[str] = set()
    for status, t in zip(statuses, times, strict=True):
        now = set(status.faults)
        for fault in sorted(now - active):
            entry = seen.setdefault(fault, {"raised": 0, "first_s": round(t, 2)})
            entry["raised"] += 1
            entry["last_s"] = round(t, 2)
        active = now
    return seen


async def soak(folder: Path, minutes: float, sample_s: float, echo: Any = print) -> dict[str, Any]:
    """Fly the cycle for minutes; the report."""
    cycles = max(1, math.ceil(minutes * 60.0 / CYCLE_S))
    path = folder / "soak.toml"
    path.write_text(HEADER + CYCLE * cycles)
    scenario = load_scenario(path)
    duration = cycles * CYCLE_S + 1.0
    samples: list[dict[str, float]] = []
    probe = await asyncio.create_subprocess_exec(
        sys.executable,
        str(HOST_STALLS),
        "--seconds",
        str(duration + 60.0),
        stdout=asyncio.subprocess.PIPE,
    )
    async with sim_session(
        loopback_config(),
        scenario,
        folder,
        echo=lambda line: None,
        world_telemetry=("127.0.0.1", 0),
        yield_cpu=True,
        plant=load_world(DEFAULT_WORLD).plant,
    ) as session:
        process = session.process
        assert process is not None
        end = session.world.t0 + duration
        while time.monotonic() < end and process.returncode is None:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(
                    process.wait(), min(sample_s, max(0.0, end - time.monotonic()))
                )
            if process.returncode is not None:
                break
            t = session.world.clock(time.monotonic())
            statuses = session.telemetry.statuses
            mode = statuses[-1].mode if statuses else "-"
            samples.append({"t": round(t, 1), "rss_mb": round(rss_mb(process.pid), 1)})
            echo(f"[{t:7.1f} s] mode {mode:<10} daemon rss {samples[-1]['rss_mb']:.1f} MiB")
        died = process.returncode
        telemetry = session.telemetry
    probe.terminate()
    host = json.loads((await probe.communicate())[0] or b"{}")
    stats = json.loads((folder / "daemon-stats.json").read_text()) if died is None else {}
    host_missed = 0
    if host.get("realtime") and stats.get("control_ticks"):
        period = stats["seconds"] / (stats["control_ticks"] + stats["missed_ticks"])
        host_missed = host_share(stats["missed_deadlines_s"], host["stalls"], period)
    log = (folder / "daemon.log").read_text().splitlines()
    modes = mode_sequence(telemetry.statuses)
    expected = scenario.expected_modes()
    faults = faults_seen(telemetry.statuses, telemetry.times)
    late = {k: v for k, v in faults.items() if v["last_s"] > STARTUP_S}
    report = {
        "minutes": round(duration / 60.0, 2),
        "cycles": cycles,
        "daemon_died_with": died,
        "exit_code": session.process.returncode if session.process else None,
        "modes_as_expected": modes == expected,
        "mode_changes": len(modes),
        "missed_ticks": stats.get("missed_ticks"),
        "missed_ticks_host": host_missed,
        "host": {k: v for k, v in host.items() if k != "stalls"}
        | {"stalls": len(host.get("stalls", []))},
        "control_ticks": stats.get("control_ticks"),
        "setpoint_hz": round(stats.get("setpoint_hz", 0.0), 2),
        "cpu_percent": round(stats.get("cpu_percent", 0.0), 1),
        "latency_ms": {k[8:]: round(v, 2) for k, v in stats.items() if k.startswith("latency_")},
        "compute_ms": {k[8:]: round(v, 2) for k, v in stats.items() if k.startswith("compute_")},
        "jitter_ms": {k[7:]: round(v, 2) for k, v in stats.items() if k.startswith("jitter_")},
        "rss_mb": {
            "start": round(stats.get("rss_start_mb", 0.0), 1),
            "end": round(stats.get("rss_mb", 0.0), 1),
            "samples": samples,
        },
        "faults": faults,
        "faults_after_startup": late,
        "rejections": dict(telemetry.statuses[-1].rejections) if telemetry.statuses else {},
        "log_warnings": [line for line in log if " WARNING " in line or " ERROR " in line],
    }
    return report


def verdict(report: dict[str, Any], max_growth_mb: float) -> list[str]:
    """What went wrong, if anything."""
    problems = []
    if report["daemon_died_with"] is not None or report["exit_code"] != 0:
        problems.append(f"daemon exit {report['exit_code']}")
    if not report["modes_as_expected"]:
        problems.append("modes not as expected")
    ticks = report["control_ticks"] or 0
    budget = MISSED_TICKS_ALLOWED * max(ticks, GOAL_WINDOW_TICKS)
    missed, host = report["missed_ticks"], report["missed_ticks_host"]
    if missed is None or missed - host > budget:
        problems.append(
            f"missed ticks {missed} of {ticks}, {host} of them the host's (budget {budget:.0f})"
        )
    growth = report["rss_mb"]["end"] - report["rss_mb"]["start"]
    if growth > max_growth_mb:
        problems.append(f"memory grew {growth:.1f} MiB")
    return problems


def main() -> int:
    """Run the soak; print the report; exit 1 on any problem."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--sample-s", type=float, default=10.0, help="memory sample period")
    parser.add_argument("--max-growth-mb", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=Path("runs"), help="parent of the run folder")
    args = parser.parse_args()
    folder = args.out / time.strftime("soak-%Y%m%d-%H%M%S")
    folder.mkdir(parents=True, exist_ok=True)
    report = asyncio.run(soak(folder, args.minutes, args.sample_s))
    problems = verdict(report, args.max_growth_mb)
    report["problems"] = problems
    (folder / "soak.json").write_text(json.dumps(report, indent=2) + "\n")
    shown = {k: v for k, v in report.items() if k != "rss_mb"}
    print(
        json.dumps(
            {**shown, "rss_mb": {k: v for k, v in report["rss_mb"].items() if k != "samples"}},
            indent=2,
        )
    )
    print(f"{folder}/soak.json: " + ("OK" if not problems else "FAILED: " + "; ".join(problems)))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
