"""Static allocation and the PD fallback: wrench round trips, limits, and closed-loop flight."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleopd.config import PlantConfig, RobotConfig
from teleopd.control.airframe import Airframe
from teleopd.control.allocation import (
    Allocator,
    PdController,
    attitude_error,
    least_offset,
    wrench_matrix,
    yaw_only,
)
from teleopd.estimation import Estimator
from teleopd.geometry import (
    IDENTITY_Q,
    euler_to_quat,
    quat_error_angle,
    quat_from_axis_angle,
    quat_mul,
    quat_to_euler,
    quat_to_matrix,
)
from teleopd.sim.plant import Plant

ROBOT = RobotConfig()
AIRFRAME = Airframe.from_config(ROBOT)
MG = 3.04 * 9.798


def test_matrix_maps_split_forces_to_the_airframe_wrench() -> None:
    rng = np.random.default_rng(1)
    matrix = wrench_matrix(AIRFRAME)
    assert matrix.shape == (6, 8)
    for _ in range(20):
        thrust, servo = rng.uniform(0.0, 30.0, 4), rng.uniform(-math.pi, math.pi, 4)
        force, torque = AIRFRAME.wrench(thrust, servo)
        split = np.concatenate((thrust * np.sin(servo), thrust * np.cos(servo)))
        np.testing.assert_allclose(matrix @ split, np.concatenate((force, torque)), atol=1e-12)


def test_feasible_wrenches_round_trip_through_the_airframe() -> None:
    """And a thrust floor below every rotor's thrust changes nothing, to the bit."""
    rng = np.random.default_rng(2)
    allocator = Allocator(AIRFRAME)
    for _ in range(200):
        wanted = AIRFRAME.wrench(rng.uniform(6.0, 14.0, 4), rng.uniform(-1.5, 1.5, 4))
        out = allocator.allocate(*wanted)
        assert out.valid and not out.saturated
        got = AIRFRAME.wrench(out.thrust, out.servo)
        np.testing.assert_allclose(np.concatenate(got), np.concatenate(wanted), atol=1e-9)
        floored = allocator.allocate(*wanted, thrust_floor_n=float(out.thrust.min()) - 1e-9)
        np.testing.assert_array_equal(floored.thrust, out.thrust)
        np.testing.assert_array_equal(floored.servo, out.servo)
        assert floored.lifted == (False,) * 4


def test_hover_is_a_quarter_of_the_weight_each_with_no_tilt() -> None:
    out = Allocator(AIRFRAME).allocate(np.array([0.0, 0.0, MG]), np.zeros(3))
    np.testing.assert_allclose(out.thrust, np.full(4, MG / 4.0), rtol=1e-12)
    np.testing.assert_allclose(out.servo, np.zeros(4), atol=1e-12)


def test_holding_weight_sideways_tilts_all_rotors_ninety_degrees() -> None:
    # A square robot (arms at 45°, hubs in the body plane, negligible drag): at 90° pitch the
    # body must push mg along -x, and the tangential axes are (±1, ±1, 0)/√2, so each rotor
    # gives mg/(4 cos 45°) tilted by ±90°.
    square = RobotConfig(
        rotor_positions_m=((0.2, 0.2, 0.0), (-0.2, 0.2, 0.0), (-0.2, -0.2, 0.0), (0.2, -0.2, 0.0)),
        drag_thrust_ratio_m=1e-12,
    )
    out = Allocator(Airframe.from_config(square)).allocate(np.array([-MG, 0.0, 0.0]), np.zeros(3))
    np.testing.assert_allclose(out.thrust, np.full(4, MG / 4.0 * math.sqrt(2.0)), rtol=1e-9)
    np.testing.assert_allclose(np.abs(out.servo), np.full(4, math.pi / 2), atol=1e-9)


@pytest.mark.parametrize(
    ("force", "torque"),
    [
        ((1e9, -1e9, 1e9), (1e6, 1e6, -1e6)),
        ((0.0, 0.0, -1e4), (0.0, 0.0, 0.0)),
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        ((0.0, 0.0, 1e-300), (1e-300, 0.0, 0.0)),
    ],
)
def test_absurd_wrenches_are_clipped_into_the_limits(
    force: tuple[float, ...], torque: tuple[float, ...]
) -> None:
    out = Allocator(AIRFRAME).allocate(np.array(force), np.array(torque))
    assert out.valid and out.saturated
    assert np.all((out.thrust >= 0.5) & (out.thrust <= 30.0))
    assert np.all((out.servo >= -math.pi) & (out.servo <= math.pi))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_wrench_gives_a_flagged_level_hover(bad: float) -> None:
    out = Allocator(AIRFRAME).allocate(np.array([0.0, bad, MG]), np.zeros(3))
    assert not out.valid
    np.testing.assert_allclose(out.thrust, np.full(4, MG / 4.0))
    np.testing.assert_array_equal(out.servo, np.zeros(4))


