"""The simulated run's summary: mode sequence and failsafes (on made-up telemetry), and what a
summary says about the world it flew (the seed's drawn plant, faults, the geofence)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from protocol.telemetry import Status
from teleopd.config import Config, WorldConfig
from teleopd.scenario import Valve
from teleopd.sim import summary as sim_summary
from teleopd.sim.loopback import scenario
from teleopd.sim.randomization import draw_world
from teleopd.sim.runner import TelemetryLog, summarize
from teleopd.sim.summary import failsafes, faults_raised, left_box, mode_sequence, ridden_through
from teleopd.sim.world import World
from tests.helpers import quiet


def _statuses(*modes: str) -> list[Status]:
    """One status per mode, 20 ms apart."""
    return [
        Status(
            t=0.02 * i,
            mode=mode,  # type: ignore[arg-type]
            target_p=None,
            target_q=None,
            robot_p=None,
            robot_q=None,
            gesture=None,
            hold_progress=None,
            hold_remaining_s=None,
            faults=(),
            mpc_ms=None,
            rejections={},
        )
        for i, mode in enumerate(modes)
    ]


def test_a_failsafe_ridden_through_is_not_a_change_of_mode() -> None:
    statuses = _statuses(
        "idle", "operation", "failsafe", "failsafe", "operation", "cartesian", "failsafe",
        "cartesian", "idle",
    )  # fmt: skip
    assert mode_sequence(statuses) == ["operation", "cartesian", "idle"]
    assert ridden_through(statuses) == 2


def test_a_failsafe_that_ended_the_mode_stays_in_the_sequence() -> None:
    statuses = _statuses("idle", "operation", "failsafe", "idle", "operation")
    assert mode_sequence(statuses) == ["operation", "failsafe", "idle", "operation"]
    assert ridden_through(statuses) == 0


def test_failsafes_count_every_entry_ridden_through_or_not() -> None:
    statuses = _statuses("idle", "operation", "failsafe", "operation", "failsafe", "idle")
    assert failsafes(statuses) == 2
    assert failsafes(_statuses("idle", "operation")) == 0


def test_faults_raised_are_every_fault_seen_once() -> None:
    statuses = _statuses("idle", "operation", "operation")
    statuses[1] = replace(statuses[1], faults=("mpc_overrun", "geofence"))
    statuses[2] = replace(statuses[2], faults=("geofence",))
    assert faults_raised(statuses) == ["geofence", "mpc_overrun"]


def test_left_box_is_any_sample_outside_on_any_axis() -> None:
    inside = np.array([[0.0, 0.0, 1.0], [3.4, -2.9, 1.9]])
    assert not left_box(inside, (-3.5, -3.0, 0.0), (3.5, 3.0, 2.0))
    assert left_box(np.vstack([inside, [0.0, 0.0, -0.01]]), (-3.5, -3.0, 0.0), (3.5, 3.0, 2.0))
    assert not left_box(np.empty((0, 3)), (0, 0, 0), (1, 1, 1))


def test_the_summary_carries_the_seed_the_drawn_plant_and_the_geofence() -> None:
    draw = draw_world(WorldConfig(), 21)
    world = World(Config(), scenario("operation_follow"), draw.plant, seed=21, mocap_rate_hz=240.0)
    telemetry = TelemetryLog(world, echo=quiet)
    statuses = _statuses("idle", "operation")
    statuses[1] = replace(statuses[1], faults=("robot_outside_geofence",))
    telemetry.statuses, telemetry.times = statuses, [0.0, 0.02]
    world.trace.t = [0.0, 0.02]
    world.trace.p = [np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 2.5])]  # above the 2 m top
    world.trace.q = [np.array([1.0, 0.0, 0.0, 0.0])] * 2
    summary = summarize(world, telemetry, 0, 1.0)
    assert summary["seed"] == 21 and summary["mocap_rate_hz"] == 240.0
    assert summary["plant"] == draw.plant.model_dump(mode="json")
    assert summary["faults"] == ["robot_outside_geofence"]
    assert summary["left_geofence"] is True
    assert summary["failsafes"] == 0


def test_docking_says_how_long_the_fork_stayed_in_the_hub() -> None:
    """A level fork (tool 0.2 m up, valve axis z) sweeping through the hub at 0.1 m/s is within
    the 30 mm tolerance for 0.6 s (30 mm each side); one that stops in the hub holds it to the
    end; one tilted past 45 degrees never docks."""
    valve = Valve(position_m=(0.0, 0.0, 1.2), axis=(0.0, 0.0, 1.0), tolerance_m=0.03)
    tool = np.array([0.0, 0.0, 0.2])
    t = np.arange(0.0, 2.0, 0.01)
    level = np.tile([1.0, 0.0, 0.0, 0.0], (t.size, 1))
    sweep = np.column_stack((0.1 * (t - 1.0), np.zeros(t.size), np.ones(t.size)))
    passing = sim_summary.docking(valve, t, sweep, level, tool)
    assert passing.docked and passing.closest_m < 1e-9
    assert passing.held_s == pytest.approx(0.6, abs=0.011)  # |x| <= 30 mm for 0.6 s
    stopping = sim_summary.docking(valve, t, np.minimum(sweep, [0.0, 0.0, 1.0]), level, tool)
    assert stopping.held_s == pytest.approx(t[-1] - 0.7, abs=0.011)  # from x = -30 mm on
    tilted = np.tile([math.cos(0.4), math.sin(0.4), 0.0, 0.0], (t.size, 1))  # 45.8 deg about x
    assert not sim_summary.docking(valve, t, sweep, tilted, tool).docked
    assert sim_summary.docking(valve, t, sweep, tilted, tool).held_s == 0.0
