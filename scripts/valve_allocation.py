"""The static allocations that hold a flight's Operation targets: the MPC's hold reference and
the best the allocation's null space offers.

Usage: python scripts/valve_allocation.py LOG [--from S] [--to S] [--every S]

For each Operation target in the flight log between --from and --to (seconds since the log's
first input), prints what ``teleopd.control.mpc.hold_input`` allocates to hold that attitude
still (the pseudo-inverse's minimum-norm rotor forces: thrusts and servo angles), and the
largest smallest-rotor thrust any exact allocation reaches within thrust_max, found by a grid
over the wrench matrix's two-dimensional null space (internal forces). Where the first falls
toward thrust_min and its servos turn by half a turn while the second stays high, the
hold reference passes a singularity of its own choice, not one of the airframe. docs/brisk.md
(its third look at the valve) reads the paper session's valve twist so:

    teleopd sim --lockstep --scenario paper_experiment --out runs/paper
    python scripts/valve_allocation.py runs/paper/*/flights/*.msgpack --from 51 --to 56

A developer tool, not a test.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from teleopd.control.allocation import PdController, null_space
from teleopd.control.model import RobotModel
from teleopd.control.mpc import hold_input
from teleopd.geometry import quat_to_matrix
from teleopd.recording import load_session

GRID = np.linspace(-15.0, 15.0, 121)
"""Null-space coefficients searched, N per unit null vector, on each of the two axes."""


def best_floor(pinv_forces: np.ndarray, null: np.ndarray, thrust_max: float) -> float:
    """The largest smallest-rotor thrust (N) of pinv_forces plus a null-space offset on GRID
    with every thrust within thrust_max."""
    best = 0.0
    for a in GRID:
        for b in GRID:
            forces = pinv_forces + null @ np.array([a, b])
            thrust = np.hypot(forces[:4], forces[4:])
            if thrust.max() <= thrust_max:
                best = max(best, float(thrust.min()))
    return best


def main() -> None:
    """One line per printed target."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log", type=Path, help="a flight log (.msgpack) or its folder")
    parser.add_argument("--from", dest="start", type=float, default=0.0, help="s since start")
    parser.add_argument("--to", dest="end", type=float, default=math.inf, help="s since start")
    parser.add_argument("--every", type=float, default=0.5, help="s between printed targets")
    args = parser.parse_args()
    session = load_session(args.log)
    robot = session.config.robot
    model = RobotModel(robot)
    allocator = PdController(robot).allocator
    airframe = allocator.airframe
    pinv = np.linalg.pinv(allocator.matrix)
    null = null_space(allocator.matrix)
    weight = np.array([0.0, 0.0, model.mass * model.gravity])
    first = next(record["now"] for record in session.records if "now" in record)
    shown = -math.inf
    print("t s | hold reference: thrust N, servo deg | best smallest thrust N")
    for record in session.records:
        if record["kind"] != "tick" or record["mode"] != "operation":
            continue
        t = record["now"] - first
        if not (args.start <= t <= args.end and t >= shown + args.every):
            continue
        shown = t
        q = np.array(record["target_q"])
        hold = hold_input(model, allocator, q, np.zeros(6))
        forces = pinv @ np.r_[quat_to_matrix(q).T @ weight, np.zeros(3)]
        floor = best_floor(forces, null, airframe.thrust_max)
        print(
            f"{t:6.1f} | {np.round(hold.thrust, 1)} {np.round(np.degrees(hold.servo))} "
            f"| {floor:.1f}"
        )


if __name__ == "__main__":
    main()
