"""The Pilot: link faults reach the mode machine, and the IMU-only level hover stays bounded."""

from __future__ import annotations

from unittest.mock import MagicMock

import numpy as np
import pytest

from protocol.mavlink import (
    MAV_AUTOPILOT_PX4,
    MAV_TYPE_QUADROTOR,
    ImuDecoder,
    ImuSample,
    MavlinkCodec,
)
from protocol.telemetry import BLIND_LEVEL_HOVER, FC_HEARTBEAT_LOST
from teleopd.config import Config, MavlinkConfig, RobotConfig, TelemetryConfig
from teleopd.control.allocation import yaw_only
from teleopd.core import EngageRefused, PoseSample, TickResult
from teleopd.geometry import euler_to_quat, quat_to_matrix
from teleopd.gestures import flexion_showing
from teleopd.pilot import ActuatorSetpoint, Pilot, PoseSetpoint

CONFIG = Config()
POSE_PROFILE = Config(mavlink=MavlinkConfig(profile="pose"))
ROBOT = CONFIG.robot
WEIGHT = ROBOT.mass_kg * ROBOT.gravity_m_s2
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])
ZERO = np.zeros(3)


def mode_tick(pilot: Pilot, t: float, gesture: str | None) -> TickResult:
    """Robot hovering at (0, 0, 1), the hand 2 m behind it, level, showing gesture; one tick."""
    pilot.on_mocap(
        t,
        {
            "robot": PoseSample(np.array([0.0, 0.0, 1.0]), LEVEL, True, t),
            "hand": PoseSample(np.array([-2.0, 0.0, 1.3]), LEVEL, True, t),
            "shoulder": PoseSample(np.array([-2.3, 0.0, 1.4]), LEVEL, True, t),
        },
    )
    pilot.on_glove(t, flexion_showing(gesture, pilot.config.glove))
    return pilot.mode_tick(t)


def test_fc_heartbeat_lost_reaches_the_core_and_setpoints_go_on() -> None:
    """The links' fc_heartbeat_lost: the Operation hold is refused for it, telemetry lists the
    fault once, and the control tick still sends the hold (the FC gets it when it is back)."""
    pilot = Pilot(POSE_PROFILE)
    pilot.set_link_faults(0.0, {FC_HEARTBEAT_LOST})
    results = [mode_tick(pilot, 0.02 * k, "operation") for k in range(160)]
    refused = [e for r in results for e in r.events if isinstance(e, EngageRefused)]
    assert [(e.t, e.mode, e.reason) for e in refused] == [(3.0, "operation", FC_HEARTBEAT_LOST)]
    assert pilot.core.mode == "idle"
    assert pilot.status(3.2, {}).faults.count(FC_HEARTBEAT_LOST) == 1
    setpoint = pilot.control_tick(3.2)
    assert isinstance(setpoint, PoseSetpoint)
    np.testing.assert_array_equal(setpoint.p, [0.0, 0.0, 1.0])


@pytest.mark.parametrize(
    ("omega", "pitch", "absurd"),
    [
        ((0.0, 0.0, 0.0), 0.0, False),
        ((2.0, -1.0, 0.5), 0.0, False),
        ((2.0, -1.0, 0.5), 0.6, False),
        ((10.0, 10.0, 10.0), 0.0, True),  # the PD alone: 47.8 N, 1.6 x the weight
        ((69.0, -69.0, 69.0), 0.0, True),  # 77.0 N
        ((69.0, -69.0, 69.0), 0.6, True),  # 120 N: every rotor at full thrust
        ((0.0, 0.0, -69.8), 0.6, True),  # 61.0 N
        ((69.8, 69.8, 0.0), 0.0, True),  # 47.2 N
    ],
)
def test_blind_level_hover_stays_near_hover_thrust(
    omega: tuple[float, float, float], pitch: float, absurd: bool
) -> None:
    """IMU only, with body rates up to the decoder's limit: the total thrust stays within 0.5 to
    1.5 times the weight and every actuator within its limits, where the PD alone would command
    far more (or less)."""
    pilot = Pilot(CONFIG)
    q = euler_to_quat(0.0, pitch, 0.3)
    pilot.on_imu(ImuSample(0.0, q, np.array(omega)))
    setpoint = pilot.control_tick(0.01)
    assert isinstance(setpoint, ActuatorSetpoint) and setpoint.fault == BLIND_LEVEL_HOVER
    total = float(np.sum(setpoint.thrust))
    assert 0.5 * WEIGHT - 1e-9 <= total <= 1.5 * WEIGHT + 1e-9
    assert np.all((setpoint.thrust >= ROBOT.thrust_min_n) & (setpoint.thrust <= ROBOT.thrust_max_n))
    assert np.all((setpoint.servo >= ROBOT.servo_min_rad) & (setpoint.servo <= ROBOT.servo_max_rad))
    raw = pilot.fallback.command(ZERO, ZERO, q, np.array(omega), ZERO, yaw_only(q))
    raw_total = float(np.sum(raw.thrust))
    assert (not 0.5 * WEIGHT <= raw_total <= 1.5 * WEIGHT) is absurd
    if not absurd:  # within the band the command is the PD's own
        np.testing.assert_array_equal(setpoint.thrust, raw.thrust)


