"""The simulated flight starts as a real one does: the flight controller's own loop holds the start
pose (position hold on mocap) until teleopd's setpoints arrive, and hands over without a bump."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from protocol.mavlink import MAV_AUTOPILOT_PX4, MAV_TYPE_QUADROTOR, MavlinkCodec
from teleopd.bench.mpc import HOLD_SETTLE_S, QUICK, Scenario, fly, mpc_controller
from teleopd.config import MpcConfig, PlantConfig, RobotConfig
from teleopd.control.allocation import PdController
from teleopd.control.mpc import Mpc
from teleopd.geometry import IDENTITY_Q, quat_error_angle, quat_from_axis_angle, quat_to_matrix
from teleopd.sim import lockstep
from teleopd.sim.flight_controller import OwnLoop, SimFlightController
from teleopd.sim.loopback import loopback_config, scenario
from teleopd.sim.plant import Plant
from teleopd.sim.runner import sim_session
from teleopd.sim.world import World
from tests.helpers import quiet

pytestmark = pytest.mark.flight  # every test flies the world's plant

ROBOT = RobotConfig()
START = (np.array([0.0, 0.0, 1.0]), IDENTITY_Q)
COG_2CM_X = PlantConfig(cog_offset_m=(0.02, 0.0, 0.0))


def _flight_controller(hold: tuple[np.ndarray, np.ndarray] | None) -> SimFlightController:
    """The sans-I/O autopilot with no-op setpoint callbacks."""
    codec = MavlinkCodec(1, 1, mav_type=MAV_TYPE_QUADROTOR, autopilot=MAV_AUTOPILOT_PX4)
    return SimFlightController(
        codec, ROBOT, lambda: START, lambda *a: None, lambda *a: None, hold=hold
    )


def test_the_own_loop_holds_the_start_pose_until_the_first_good_actuator_setpoint() -> None:
    """own_target is the hold pose until a valid SET_ACTUATOR_CONTROL_TARGET (a non-finite one
    does not take over); a pose setpoint (profile pose) becomes the own loop's target."""
    sim = _flight_controller(START)
    teleopd = MavlinkCodec(1, 191)
    fc = sim.codec

    def feed(data: bytes, now: float) -> None:
        sim.handle(fc.receive(data, now), now)

    assert sim.own_target is START
    plain = mavlink2.MAVLink(None, 1, 191)
    nan = plain.set_actuator_control_target_encode(0, 0, 1, 1, [math.nan] * 8)
    feed(bytes(nan.pack(plain)), 1.0)
    assert sim.ignored == {"non_finite": 1}
    assert sim.own_target is START
    feed(teleopd.actuator_setpoint([7.0] * 4, [0.0] * 4, ROBOT, 1.1), 1.1)
    assert sim.own_target is None
    feed(teleopd.pose_setpoint([1.0, 2.0, 3.0], IDENTITY_Q, 1.2), 1.2)
    assert sim.own_target is not None
    np.testing.assert_allclose(sim.own_target[0], [1.0, 2.0, 3.0], atol=1e-6)
    assert _flight_controller(None).own_target is None  # the open-loop start


@pytest.mark.parametrize("ki", [True, False])
def test_the_own_loops_integral_action_holds_a_robot_with_its_cog_off_centre_level(
    ki: bool,
) -> None:
    """With a 2 cm CoG offset the PD alone settles tens of degrees off level; the own loop's
    integrators bring it to within 0.05° and 0.5 mm in 15 s (the world's HOLD_SETTLE_S)."""
    plant = Plant(ROBOT, COG_2CM_X)
    plant.reset(*START)
    loop = OwnLoop(PdController(ROBOT), *((0.5, 1.0) if ki else (1e-9, 1e-9)))
    for frame in range(15 * 120):
        plant.step_until(frame / 120.0)
        s = plant.state()
        command = loop.command(s.t, s.p, s.v, s.q, s.omega, *START)
        plant.apply(command.thrust, command.servo, s.t)
    s = plant.state()
    tilt_deg = math.degrees(quat_error_angle(s.q, IDENTITY_Q))
    if ki:
        assert tilt_deg < 0.05 and np.linalg.norm(s.p - START[0]) < 5e-4
    else:
        assert tilt_deg > 20.0


