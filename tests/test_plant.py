"""The MuJoCo plant: gravity, hover, tilt forces, actuator lags, options, and determinism."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from teleopd.config import PlantConfig, RobotConfig
from teleopd.control.airframe import Airframe
from teleopd.control.allocation import PdController
from teleopd.geometry import IDENTITY_Q, euler_to_quat, quat_to_matrix
from teleopd.sim.plant import BODY_HALF_HEIGHT_M, Plant

ROBOT = RobotConfig()
M, G, DT = 3.04, 9.798, 0.001
HOVER = M * G / 4.0
START = np.array([0.0, 0.0, 1.0])


def test_free_fall_accelerates_at_g() -> None:
    plant = Plant(ROBOT)
    plant.reset(START, IDENTITY_Q, thrust=np.zeros(4))
    plant.apply(np.zeros(4), np.zeros(4), 0.0)
    plant.advance(0.4)  # 0.78 m down: still above the floor
    s = plant.state()
    np.testing.assert_allclose(s.v, [0.0, 0.0, -0.4 * G], atol=1e-9)
    # Semi-implicit Euler lands within g dt t of the exact ½ g t².
    assert abs(s.p[2] - (1.0 - 0.5 * G * 0.4**2)) < G * DT * 0.4


@pytest.mark.parametrize("floor_z", [0.0, 0.4])
def test_a_falling_robot_comes_to_rest_on_the_floor(floor_z: float) -> None:
    """Rotors off from 1 m: the body box stops on the floor, its origin BODY_HALF_HEIGHT_M up."""
    plant = Plant(ROBOT, PlantConfig(floor_z_m=floor_z))
    plant.reset(START, IDENTITY_Q, thrust=np.zeros(4))
    plant.apply(np.zeros(4), np.zeros(4), 0.0)
    plant.advance(2.0)
    s = plant.state()
    assert abs(s.p[2] - (floor_z + BODY_HALF_HEIGHT_M)) < 2e-3
    assert np.linalg.norm(s.v) < 1e-2
    np.testing.assert_allclose(s.q, IDENTITY_Q, atol=1e-3)


def test_injected_actuator_faults_scale_thrust_and_reverse_servos() -> None:
    """rotor_thrust_scale multiplies each rotor's thrust; servo_sign -1 turns a servo the wrong
    way; break_actuators injects them mid-flight and (1, 1, 1, 1) twice undoes them."""
    scale, sign = (0.5, 1.0, 1.0, 1.0), (1, -1, 1, 1)
    servo = np.array([0.0, 0.3, 0.0, 0.0])
    plant = Plant(ROBOT, PlantConfig(rotor_thrust_scale=scale, servo_sign=sign))
    plant.reset(START, IDENTITY_Q, thrust=np.full(4, HOVER))  # commanded, as the faults' premise
    plant.apply(np.full(4, HOVER), servo, 0.0)
    plant.advance(2.0)  # 21 rotor and 23 servo time constants: settled
    s = plant.state()
    np.testing.assert_allclose(s.thrust, HOVER * np.array(scale), rtol=1e-6)
    np.testing.assert_allclose(s.servo, [0.0, -0.3, 0.0, 0.0], atol=1e-4)  # hinge compliance
    plant.break_actuators((1, 1, 1, 1), (1.0, 1.0, 1.0, 1.0))
    plant.advance(2.0)
    s = plant.state()
    np.testing.assert_allclose(s.thrust, np.full(4, HOVER), rtol=1e-6)
    np.testing.assert_allclose(s.servo, servo, atol=1e-4)


def test_hover_thrust_with_no_tilt_holds_altitude_open_loop() -> None:
    plant = Plant(ROBOT)
    plant.reset(START, IDENTITY_Q)
    plant.apply(np.full(4, HOVER), np.zeros(4), 0.0)
    plant.advance(1.0)
    s = plant.state()
    assert np.linalg.norm(s.p - START) < 1e-3
    np.testing.assert_allclose(s.thrust, np.full(4, HOVER), rtol=1e-12)
    np.testing.assert_allclose(s.q, IDENTITY_Q, atol=1e-9)


def test_opposite_tilts_push_sideways_as_the_airframe_predicts() -> None:
    # Rotor 1 (+x+y) tilted +a and rotor 3 (-x-y) tilted -a both push along (1, -1, 0)/√2.
    a = 0.4
    servo = np.array([a, 0.0, -a, 0.0])
    thrust = np.full(4, HOVER)
    plant = Plant(ROBOT)
    plant.reset(START, IDENTITY_Q, thrust=thrust, servo=servo)
    plant.apply(thrust, servo, 0.0)
    plant.advance(DT)
    measured = plant.state().v / DT
    by_hand = (
        np.array([math.sqrt(0.5), -math.sqrt(0.5), 0.0]) * 2 * HOVER * math.sin(a)
        + np.array([0.0, 0.0, HOVER * (2 + 2 * math.cos(a)) - M * G])
    ) / M
    force, _ = Airframe.from_config(ROBOT).wrench(thrust, servo)
    predicted = force / M - np.array([0.0, 0.0, G])
    np.testing.assert_allclose(predicted[:2], by_hand[:2], rtol=2e-3)  # arms are 0.03° off 45°
    np.testing.assert_allclose(measured, predicted, rtol=0.01, atol=0.01 * abs(predicted[0]))


def test_servo_is_first_order_with_its_time_constant() -> None:
    plant = Plant(ROBOT)
    plant.reset(START, IDENTITY_Q)
    plant.apply(np.full(4, HOVER), np.array([1.0, 0.0, 0.0, 0.0]), 0.0)
    tau = 0.0859
    plant.step_until(tau)
    assert plant.state().servo[0] == pytest.approx(1 - math.exp(-1), abs=0.01)
    plant.step_until(3 * tau)
    assert plant.state().servo[0] == pytest.approx(1 - math.exp(-3), abs=0.01)


def test_rotor_thrust_is_first_order_with_its_time_constant() -> None:
    plant = Plant(ROBOT)
    plant.reset(START, IDENTITY_Q)
    plant.apply(np.full(4, HOVER + 4.0), np.zeros(4), 0.0)
    plant.step_until(0.0942)
    np.testing.assert_allclose(plant.state().thrust, HOVER + 4.0 * (1 - math.exp(-1)), atol=0.02)


@pytest.mark.parametrize("error", [-0.2, 0.2])
def test_servo_time_constant_error_changes_the_lag(error: float) -> None:
    plant = Plant(ROBOT, PlantConfig(servo_time_constant_error_fraction=error))
    plant.reset(START, IDENTITY_Q)
    plant.apply(np.full(4, HOVER), np.array([1.0, 0.0, 0.0, 0.0]), 0.0)
    plant.step_until(0.0859 * (1 + error))
    assert plant.state().servo[0] == pytest.approx(1 - math.exp(-1), abs=0.01)


@pytest.mark.parametrize("error", [-0.2, 0.2])
def test_rotor_time_constant_error_changes_the_lag(error: float) -> None:
    plant = Plant(ROBOT, PlantConfig(rotor_time_constant_error_fraction=error))
    plant.reset(START, IDENTITY_Q)
    plant.apply(np.full(4, HOVER + 4.0), np.zeros(4), 0.0)
    plant.step_until(0.0942 * (1 + error))
    np.testing.assert_allclose(plant.state().thrust, HOVER + 4.0 * (1 - math.exp(-1)), atol=0.02)


def test_thrust_scale_multiplies_each_rotors_thrust() -> None:
    scale = (1.05, 0.95, 1.0, 1.02)
    plant = Plant(ROBOT, PlantConfig(rotor_thrust_scale=scale))
    # Starting hover: each rotor commanded so that its true thrust is a quarter of the weight.
    np.testing.assert_allclose(plant.state().thrust, HOVER, rtol=1e-12)
    plant.reset(START, IDENTITY_Q, thrust=np.full(4, HOVER))
    plant.apply(np.full(4, HOVER), np.zeros(4), 0.0)
    np.testing.assert_allclose(plant.state().thrust, HOVER * np.array(scale), rtol=1e-12)
    plant.advance(0.1)
    assert np.abs(plant.state().omega).max() > 0.01  # unequal rotors turn it


def test_equal_thrust_scales_lift_without_turning() -> None:
    plant = Plant(ROBOT, PlantConfig(rotor_thrust_scale=(1.05, 1.05, 1.05, 1.05)))
    plant.reset(START, IDENTITY_Q, thrust=np.full(4, HOVER))
    plant.apply(np.full(4, HOVER), np.zeros(4), 0.0)
    plant.advance(0.1)
    assert plant.state().v[2] == pytest.approx(0.1 * 0.05 * G, rel=1e-3)
    assert np.abs(plant.state().omega).max() < 1e-9


def test_command_latency_delays_the_actuators() -> None:
    plant = Plant(ROBOT, PlantConfig(command_latency_s=0.02))
    plant.reset(START, IDENTITY_Q)
    plant.apply(np.full(4, HOVER), np.full(4, 0.5), 0.0)
    plant.step_until(0.02)
    assert np.abs(plant.state().servo).max() < 1e-12
    plant.step_until(0.02 + 0.0859)
    np.testing.assert_allclose(plant.state().servo, 0.5 * (1 - math.exp(-1)), atol=0.01)


def test_wind_accelerates_the_hovering_robot() -> None:
    plant = Plant(ROBOT, PlantConfig(wind_force_n=(1.5, 0.0, 0.0)))
    plant.reset(START, IDENTITY_Q)
    plant.advance(0.5)
    np.testing.assert_allclose(plant.state().v, [0.5 * 1.5 / M, 0.0, 0.0], rtol=1e-3, atol=1e-9)


def test_mass_error_makes_nominal_hover_thrust_sink() -> None:
    plant = Plant(ROBOT, PlantConfig(mass_error_fraction=0.1))
    assert plant.true_mass == pytest.approx(1.1 * M, rel=1e-12)
    plant.reset(START, IDENTITY_Q, thrust=np.full(4, HOVER))
    plant.apply(np.full(4, HOVER), np.zeros(4), 0.0)
    plant.advance(0.5)
    expected = 0.5 * (M * G - 1.1 * M * G) / (1.1 * M)
    assert plant.state().v[2] == pytest.approx(expected, rel=1e-6)


def test_cog_offset_pitches_the_robot_nose_down() -> None:
    # CoG 1 cm ahead of the hubs' centre: weight pitches it about +y at m g c / J_yy.
    plant = Plant(ROBOT, PlantConfig(cog_offset_m=(0.01, 0.0, 0.0)))
    plant.reset(START, IDENTITY_Q)
    plant.advance(0.01)
    rate = plant.state().omega
    assert rate[1] / 0.01 == pytest.approx(M * G * 0.01 / 0.0621, rel=0.01)


def test_inertia_error_scales_the_angular_response() -> None:
    torque_servo = np.full(4, 0.1)  # all tangential forces turn the same way: a pure yaw torque
    rates = []
    for error in (0.0, 0.2):
        plant = Plant(ROBOT, PlantConfig(inertia_error_fraction=(error, error, error)))
        plant.reset(START, IDENTITY_Q, servo=torque_servo)
        plant.apply(np.full(4, HOVER), torque_servo, 0.0)
        plant.advance(0.01)
        rates.append(plant.state().omega[2])
    assert rates[0] / rates[1] == pytest.approx(1.2, rel=1e-3)


def test_mocap_noise_has_the_configured_spread() -> None:
    plant = Plant(ROBOT, PlantConfig(mocap_position_noise_m=0.001), seed=5)
    plant.reset(START, IDENTITY_Q)
    samples = np.array([plant.mocap_pose(0.0)[0] for _ in range(4000)])
    np.testing.assert_allclose(samples.std(axis=0), 0.001, rtol=0.05)
    np.testing.assert_allclose(samples.mean(axis=0), START, atol=1e-4)


def test_state_vector_has_the_mpc_layout() -> None:
    plant = Plant(ROBOT)
    q = euler_to_quat(0.1, 0.2, 0.3)
    plant.reset(START, q, servo=np.array([0.1, 0.2, 0.3, 0.4]))
    x = plant.state().vector()
    assert x.shape == (17,)
    np.testing.assert_allclose(x[:3], START)
    np.testing.assert_allclose(x[6:10], q)
    np.testing.assert_allclose(x[13:], [0.1, 0.2, 0.3, 0.4])
    _, q_seen = plant.mocap_pose(0.0)
    np.testing.assert_allclose(quat_to_matrix(q_seen), quat_to_matrix(q), atol=1e-12)


def test_non_finite_commands_are_refused() -> None:
    with pytest.raises(ValueError):
        Plant(ROBOT).apply(np.array([1.0, math.nan, 1.0, 1.0]), np.zeros(4), 0.0)


def _noisy_flight(seed: int) -> np.ndarray:
    """Fly 1 s of PD on noisy mocap in gusts; the stacked true state vectors."""
    options = PlantConfig(
        gust_amplitude_n=1.0,
        mocap_position_noise_m=0.001,
        mocap_attitude_noise_rad=0.005,
        imu_rate_noise_rad_s=0.01,
        command_latency_s=0.004,
    )
    plant, pd = Plant(ROBOT, options, seed=seed), PdController(ROBOT)
    plant.reset(START, IDENTITY_Q)
    states = []
    for tick in range(100):
        now = tick / 100.0
        p, q = plant.mocap_pose(now)
        _, omega = plant.imu()
        out = pd.command(p, plant.state().v, q, omega, START, IDENTITY_Q)
        plant.apply(out.thrust, out.servo, now)
        states.append(plant.state().vector())
    return np.array(states)


def test_same_world_and_seed_give_identical_trajectories() -> None:
    first, again, other = _noisy_flight(7), _noisy_flight(7), _noisy_flight(8)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)


def test_a_cog_shifted_mid_flight_acts_as_one_set_from_the_start() -> None:
    """shift_cog((0.01, 0, 0)) on a sound plant, then the same open-loop hover as a plant built
    with that cog_offset_m: the same tumble (it differs only in the rotors' tiny inertia)."""
    built = Plant(ROBOT, PlantConfig(cog_offset_m=(0.01, 0.0, 0.0)))
    shifted = Plant(ROBOT)
    shifted.shift_cog((0.01, 0.0, 0.0))
    for plant in (built, shifted):
        plant.reset(START, IDENTITY_Q)
        plant.apply(np.full(4, HOVER), np.zeros(4), 0.0)
        plant.advance(0.5)
    tumbled = built.state()
    assert float(np.linalg.norm(tumbled.omega)) > 0.5  # the offset does tip it
    np.testing.assert_allclose(shifted.state().omega, tumbled.omega, rtol=1e-3, atol=1e-9)
    np.testing.assert_allclose(shifted.state().p, tumbled.p, atol=1e-5)


def _step_by_step(plant: Plant, t: float) -> None:
    """The plain form of Plant.step_until: one MuJoCo step at a time, each delivering the
    commands due at its start and setting wind plus gust."""
    o, data = plant.options, plant.data
    half = 0.5 * plant.model.opt.timestep
    while data.time < t - half:
        while plant._pending and plant._pending[0][0] <= data.time + half:
            _, thrust, servo = plant._pending.popleft()
            plant._actuate(thrust, servo)
        gust = o.gust_amplitude_n * np.sin(plant._gust_omega * data.time + plant._gust_phase)
        plant._force[:] = plant._wind + gust
        mujoco.mj_step(plant.model, data)


@pytest.mark.parametrize("gust_n", [0.0, 0.5])
def test_stepping_between_commands_in_one_call_is_the_step_by_step_flight(gust_n: float) -> None:
    options = PlantConfig(
        wind_force_n=(0.7, -0.4, 0.0), gust_amplitude_n=gust_n, command_latency_s=0.0137
    )
    batched, plain = Plant(ROBOT, options, seed=3), Plant(ROBOT, options, seed=3)
    rng = np.random.default_rng(0)
    t = 0.0
    for _ in range(60):  # commands at irregular times, read at other irregular times
        thrust = HOVER * (1.0 + 0.1 * rng.standard_normal(4))
        servo = 0.2 * rng.standard_normal(4)
        for plant in (batched, plain):
            plant.apply(thrust, servo, t)
        for _ in range(int(rng.integers(1, 4))):
            t += float(rng.uniform(0.0004, 0.0123))
            batched.step_until(t)
            _step_by_step(plain, t)
            assert batched.data.time == plain.data.time
    np.testing.assert_array_equal(batched.data.qpos, plain.data.qpos)
    np.testing.assert_array_equal(batched.data.qvel, plain.data.qvel)
    np.testing.assert_array_equal(batched.data.act, plain.data.act)