@pytest.mark.parametrize(
    ("rates", "accepted"),
    [((69.0, 0.0, 0.0), True), ((70.5, 0.0, 0.0), False), ((0.0, 0.0, -1e6), False),
     ((3e38, 3e38, 3e38), False)],
)  # fmt: skip
def test_implausible_body_rates_never_reach_the_blind_hover(
    rates: tuple[float, float, float], accepted: bool
) -> None:
    """An ATTITUDE_QUATERNION with a body rate above 70 rad/s is rejected at the decoder
    (counted as implausible_rate), so no blind level hover is flown on it."""
    fc = MavlinkCodec(1, 1, mav_type=MAV_TYPE_QUADROTOR, autopilot=MAV_AUTOPILOT_PX4)
    codec, decoder, pilot = MavlinkCodec(1, 191), ImuDecoder(), Pilot(CONFIG)
    for message in codec.receive(fc.attitude_quaternion(LEVEL, rates, 1.0), 1.0):
        sample = decoder.decode(message, 1.0)
        if sample is not None:
            pilot.on_imu(sample)
    assert dict(decoder.rejections) == ({} if accepted else {"implausible_rate": 1})
    setpoint = pilot.control_tick(1.01)
    assert (setpoint is not None) is accepted


def test_status_carries_the_operator_poses_and_the_commanded_actuators() -> None:
    """The optional telemetry keys for the 3D view: the last hand and shoulder poses fed, and
    the thrusts and servo angles of the last actuator setpoint (unknown before one)."""
    pilot = Pilot(CONFIG)
    mode_tick(pilot, 0.0, None)
    before = pilot.status(0.0, {})
    assert (before.hand_p, before.shoulder_p) == ((-2.0, 0.0, 1.3), (-2.3, 0.0, 1.4))
    assert (before.hand_q, before.shoulder_q) == ((1.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    assert (before.thrust_n, before.servo_rad) == (None, None)
    setpoint = pilot.control_tick(0.01)
    assert isinstance(setpoint, ActuatorSetpoint)
    after = pilot.status(0.01, {})
    assert after.thrust_n == tuple(setpoint.thrust.tolist())
    assert after.servo_rad == tuple(setpoint.servo.tolist())


def test_status_carries_the_robots_identity_from_its_config() -> None:
    named = Config(
        mavlink=MavlinkConfig(system_id=42, profile="pose"),
        telemetry=TelemetryConfig(robot_name="valve-bot"),
    )
    status = Pilot(named).status(0.0, {})
    assert (status.system_id, status.robot_name) == (42, "valve-bot")
    unnamed = Pilot(Config(mavlink=MavlinkConfig(system_id=7, profile="pose"))).status(0.0, {})
    assert (unnamed.system_id, unnamed.robot_name) == (7, "robot 7")


def test_the_robots_pose_is_moved_from_its_mocap_pivot_to_the_body_origin() -> None:
    """[robot] mocap_pivot_m: Motive streams the pivot, the core and the estimator get the body
    origin (the pivot's position less the offset turned into the world), the journal the pivot;
    the other bodies are untouched."""
    pivot_m = np.array([0.04, -0.02, 0.08])
    told = Config(robot=RobotConfig(mocap_pivot_m=tuple(pivot_m)))
    origin = np.array([1.0, 2.0, 1.5])
    q = euler_to_quat(0.3, -0.2, 1.2)
    streamed = origin + quat_to_matrix(q) @ pivot_m
    for config, expected in ((told, origin), (CONFIG, streamed)):
        journal = MagicMock()
        pilot = Pilot(config, journal=journal)
        for k in range(20):
            t = 0.01 * k
            hand = PoseSample(np.array([-2.0, 0.0, 1.3]), LEVEL, True, t)
            pilot.on_mocap(t, {"robot": PoseSample(streamed, q, True, t), "hand": hand})
        robot = pilot.core.last_pose("robot")
        assert robot is not None
        np.testing.assert_allclose(robot.p, expected, atol=1e-12)
        np.testing.assert_allclose(robot.q, q, atol=0.0)
        np.testing.assert_allclose(pilot.estimator.predict(0.19).p, expected, atol=1e-6)
        hand_seen = pilot.core.last_pose("hand")
        assert hand_seen is not None
        np.testing.assert_allclose(hand_seen.p, [-2.0, 0.0, 1.3], atol=0.0)
        np.testing.assert_allclose(journal.mocap.call_args.args[1]["robot"].p, streamed, atol=0.0)