@pytest.mark.parametrize("start", ["position_hold", "open_loop"])
def test_the_world_starts_at_rest_on_the_trim_or_open_loop(start: str) -> None:
    """position_hold: world time 0 finds the robot at the scenario's start pose, at rest, on
    the trim thrusts its own loop found (no longer four equal ones); open_loop: four equal
    hover thrusts, as before (the broken-start case the last resort is tested with)."""
    options = COG_2CM_X.model_copy(update={"start": start})
    world = World(loopback_config(), scenario("paper_experiment"), options)
    s = world.truth()
    assert s.t == 0.0
    np.testing.assert_allclose(s.p, [-1.0, -0.5, 1.0])
    np.testing.assert_allclose(s.v, 0.0)
    spread = float(np.ptp(s.thrust))
    if start == "position_hold":
        # The CoG 2 cm towards +x: the rotors on +x carry more (0.02 m x weight / arm length).
        assert spread > 1.0
        assert sum(s.thrust) == pytest.approx(world.plant.true_mass * ROBOT.gravity_m_s2, rel=1e-3)
    else:
        assert spread == 0.0


TAKEOVER_WINDOW_S = 2.0
"""The takeover's bump is measured over this long after teleopd's first setpoint."""
BUMPLESS_M, BUMPLESS_DEG = 0.001, 0.1
"""The takeover of a robot whose model teleopd knows: the world hands over at rest on the trim."""
UNKNOWN_COG_M_PER_M, UNKNOWN_COG_DEG_PER_M = 5.0, 500.0
"""A horizontal CoG offset c the MPC does not know: its first command is the nominal hover,
without the trim torque m g c, until its disturbance observer (0.1 s) has learnt it; the robot
tips and drifts (measured 1.9 cm and 3.6° per cm at the defaults, 3.3 cm and 3.7° at the
authors' settings, about the same from four equal thrusts; docs/cog_sweep.md). Bound:
5 cm and 5° per cm. A bumpless takeover there needs the daemon to start with the trim."""