def test_lead_adds_time_constant_times_rate_of_the_setpoints() -> None:
    allocator = Allocator(AIRFRAME)
    force, torque = np.array([2.0, -1.0, 28.0]), np.array([0.1, -0.2, 0.05])
    force_rate = np.array([5.0, 3.0, -2.0])
    base = allocator.allocate(force, torque)
    eps = 1e-6
    ahead = allocator.allocate(force + eps * force_rate, torque)
    led = allocator.allocate(force, torque, force_rate)
    np.testing.assert_allclose(
        led.thrust, base.thrust + 0.0942 * (ahead.thrust - base.thrust) / eps, atol=1e-6
    )
    np.testing.assert_allclose(
        led.servo, base.servo + 0.0859 * (ahead.servo - base.servo) / eps, atol=1e-6
    )


def test_float_allocation_equals_numpys_vector_form() -> None:
    # allocate works on Python floats past the pseudo-inverse; numpy's formulas, to the bit.
    allocator, af = Allocator(AIRFRAME), AIRFRAME
    pinv = np.linalg.pinv(wrench_matrix(AIRFRAME))
    rng = np.random.default_rng(15)
    saturated = 0
    for _ in range(300):
        force = rng.normal(scale=(5.0, 5.0, 15.0)) + np.array([0.0, 0.0, MG])
        torque = rng.normal(size=3)
        rate = rng.normal(scale=20.0, size=3) if rng.uniform() < 0.7 else None
        forces = pinv @ np.concatenate((force, torque))
        thrust = np.hypot(forces[:4], forces[4:])
        servo = np.arctan2(forces[:4], forces[4:])
        if rate is not None:
            d_forces = pinv[:, :3] @ rate
            norm = np.maximum(thrust, 1e-6)
            lead = forces[:4] * d_forces[:4] + forces[4:] * d_forces[4:]
            turn = forces[4:] * d_forces[:4] - forces[:4] * d_forces[4:]
            thrust = thrust + af.rotor_tau * lead / norm
            servo = servo + af.servo_tau * turn / norm**2
        clipped = np.clip(thrust, af.thrust_min, af.thrust_max)
        clipped_servo = np.clip(servo, af.servo_min, af.servo_max)
        out = allocator.allocate(force, torque, rate)
        np.testing.assert_array_equal(out.thrust, clipped)
        np.testing.assert_array_equal(out.servo, clipped_servo)
        hit = bool(np.any(clipped != thrust) or np.any(clipped_servo != servo))
        assert out.valid and out.saturated == hit
        saturated += hit
    assert 0 < saturated < 300  # both branches seen


def test_attitude_error_is_the_body_rotation_to_the_target_the_short_way() -> None:
    q = quat_from_axis_angle((0.0, 0.0, 1.0), 0.5)
    target = quat_from_axis_angle((0.0, 0.0, 1.0), 0.5 + 0.3)
    np.testing.assert_allclose(attitude_error(q, target), [0.0, 0.0, 0.3], atol=1e-12)
    np.testing.assert_allclose(attitude_error(q, -target), [0.0, 0.0, 0.3], atol=1e-12)
    far = quat_from_axis_angle((1.0, 0.0, 0.0), 1.9 * math.pi)  # = -0.1π about x
    np.testing.assert_allclose(attitude_error(IDENTITY_Q, far), [-0.1 * math.pi, 0, 0], atol=1e-12)


def test_level_hover_keeps_only_the_heading() -> None:
    np.testing.assert_allclose(quat_to_euler(yaw_only(euler_to_quat(0.3, -0.4, 1.2))), [0, 0, 1.2])


def test_pd_at_its_target_hovers_and_flags_non_finite_state() -> None:
    pd = PdController(ROBOT)
    p, zero = np.array([1.0, 2.0, 1.0]), np.zeros(3)
    out = pd.command(p, zero, IDENTITY_Q, zero, p, IDENTITY_Q)
    assert out.valid
    np.testing.assert_allclose(out.thrust, np.full(4, MG / 4.0), rtol=1e-12)
    np.testing.assert_allclose(out.servo, np.zeros(4), atol=1e-12)
    bad = pd.command(np.array([math.nan, 0.0, 1.0]), zero, IDENTITY_Q, zero, p, IDENTITY_Q)
    assert not bad.valid and np.all(np.isfinite(bad.thrust)) and np.all(np.isfinite(bad.servo))


