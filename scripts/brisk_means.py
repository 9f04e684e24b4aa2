"""The tracking figures of `teleopd bench mpc` (our MPC only) for [mpc] settings, one row each.

Each argument is a JSON object of MpcConfig overrides ('{}' is the defaults). A row flies the
bench's FULL scenario on the nominal, disturbed and 50 ms-link plants, the brisk hand on the
nominal and disturbed plants, and tests/test_mpc.py's 90° pitch step on the RK4 model, and
prints one JSON line: the bench's keys, the 50 ms link's turn settle, and the step's wander
(the largest position excursion, m) and settle time (s, attitude within 2° from then on).
docs/brisk.md's tables come from it:

    python scripts/brisk_means.py '{}' '{"max_attitude_error_rad": 0.5}'
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from teleopd.bench import mpc as bench
from teleopd.config import MpcConfig, PlantConfig, RobotConfig
from teleopd.control.mpc import Mpc
from teleopd.geometry import quat_error_angle, quat_from_axis_angle

ROBOT = RobotConfig()
PITCH_90 = quat_from_axis_angle((0.0, 1.0, 0.0), 0.5 * math.pi)


def step_90(cfg: MpcConfig, seconds: float = 6.0) -> tuple[float, float]:
    """The 90° pitch step of tests/test_mpc.py (RK4 plant, 100 Hz): wander (m), settle (s)."""
    mpc = Mpc(ROBOT, cfg)
    x = mpc.model.hover_state(np.zeros(3))
    wander, settle = 0.0, 0.0
    for tick in range(round(seconds * 100)):
        result = mpc.step(x, np.zeros(3), PITCH_90, tick * 0.01)
        u = np.concatenate((result.thrust, result.servo_cmd))
        for _ in range(10):
            x = mpc.model.step(x, u, 1e-3)
        wander = max(wander, float(np.abs(x[:3]).max()))
        if math.degrees(quat_error_angle(x[6:10], PITCH_90)) > bench.SETTLE_DEG:
            settle = (tick + 1) * 0.01
    return wander, settle


def row(cfg: MpcConfig) -> dict[str, float]:
    """The figures of one setting."""

    def flown(plant: PlantConfig, scenario: bench.Scenario) -> bench.Flight:
        return bench.fly(bench.mpc_controller(Mpc(ROBOT, cfg)), scenario, plant, ROBOT)

    nominal, disturbed = flown(bench.NOMINAL, bench.FULL), flown(bench.DISTURBED, bench.FULL)
    late = flown(bench.LATE, bench.FULL)
    gentle, late_gentle = bench.tracking(nominal, bench.FULL), bench.tracking(late, bench.FULL)
    turns = bench.FULL.turns()
    figures = {
        "rmse_p_m": gentle["rmse_p_m"],
        "rmse_att_deg": gentle["rmse_att_deg"],
        "late_rmse_att_deg": late_gentle["rmse_att_deg"],
        "turn_settle_s": bench.turn_settle(nominal, turns),
        "disturbed_turn_settle_s": bench.turn_settle(disturbed, turns),
        "late_turn_settle_s": bench.turn_settle(late, turns),
    }
    figures |= bench.brisk(flown(bench.NOMINAL, bench.BRISK), bench.BRISK, "")
    figures |= bench.brisk(flown(bench.DISTURBED, bench.BRISK), bench.BRISK, "disturbed_")
    figures["step_wander_m"], figures["step_settle_s"] = step_90(cfg)
    return figures


def main() -> None:
    """One JSON line per setting given."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("settings", nargs="+", help="JSON objects of [mpc] overrides")
    for setting in parser.parse_args().settings:
        overrides = json.loads(setting)
        cfg = MpcConfig(**{"time_budget_ms": 1e9, **overrides})  # a slow tick must not count
        figures = {key: round(value, 4) for key, value in row(cfg).items()}
        print(json.dumps({"mpc": overrides, **figures}), flush=True)


if __name__ == "__main__":
    main()
