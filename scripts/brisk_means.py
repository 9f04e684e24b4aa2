"""The tracking figures of `teleopd bench mpc` (our MPC only) for [mpc] settings, one row each.

Each argument is a JSON object of MpcConfig overrides ('{}' is the defaults). A row is
``teleopd.bench.mpc.our_mpc`` for that setting (the bench's FULL scenario on the nominal,
disturbed and 50 ms-link plants, the brisk hand on the nominal and disturbed plants) and
tests/test_mpc.py's 90° pitch step on the RK4 model, printed as one JSON line: the bench's keys
for our MPC, the step's wander (the largest position excursion, m) and settle time (s,
attitude within 2° from then on), and the valve twist's wander (m, ``valve_twist``).
docs/brisk.md's tables come from it:

    python scripts/brisk_means.py '{}' authors '{"command_latency_s": 0.0}'
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from teleopd.bench import mpc as bench
from teleopd.config import AUTHORS_MPC, MpcConfig, RobotConfig
from teleopd.geometry import quat_error_angle, quat_from_axis_angle, quat_mul

ROBOT = RobotConfig()
PITCH_90 = quat_from_axis_angle((0.0, 1.0, 0.0), 0.5 * math.pi)


def step_90(cfg: MpcConfig, seconds: float = 6.0) -> tuple[float, float]:
    """The 90° pitch step of tests/test_mpc.py on the MPC's own model: the largest position
    excursion (m), and the time from which the attitude stays within SETTLE_DEG (s)."""
    flight = bench.fly_model(ROBOT, cfg, np.zeros(3), PITCH_90, seconds)
    errors = np.degrees([quat_error_angle(x[6:10], PITCH_90) for x in flight.states])
    outside = np.nonzero(errors > bench.SETTLE_DEG)[0]
    settle = (outside[-1] + 1) * 0.01 if len(outside) else 0.0
    return float(np.abs(flight.states[:, :3]).max()), float(settle)


def _raised_cosine(x: float) -> float:
    """0 before 0, 1 after 1, a half cosine between."""
    return 0.5 - 0.5 * math.cos(math.pi * min(max(x, 0.0), 1.0))


def valve_attitude(t: float) -> np.ndarray:
    """The paper's valve on the MPC's own model: pitch 90° over 4.5 s, then from 7 s a 60°
    twist about the fork (world x) over 3 s, both raised-cosine."""
    pitch = quat_from_axis_angle((0.0, 1.0, 0.0), 0.5 * math.pi * _raised_cosine(t / 4.5))
    twist = quat_from_axis_angle(
        (1.0, 0.0, 0.0), math.radians(60.0) * _raised_cosine((t - 7.0) / 3.0)
    )
    return quat_mul(twist, pitch)


def valve_twist(cfg: MpcConfig) -> float:
    """The largest position excursion (m) during the valve's twist and the second after it,
    holding the origin: the drift that takes the fork out of the hub (docs/brisk.md)."""
    flight = bench.fly_model(ROBOT, cfg, np.zeros(3), valve_attitude, 11.0)
    return float(np.linalg.norm(flight.states[700:, :3], axis=1).max())


def main() -> None:
    """One JSON line per setting given."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "settings",
        nargs="+",
        help="JSON objects of [mpc] overrides; 'authors' is the authors' NMPC settings "
        "(teleopd.config.AUTHORS_MPC)",
    )
    for setting in parser.parse_args().settings:
        overrides = AUTHORS_MPC if setting == "authors" else json.loads(setting)
        cfg = MpcConfig(**{"time_budget_ms": 1e9, **overrides})  # a slow tick must not count
        figures = bench.our_mpc(cfg)
        figures["step_wander_m"], figures["step_settle_s"] = step_90(cfg)
        figures["valve_twist_wander_m"] = valve_twist(cfg)
        figures = {key: round(value, 4) for key, value in figures.items()}
        print(json.dumps({"mpc": overrides, **figures}), flush=True)


if __name__ == "__main__":
    main()
