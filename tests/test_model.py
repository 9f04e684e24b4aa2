"""The robot model against hand-worked motions, finite differences and closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from teleopd.config import RobotConfig
from teleopd.control.allocation import wrench_matrix
from teleopd.control.model import (
    ERROR_DIM,
    INPUT_DIM,
    STATE_DIM,
    RobotModel,
    attitude_error,
    discretize,
    expm,
)
from teleopd.geometry import quat_conj, quat_from_axis_angle, quat_mul, quat_to_matrix

ROBOT = RobotConfig()
MODEL = RobotModel(ROBOT)
HOVER_THRUST = 3.04 * 9.798 / 4.0


def random_point(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A generic state (any attitude, spinning, servos anywhere in ±π) and input."""
    q = rng.normal(size=4)
    x = MODEL.hover_state(rng.normal(size=3), q / np.linalg.norm(q))
    x[3:6] = rng.normal(size=3)
    x[10:13] = rng.normal(scale=2.0, size=3)
    x[13:17] = rng.uniform(-math.pi, math.pi, 4)
    u = np.concatenate((rng.uniform(0.5, 30.0, 4), rng.uniform(-math.pi, math.pi, 4)))
    return x, u


def test_hover_input_balances_gravity_exactly() -> None:
    x = MODEL.hover_state(np.array([1.0, 2.0, 3.0]))
    u = MODEL.hover_input()
    assert np.allclose(u, [HOVER_THRUST] * 4 + [0.0] * 4)
    assert np.allclose(MODEL.dynamics(x, u), 0.0, atol=1e-12)


def test_wrench_matches_the_airframe() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        thrust, servo = rng.uniform(0.0, 30.0, 4), rng.uniform(-math.pi, math.pi, 4)
        force, torque = MODEL.airframe.wrench(thrust, servo)
        assert np.allclose(MODEL.wrench(thrust, servo), np.concatenate((force, torque)))


def test_wrench_agrees_with_the_fallback_allocation_matrix() -> None:
    # The MPC model and the static allocation must agree on what the actuators do.
    rng = np.random.default_rng(8)
    thrust, servo = rng.uniform(0.0, 30.0, 4), rng.uniform(-math.pi, math.pi, 4)
    forces = np.concatenate((thrust * np.sin(servo), thrust * np.cos(servo)))
    assert np.allclose(MODEL.wrench(thrust, servo), wrench_matrix(MODEL.airframe) @ forces)


def test_rotor_one_tilted_a_quarter_turn_pushes_along_its_tangent() -> None:
    # Rotor 1 sits at (0.1948, 0.1950): its radial axis e = (0.1948, 0.1950, 0) / |.|, its
    # tangent e x z = (e_y, -e_x, 0); 10 N at +90° pushes the body 10 N along that tangent.
    norm = math.hypot(0.1948, 0.1950)
    tangent = np.array([0.1950, -0.1948, 0.0]) / norm
    wrench = MODEL.wrench(np.array([10.0, 0.0, 0.0, 0.0]), np.array([0.5 * math.pi, 0, 0, 0]))
    assert np.allclose(wrench[:3], 10.0 * tangent)


