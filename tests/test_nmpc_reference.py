"""The CasADi reference NMPC: its dynamics are RobotModel's, and it flies (RK4 model as plant)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleopd.config import MpcConfig, RobotConfig
from teleopd.control.model import INPUT_DIM, STATE_DIM, RobotModel
from teleopd.geometry import IDENTITY_Q, quat_error_angle

ca = pytest.importorskip("casadi")
from teleopd.control.nmpc_reference import ReferenceNmpc, casadi_ops  # noqa: E402

ROBOT = RobotConfig()
MODEL = RobotModel(ROBOT)


def test_casadi_dynamics_equal_the_numpy_model_at_random_states() -> None:
    x, u = ca.SX.sym("x", STATE_DIM), ca.SX.sym("u", INPUT_DIM)
    rates = ca.Function("rates", [x, u], [MODEL.rates(casadi_ops(), x, u)])
    rng = np.random.default_rng(21)
    for _ in range(20):
        q = rng.normal(size=4)
        state = MODEL.hover_state(rng.normal(size=3), q / np.linalg.norm(q))
        state[3:6], state[10:13] = rng.normal(size=3), rng.normal(scale=2.0, size=3)
        state[13:] = rng.uniform(-math.pi, math.pi, 4)
        inputs = np.concatenate((rng.uniform(0.5, 30.0, 4), rng.uniform(-math.pi, math.pi, 4)))
        symbolic = np.asarray(rates(state, inputs)).ravel()
        assert np.allclose(symbolic, MODEL.dynamics(state, inputs), rtol=1e-12, atol=1e-12)


@pytest.mark.flight  # Ipopt flies the model in closed loop for seconds
def test_holds_hover_with_the_static_allocation() -> None:
    nmpc = ReferenceNmpc(ROBOT, MpcConfig())
    x = MODEL.hover_state(np.array([0.0, 0.0, 1.0]))
    for tick in range(100):
        thrust, servo, step_ms = nmpc.step(x, np.array([0.0, 0.0, 1.0]), IDENTITY_Q, tick * 0.01)
        u = np.concatenate((thrust, servo))
        for _ in range(10):
            x = MODEL.step(x, u, 1e-3)
    assert np.abs(x[:3] - [0.0, 0.0, 1.0]).max() < 1e-3
    assert math.degrees(quat_error_angle(x[6:10], IDENTITY_Q)) < 0.1
    assert np.allclose(thrust, 3.04 * 9.798 / 4.0, rtol=1e-3) and np.abs(servo).max() < 1e-3
    assert nmpc.failures == 0 and step_ms > 0.0


@pytest.mark.flight  # Ipopt flies the model in closed loop for seconds
def test_a_step_settles_without_overshoot() -> None:
    nmpc = ReferenceNmpc(ROBOT, MpcConfig())
    x, target = MODEL.hover_state(np.zeros(3)), np.array([0.3, 0.0, 0.0])
    along = []
    for tick in range(200):
        thrust, servo, _ = nmpc.step(x, target, IDENTITY_Q, tick * 0.01)
        u = np.concatenate((thrust, servo))
        for _ in range(10):
            x = MODEL.step(x, u, 1e-3)
        along.append(x[0])
    assert np.abs(x[:3] - target).max() < 0.01
    assert max(along) < 0.33  # overshoot below 10 %
    assert nmpc.failures == 0