def _largest_move(p: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """The largest distance (m) and rotation (deg) of the poses (p, q) from the first one."""
    dp = float(np.max(np.linalg.norm(p - p[0], axis=1)))
    return dp, max(math.degrees(quat_error_angle(q[0], qi)) for qi in q)


def _mpc_takeover(cog_offset_m: tuple[float, float, float]) -> tuple[float, float]:
    """teleopd's MPC (lockstep, as bench mpc flies it) takes the robot over from the position
    hold at the start pose and holds it: its largest move in TAKEOVER_WINDOW_S."""
    robot = RobotConfig()
    hover = Scenario(hover_s=TAKEOVER_WINDOW_S, step_s=0.01, pitch_s=0.01, operation_s=0.01)
    mpc = Mpc(robot, MpcConfig(time_budget_ms=1e9))
    plant = PlantConfig(cog_offset_m=cog_offset_m)
    flight = fly(mpc_controller(mpc), hover, plant, robot, hold_start=True)
    window = flight.t <= TAKEOVER_WINDOW_S
    return _largest_move(flight.p[window], flight.q[window])


@pytest.mark.parametrize("cog_offset_m", [(0.0, 0.0, 0.0), (0.0, 0.0, 0.01), (0.0, 0.0, -0.01)])
def test_the_mpc_takes_over_from_position_hold_without_a_bump(
    cog_offset_m: tuple[float, float, float],
) -> None:
    """A robot whose horizontal CoG teleopd knows (nominal, or 1 cm up or down): the takeover
    moves it less than BUMPLESS_M and BUMPLESS_DEG."""
    jump_m, jump_deg = _mpc_takeover(cog_offset_m)
    assert jump_m < BUMPLESS_M and jump_deg < BUMPLESS_DEG, (jump_m, jump_deg)


def test_the_takeover_of_an_unknown_horizontal_cog_offset_is_bounded() -> None:
    """CoG 2 cm off centre in x, unknown to the MPC: the takeover's bump stays within
    UNKNOWN_COG_M_PER_M and UNKNOWN_COG_DEG_PER_M times the offset."""
    jump_m, jump_deg = _mpc_takeover((0.02, 0.0, 0.0))
    assert jump_m < 0.02 * UNKNOWN_COG_M_PER_M and jump_deg < 0.02 * UNKNOWN_COG_DEG_PER_M, (
        jump_m,
        jump_deg,
    )


@pytest.mark.parametrize("start", ["position_hold", "open_loop"])
def test_the_robot_waits_for_the_daemon_in_position_hold(start: str, tmp_path: Path) -> None:
    """CoG 2 cm off centre, the real daemon (its own process) in the loop: in position hold
    the robot waits at the start pose (within 1 mm, 0.1°) until teleopd's first setpoint (or,
    if there is none yet, its first fix of the robot);
    start = "open_loop", the old start kept as a broken-controller case, tips it far over in
    the daemon's start-up."""
    config = loopback_config()
    plant = PlantConfig(cog_offset_m=(0.02, 0.0, 0.0), start=start)

    async def run() -> tuple[float, float]:
        async with sim_session(
            config,
            scenario("paper_experiment"),
            tmp_path,
            echo=quiet,
            world_telemetry=("127.0.0.1", 0),
            plant=plant,
        ) as session:
            trace = session.world.trace
            # The daemon's first fix of the robot (open loop, it may never send a setpoint: the
            # robot has left the geofence by then).
            await session.telemetry.wait_for(lambda s: s.robot_p is not None, timeout_s=30.0)
            t = np.array(trace.t)
            before = t <= (trace.command_times[0] if trace.command_times else t[-1])
            return _largest_move(np.array(trace.p)[before], np.array(trace.q)[before])

    wait_m, wait_deg = asyncio.run(run())
    if start == "position_hold":
        assert wait_m < 0.001 and wait_deg < 0.1, (wait_m, wait_deg)
    else:
        assert wait_deg > 20.0, wait_deg


PIVOT_M = (0.03, 0.03, -0.03)
"""A rigid body's pivot left at its markers' centroid: 5 cm from the body origin (the CoG)."""


def test_the_fake_motive_streams_the_rigid_bodys_pivot() -> None:
    """mocap_pivot_m: the streamed position is the body origin plus the pivot turned with the
    body; the attitude is the body's."""
    plant = Plant(ROBOT, PlantConfig(mocap_pivot_m=PIVOT_M))
    q = quat_from_axis_angle((0.0, 1.0, 0.0), math.pi / 2)  # pitched 90°: body x is world -z
    plant.reset(np.array([1.0, 2.0, 1.0]), q)
    p_seen, q_seen = plant.mocap_pose(0.0)
    np.testing.assert_allclose(p_seen, [1.0 - 0.03, 2.0 + 0.03, 1.0 - 0.03], atol=1e-12)
    assert quat_error_angle(q_seen, q) < 1e-12


def test_the_mpc_flies_the_mocap_pivot_onto_its_target() -> None:
    """The MPC takes the tracked point for the CoG (the paper's assumption): with the pivot
    5 cm off it still holds that point on the target within 5 mm, measured as bench mpc
    measures its steady error (from HOLD_SETTLE_S after the 1 m step; 1.7 mm, nominal 1.4);
    the CoG itself then sits at the offset from it."""
    robot = RobotConfig()
    mpc = Mpc(robot, MpcConfig(time_budget_ms=1e9))
    flight = fly(mpc_controller(mpc), QUICK, PlantConfig(mocap_pivot_m=PIVOT_M), robot, True)
    pivot = flight.p + np.einsum(
        "nij,j->ni", np.array([quat_to_matrix(q) for q in flight.q]), PIVOT_M
    )
    start, end = QUICK.holds()[0]
    settled = (flight.t >= start + HOLD_SETTLE_S) & (flight.t < end)
    error = np.linalg.norm(pivot[settled] - flight.target_p[settled], axis=1)
    assert float(error.max()) < 0.005, float(error.max())


def _operation_follow(folder: Path, told_pivot_m: tuple[float, float, float] | None) -> Any:
    """operation_follow in lockstep on the default config; the plant's pivot at PIVOT_M (and
    the daemon told it) if told_pivot_m, else none."""
    config = loopback_config()
    plant = PlantConfig()
    if told_pivot_m is not None:
        robot = config.robot.model_copy(update={"mocap_pivot_m": told_pivot_m})
        config = config.model_copy(update={"robot": robot})
        plant = PlantConfig(mocap_pivot_m=told_pivot_m)
    follow = scenario("operation_follow")
    return lockstep.fly(config, follow, folder, follow.duration_s, plant=plant)


def test_a_pivot_the_daemon_is_told_flies_the_body_origin_as_without_one(tmp_path: Path) -> None:
    """[robot] mocap_pivot_m set to the plant's pivot: the daemon moves the streamed pose to the
    body origin, so the flight is the one without a pivot (Operation RMSE within NatNet's
    float32 positions); untold, the body origin sits off the target by the offset (measured
    30 and 80 mm RMSE in y and z for a pivot 3 cm to the side and 8 cm up)."""
    pivot_m = (0.0, 0.03, 0.08)
    plain = _operation_follow(tmp_path / "plain", None)
    told = _operation_follow(tmp_path / "told", pivot_m)
    assert told["modes"] == plain["modes"] == ["operation", "idle"]
    (plain_rmse,), (told_rmse,) = plain["rmse"], told["rmse"]
    np.testing.assert_allclose(told_rmse["position_m"], plain_rmse["position_m"], atol=1e-5)
    np.testing.assert_allclose(told_rmse["attitude_deg"], plain_rmse["attitude_deg"], atol=1e-3)