def numpy_rates(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """x-dot written with numpy's vector operations, independently of RobotModel.rates."""
    q, w, a = x[6:10], x[10:13], x[13:17]
    wrench = MODEL.wrench(u[:4], a)
    inertia = MODEL.inertia
    accel = quat_to_matrix(q) @ wrench[:3] / MODEL.mass - np.array([0.0, 0.0, 9.798])
    q_rate = 0.5 * quat_mul(q, np.concatenate(([0.0], w)))
    w_rate = (wrench[3:] - np.cross(w, inertia * w)) / inertia
    return np.concatenate((x[3:6], accel, q_rate, w_rate, (u[4:] - a) / 0.0859))


def test_float_dynamics_equal_numpys_vector_form_at_random_states() -> None:
    # rates runs on Python floats for numpy arrays; it must be the same function.
    rng = np.random.default_rng(13)
    for _ in range(200):
        x, u = random_point(rng)
        assert np.allclose(MODEL.dynamics(x, u), numpy_rates(x, u), rtol=1e-13, atol=1e-13)


def numpy_step(x: np.ndarray, u: np.ndarray, dt: float, d: np.ndarray) -> np.ndarray:
    """RK4 as numpy vector operations: the plain form RobotModel.step computes on floats."""

    def rate(x: np.ndarray) -> np.ndarray:
        xdot = MODEL.dynamics(x, u)
        xdot[3:6] += d[:3]
        xdot[10:13] += d[3:]
        return xdot

    k1 = rate(x)
    k2 = rate(x + 0.5 * dt * k1)
    k3 = rate(x + 0.5 * dt * k2)
    k4 = rate(x + dt * k3)
    out = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    out[6:10] /= np.linalg.norm(out[6:10])
    return out


def test_the_float_rk4_step_is_the_numpy_forms_to_the_bit() -> None:
    # A lockstep flight's prediction steps must not change with the form (docs replay them).
    rng = np.random.default_rng(17)
    for _ in range(200):
        x, u = random_point(rng)
        d = rng.normal(0.0, 1.0, 6)
        dt = float(rng.uniform(1e-3, 0.02))
        assert np.array_equal(MODEL.step(x, u, dt, d), numpy_step(x, u, dt, d))
        assert np.array_equal(MODEL.step(x, u, dt), numpy_step(x, u, dt, np.zeros(6)))


def test_free_fall_is_a_parabola() -> None:
    x = MODEL.hover_state(np.zeros(3))
    x = MODEL.step(x, np.zeros(INPUT_DIM), 0.5)  # RK4 is exact for a quadratic
    assert x[2] == pytest.approx(-0.5 * 9.798 * 0.25, abs=1e-12)
    assert x[5] == pytest.approx(-9.798 * 0.5, abs=1e-12)


def test_spin_about_a_principal_axis_turns_the_quaternion() -> None:
    x = MODEL.hover_state(np.zeros(3))
    x[10:13] = (0.0, 0.0, 1.0)  # no torque, omega x J omega = 0: constant spin
    for _ in range(1000):
        x = MODEL.step(x, np.zeros(INPUT_DIM), 1e-3)
    assert np.allclose(x[6:10], [math.cos(0.5), 0.0, 0.0, math.sin(0.5)], atol=1e-9)
    assert np.linalg.norm(x[6:10]) == pytest.approx(1.0, abs=1e-12)


def test_servo_is_a_first_order_lag() -> None:
    x = MODEL.hover_state(np.zeros(3))
    u = np.concatenate((np.zeros(4), np.ones(4)))
    for _ in range(100):
        x = MODEL.step(x, u, 1e-3)
    assert np.allclose(x[13:17], 1.0 - math.exp(-0.1 / 0.0859), atol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_jacobians_match_central_differences(seed: int) -> None:
    x, u = random_point(np.random.default_rng(seed))
    a_mat, b_mat = MODEL.jacobians(x, u)
    h = 1e-6
    a_fd = np.column_stack(
        [
            (MODEL.dynamics(x + h * e, u) - MODEL.dynamics(x - h * e, u)) / (2 * h)
            for e in np.eye(17)
        ]
    )
    b_fd = np.column_stack(
        [(MODEL.dynamics(x, u + h * e) - MODEL.dynamics(x, u - h * e)) / (2 * h) for e in np.eye(8)]
    )
    assert a_mat.shape == (STATE_DIM, STATE_DIM) and b_mat.shape == (STATE_DIM, INPUT_DIM)
    assert np.allclose(a_mat, a_fd, atol=1e-6 * max(1.0, np.abs(a_fd).max()))
    assert np.allclose(b_mat, b_fd, atol=1e-6 * max(1.0, np.abs(b_fd).max()))


def error_rate(x_bar: np.ndarray, z: np.ndarray, u: np.ndarray) -> np.ndarray:
    """z-dot at x̄ ⊞ z by differencing the chart along the flow (independent of Ginv, G)."""
    x = MODEL.retract(x_bar, z[None])[0]
    xdot, eps = MODEL.dynamics(x, u), 1e-7
    ahead = MODEL.local(x_bar, x + eps * xdot)
    behind = MODEL.local(x_bar, x - eps * xdot)
    return (ahead - behind) / (2 * eps)


@pytest.mark.parametrize("seed", range(3))
def test_error_state_jacobians_match_the_flow_in_the_chart(seed: int) -> None:
    x, u = random_point(np.random.default_rng(10 + seed))
    a_e, b_e = MODEL.error_jacobians(x, u)
    h = 1e-4
    zero = np.zeros(ERROR_DIM)
    a_fd = np.column_stack(
        [(error_rate(x, h * e, u) - error_rate(x, -h * e, u)) / (2 * h) for e in np.eye(16)]
    )
    b_fd = np.column_stack(
        [
            (error_rate(x, zero, u + h * e) - error_rate(x, zero, u - h * e)) / (2 * h)
            for e in np.eye(8)
        ]
    )
    scale = max(1.0, np.abs(a_fd).max())
    assert np.allclose(a_e, a_fd, atol=1e-5 * scale)
    assert np.allclose(b_e, b_fd, atol=1e-5 * max(1.0, np.abs(b_fd).max()))
    drift = MODEL.error_rate(x, MODEL.dynamics(x, u))
    assert np.allclose(drift, error_rate(x, zero, u), atol=1e-5 * scale)


def test_chart_round_trip_and_a_quarter_turn() -> None:
    rng = np.random.default_rng(3)
    x_bar, _ = random_point(rng)
    z = rng.normal(scale=0.3, size=ERROR_DIM)
    assert np.allclose(MODEL.local(x_bar, MODEL.retract(x_bar, z[None])[0]), z)
    # 90° about y: q̄* ∘ q = (cos 45°, 0, sin 45°, 0), so the chart reads 2 sin 45° = √2 on y.
    pitched = quat_from_axis_angle((0.0, 1.0, 0.0), 0.5 * math.pi)
    assert np.allclose(attitude_error(np.array([1.0, 0, 0, 0]), pitched), [0, math.sqrt(2), 0])
    assert np.allclose(attitude_error(pitched, -pitched), 0.0)  # q and -q are one attitude


def test_attitude_error_is_twice_the_vector_of_the_quaternion_difference() -> None:
    rng = np.random.default_rng(14)
    for _ in range(200):
        q_bar, q = rng.normal(size=(2, 4))
        q_bar, q = q_bar / np.linalg.norm(q_bar), q / np.linalg.norm(q)
        diff = quat_mul(quat_conj(q_bar), q)
        expected = 2.0 * math.copysign(1.0, diff[0]) * diff[1:]
        assert np.allclose(attitude_error(q_bar, q), expected, rtol=0.0, atol=1e-15)


def test_discretization_is_the_exact_zero_order_hold() -> None:
    x, u = random_point(np.random.default_rng(5))
    a_e, b_e = MODEL.error_jacobians(x, u)
    dt = 0.1
    phi, gamma = discretize(a_e, dt)
    # The servo rows decouple: a' = (a_cmd - a) / tau, so over dt a keeps e^(-dt/tau) of itself
    # and takes 1 - e^(-dt/tau) of the command.
    keep = math.exp(-dt / 0.0859)
    assert np.allclose(phi[12:, 12:], keep * np.eye(4))
    assert np.allclose((gamma @ b_e)[12:, 4:], (1.0 - keep) * np.eye(4))
    aug = np.zeros((24, 24))
    aug[:16, :16], aug[:16, 16:] = a_e * dt, b_e * dt
    reference = scipy.linalg.expm(aug)
    assert np.allclose(phi, reference[:16, :16], atol=1e-9)
    assert np.allclose(gamma @ b_e, reference[:16, 16:], atol=1e-9)


def test_expm_matches_scipy_on_large_norms() -> None:
    rng = np.random.default_rng(11)
    for scale in (0.1, 1.0, 10.0):
        m = rng.normal(scale=scale, size=(12, 12))
        assert np.allclose(expm(m), scipy.linalg.expm(m), rtol=1e-8, atol=1e-10)


def test_linear_prediction_matches_the_nonlinear_flight_to_second_order() -> None:
    x_bar, u_bar = MODEL.hover_state(np.zeros(3)), MODEL.hover_input()  # an equilibrium
    a_e, b_e = MODEL.error_jacobians(x_bar, u_bar)
    _, gamma = discretize(a_e, 0.1)
    direction = np.array([1.0, -2.0, 0.5, 1.5, 1.0, -1.0, 0.5, 2.0])
    residuals = []
    for size in (0.01, 0.02):
        w = size * direction
        x = x_bar
        for _ in range(100):
            x = MODEL.step(x, u_bar + w, 1e-3)
        predicted = gamma @ b_e @ w
        residuals.append(np.abs(MODEL.local(x_bar, x) - predicted).max())
        assert residuals[-1] < 0.05 * np.abs(predicted).max()
    assert residuals[1] / residuals[0] == pytest.approx(4.0, rel=0.1)  # quadratic, as it must
