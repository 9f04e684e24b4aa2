"""How far the fork's tool point strays from the valve hub while it should sit in it.

Usage: python scripts/fork_wander.py RUN_FOLDER ... [--from SEGMENT] [--to SEGMENT]

For each `teleopd sim` run folder (with its flight log, flights/): the tool point's distance
from the scenario's valve hub over the segments from --from to --to (default the paper
session's turn_valve and hold_turned: the fork should stay in the hub while it turns the
valve), from the robot poses the daemon recorded: min, median, max and the share of the time
within the valve's tolerance. docs/brisk.md ("Fourth look") has the figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from teleopd.recording import load_session
from teleopd.scenario import load_scenario
from teleopd.sim.runner import FLIGHT_LOGS, scenario_path
from teleopd.sim.summary import fork_off_valve, valve_frame


def wander(folder: Path, first: str, last: str) -> dict[str, float]:
    """The tool point's distance from the hub (mm) over segments first..last of one run."""
    scenario = load_scenario(
        scenario_path(json.loads((folder / "summary.json").read_text())["scenario"])
    )
    valve = scenario.spec.world.valve
    if valve is None:
        raise SystemExit(f"{folder}: the scenario has no valve")
    start, end = scenario.span(first)[0], scenario.span(last)[1]
    session = load_session(folder / FLIGHT_LOGS)
    tool = np.array(session.config.robot.end_effector_offset_m)
    hub, axis = valve_frame(valve)
    poses = [r for r in session.records if r["kind"] == "mocap" and "robot" in r["bodies"]]
    t0 = poses[0]["now"]  # the world's clock starts with the daemon's first message
    distances = []
    for record in poses:
        if start <= record["now"] - t0 <= end:
            _, _, p, q = record["bodies"]["robot"]
            distances.append(fork_off_valve(hub, axis, np.array(p), np.array(q), tool)[0])
    d = np.array(distances) * 1e3
    return {
        "min_mm": float(d.min()),
        "median_mm": float(np.median(d)),
        "max_mm": float(d.max()),
        "within_tolerance": float(np.mean(d <= valve.tolerance_m * 1e3)),
    }


def main() -> int:
    """Print one line per run folder."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=Path, help="teleopd sim run folders")
    parser.add_argument("--from", dest="first", default="turn_valve", help="first segment")
    parser.add_argument("--to", dest="last", default="hold_turned", help="last segment")
    args = parser.parse_args()
    for folder in args.folders:
        w = wander(folder, args.first, args.last)
        print(
            f"{folder}: tip from hub min {w['min_mm']:.1f}, median {w['median_mm']:.1f}, "
            f"max {w['max_mm']:.1f} mm; within tolerance {w['within_tolerance']:.0%} of the time"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
