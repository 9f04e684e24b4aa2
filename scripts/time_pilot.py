"""Time the pilot's work per call kind, replaying a flight log in one process (hot caches).

Usage: python scripts/time_pilot.py LOG [--repeat N] [--save FILE.npz] [--compare FILE.npz]

Every recorded input and decision is fed to a fresh Pilot as `teleopd replay` does
(teleopd.replay.pilot_calls, arguments decoded before the clock starts) and each call is timed;
of N replays the fastest is reported, as µs per call and ms per second of flight for each kind
(mocap, glove, imu, tick, prepare, control). The daemon's own figures (`teleopd bench loop`)
are two to three times these on this project's VM, where the simulated world shares the
cores; these isolate the pilot's code and move little with the machine's load. --save writes
the replay's setpoints; --compare prints their largest difference from a saved run, e.g. of
another checkout (`git worktree`): how a speed-up shows it changed nothing, or only rounding.
A flight log at 240 Hz comes from `teleopd sim --mocap-hz 240 --duration 40 --out DIR`.
A developer tool, not a test.
"""

from __future__ import annotations

import argparse
import gc
import time
from collections import Counter
from pathlib import Path

import numpy as np

from teleopd.pilot import ActuatorSetpoint, Pilot
from teleopd.recording import Record, RecordJournal, load_session
from teleopd.replay import pilot_calls


def _drop(record: Record) -> None:
    """A journal sink that keeps nothing."""


def replay_timed(log: Path) -> tuple[Counter[str], Counter[str], list[ActuatorSetpoint], float]:
    """One replay: seconds and calls per kind, the actuator setpoints, the flight's length (s)."""
    session = load_session(log)
    # With a journal, as the daemon's (its records built, then dropped instead of written).
    pilot = Pilot(session.config, mpc_time_budget=False, journal=RecordJournal(_drop))
    calls = list(pilot_calls(session, pilot))
    times = [r.get("now", r.get("t")) for r in session.records if "now" in r or "t" in r]
    seconds, counts = Counter[str](), Counter[str]()
    setpoints: list[ActuatorSetpoint] = []
    clock = time.perf_counter
    gc.disable()  # a collection would land on whichever call allocated last
    try:
        for kind, call in calls:
            start = clock()
            out = call()
            seconds[kind] += clock() - start
            counts[kind] += 1
            if isinstance(out, ActuatorSetpoint):
                setpoints.append(out)
    finally:
        gc.enable()
    return seconds, counts, setpoints, max(times) - min(times)


def main() -> None:
    """Replay N times and print the fastest replay's figures."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("log", type=Path, help="a flight log or a folder (its newest session)")
    parser.add_argument("--repeat", type=int, default=5, help="replays (default 5)")
    parser.add_argument("--save", type=Path, help="write the setpoints to this .npz")
    parser.add_argument("--compare", type=Path, help="a saved .npz to compare the setpoints with")
    args = parser.parse_args()
    runs = [replay_timed(args.log) for _ in range(args.repeat)]
    seconds, counts, setpoints, span = min(runs, key=lambda run: sum(run[0].values()))
    print(f"flight {span:.1f} s, fastest of {args.repeat} replays")
    print(f"  {'kind':8s} {'calls':>7s} {'us/call':>8s} {'ms/s':>6s}")
    rows = [(kind, counts[kind], total) for kind, total in seconds.most_common()]
    for kind, n, total in [*rows, ("all", sum(counts.values()), sum(seconds.values()))]:
        per_call = f"{total / n * 1e6:8.1f}" if kind != "all" else " " * 8
        print(f"  {kind:8s} {n:7d} {per_call} {total / span * 1e3:6.2f}")
    t = np.array([s.t for s in setpoints])
    thrust = np.array([s.thrust for s in setpoints])
    servo = np.array([s.servo for s in setpoints])
    if args.save:
        np.savez(args.save, t=t, thrust=thrust, servo=servo)
    if args.compare:
        old = np.load(args.compare)
        if old["t"].shape != t.shape or (old["t"] != t).any():
            print(f"setpoints: not the same ticks as {args.compare}")
            return
        identical = (old["thrust"] == thrust).all() and (old["servo"] == servo).all()
        d_thrust = np.abs(old["thrust"] - thrust).max()
        d_servo = np.abs(old["servo"] - servo).max()
        print(
            f"setpoints against {args.compare}: identical {bool(identical)}, "
            f"largest difference {d_thrust:.2e} N, {d_servo:.2e} rad"
        )


if __name__ == "__main__":
    main()