def _fly(
    target_q: np.ndarray, seconds: float, options: PlantConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Fly PD on the estimate (mocap 240 Hz, ticks 100 Hz); position (m), attitude (°) errors."""
    plant, pd, estimator = Plant(ROBOT, options, seed=3), PdController(ROBOT), Estimator()
    target_p = np.array([0.0, 0.0, 1.0])
    plant.reset(target_p, IDENTITY_Q)
    position_error, attitude_error_deg = [], []
    sample = 0
    for tick in range(int(seconds * 100)):
        now = tick / 100.0
        while sample / 240.0 <= now:
            p, q = plant.mocap_pose(sample / 240.0)
            estimator.on_mocap(plant.time, p, q)
            sample += 1
        plant.step_until(now)
        s = estimator.predict(now)
        out = pd.command(s.p, s.v, s.q, s.omega, target_p, target_q)
        plant.apply(out.thrust, out.servo, now)
        truth = plant.state()
        position_error.append(float(np.linalg.norm(truth.p - target_p)))
        attitude_error_deg.append(math.degrees(quat_error_angle(truth.q, target_q)))
    return np.array(position_error), np.array(attitude_error_deg)


# A light draft: its static deflection is F / (m kp) = 0.2 / (3.04 · 4) = 1.6 cm at most.
DISTURBED = PlantConfig(
    gust_amplitude_n=0.2,
    gust_frequency_hz=0.5,
    mocap_position_noise_m=0.0005,
    mocap_attitude_noise_rad=0.003,
    command_latency_s=0.005,
)


def test_pd_hovers_within_two_centimetres_for_five_seconds() -> None:
    position_error, attitude_error_deg = _fly(IDENTITY_Q, 5.0, DISTURBED)
    assert position_error.max() < 0.02
    assert attitude_error_deg.max() < 2.0


def test_pd_turns_to_and_holds_ninety_degrees_pitch() -> None:
    pitched = euler_to_quat(0.0, math.pi / 2, 0.0)
    position_error, attitude_error_deg = _fly(pitched, 5.0, DISTURBED)
    settled = slice(200, None)  # after 2 s
    assert attitude_error_deg[settled].max() < 5.0
    assert position_error.max() < 0.1
    assert position_error[settled].max() < 0.03


PITCH_90 = quat_from_axis_angle((0.0, 1.0, 0.0), 0.5 * math.pi)


def _valve_twist(allocator: Allocator, floor_n: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The hold allocation (thrusts, servos) of the paper's valve: pitched 90° and twisted
    about body z from 0 to 60° in steps of 1°, weight only; with a floor, exact throughout."""
    allocations = []
    for degrees in range(61):
        q = quat_mul(PITCH_90, quat_from_axis_angle((0.0, 0.0, 1.0), math.radians(degrees)))
        force = quat_to_matrix(q).T @ np.array([0.0, 0.0, MG])
        out = allocator.allocate(force, np.zeros(3), thrust_floor_n=floor_n)
        if floor_n > 0.0:  # least squares asks for less than thrust_min at 45°: saturated
            assert out.valid and not out.saturated
            got = np.concatenate(AIRFRAME.wrench(out.thrust, out.servo))
            np.testing.assert_allclose(got, np.r_[force, np.zeros(3)], atol=1e-9)  # exact
        allocations.append((out.thrust, out.servo))
    return allocations


def test_a_thrust_floor_turns_the_valves_low_rotors_through_upright_instead_of_flipping() -> None:
    """Least squares drives two rotors through zero thrust as the valve twists past 45° and
    flips their servos by half a turn between two degrees of twist; with a 3 N floor the same
    exact wrench keeps every rotor above 1.5 N and spreads that half turn, through upright,
    over more than ten degrees of twist (no servo moves 18° per degree)."""
    allocator = Allocator(AIRFRAME)

    def thrusts_and_turns(floor_n: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        twist = _valve_twist(allocator, floor_n)
        servos = np.array([servo for _, servo in twist])
        turns = np.degrees(np.abs(np.diff(servos, axis=0)))
        return np.array([thrust for thrust, _ in twist]), turns, servos

    thrusts, turns, _ = thrusts_and_turns(0.0)
    assert thrusts.min() < 1.0 and turns.max() > 90.0
    thrusts, turns, servos = thrusts_and_turns(3.0)
    assert thrusts.min() > 1.5 and turns.max() < 18.0
    assert np.degrees(np.abs(servos[:, [1, 3]]).min(axis=0)).max() < 5.0  # through servo 0


def test_the_least_offset_meets_each_need_with_the_shortest_step() -> None:
    rows = np.array([[1.0, 0.0], [0.0, 1.0]])
    np.testing.assert_allclose(least_offset(rows[:1], np.array([2.0])), [2.0, 0.0])
    np.testing.assert_allclose(least_offset(rows, np.array([2.0, 1.0])), [2.0, 1.0])
    # One constraint met by the other's shortest step: that step alone.
    np.testing.assert_allclose(least_offset(rows, np.array([2.0, -1.0])), [2.0, 0.0])
    # Opposite rows cannot both be met: the least-squares compromise.
    opposite = np.array([[1.0, 0.0], [-1.0, 0.0]])
    np.testing.assert_allclose(least_offset(opposite, np.array([1.0, 1.0])), [0.0, 0.0], atol=1e-12)
