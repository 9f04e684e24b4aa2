"""Commands in flight (teleopd.control.latency): which command acts when, and the state carried
over the latency against a plain fine-step integration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleopd.config import RobotConfig
from teleopd.control.latency import InFlight, lagged, predict
from teleopd.control.model import RobotModel
from teleopd.geometry import quat_from_axis_angle
from teleopd.pilot import ServoModel

ROBOT = RobotConfig()


def _history(latency_s: float) -> InFlight:
    """Commands [1], [2], [3] sent at 0.00, 0.01 and 0.02 s after [0] had always acted."""
    flight = InFlight(latency_s, np.array([0.0]))
    for k in range(3):
        flight.sent(0.01 * k, np.array([k + 1.0]))
    return flight


def test_a_command_acts_once_its_latency_has_passed() -> None:
    flight = _history(0.025)
    assert [float(flight.acting(s)[0]) for s in (0.0, 0.0249, 0.025, 0.0349, 0.035, 0.05)] == [
        0.0,
        0.0,
        1.0,
        1.0,
        2.0,
        3.0,
    ]


def test_segments_cover_the_interval_with_the_commands_acting_in_turn() -> None:
    flight = _history(0.025)
    pieces = flight.segments(0.02, 0.05)
    assert [float(c[0]) for _, c in pieces] == [0.0, 1.0, 2.0, 3.0]
    assert [d for d, _ in pieces] == pytest.approx([0.005, 0.01, 0.01, 0.005])
    assert flight.segments(0.03, 0.03) == []
    assert flight.segments(0.03, 0.02) == []


def test_without_latency_the_last_command_sent_acts_over_the_whole_interval() -> None:
    flight = _history(0.0)
    pieces = flight.segments(0.02, 0.03)
    assert len(pieces) == 1 and pieces[0][0] == pytest.approx(0.01) and pieces[0][1][0] == 3.0


def test_forgetting_keeps_every_answer_from_then_on() -> None:
    rng = np.random.default_rng(3)
    kept, full = InFlight(0.023, np.zeros(2)), InFlight(0.023, np.zeros(2))
    t = 0.0
    for _ in range(200):
        t += float(rng.uniform(0.002, 0.012))
        command = rng.normal(size=2)
        kept.sent(t, command)
        full.sent(t, command)
        kept.forget(t)
        for s in (t, t + 0.004, t + 0.02, t + 0.05):
            assert np.array_equal(kept.acting(s), full.acting(s))
        for (a, u), (b, v) in zip(
            kept.segments(t, t + 0.023), full.segments(t, t + 0.023), strict=True
        ):
            assert a == b and np.array_equal(u, v)
    assert len(kept._sent) <= 12  # 23 ms of commands at least 2 ms apart, and one more


def test_a_clock_that_steps_back_drops_the_commands_sent_after_it() -> None:
    flight = _history(0.0)
    flight.sent(0.005, np.array([9.0]))
    assert float(flight.acting(0.03)[0]) == 9.0


def _fine(
    model: RobotModel, x: np.ndarray, thrust: np.ndarray, flight: InFlight, start: float
) -> tuple[np.ndarray, np.ndarray]:
    """The plain form: 0.1 ms RK4 steps, each under the command acting at its middle, the
    rotors' thrust stepped through its lag."""
    h = 1e-4
    steps = round(flight.latency_s / h)
    for k in range(steps):
        command = flight.acting(start + (k + 0.5) * h)
        u = command.copy()
        u[:4] = lagged(thrust, command[:4], 0.5 * h, model.airframe.rotor_tau)
        x = model.step(x, u, h)
        thrust = lagged(thrust, command[:4], h, model.airframe.rotor_tau)
    return x, thrust


@pytest.mark.parametrize("latency_s", [0.004, 0.03, 0.05])
def test_the_state_over_the_latency_is_the_fine_integration(latency_s: float) -> None:
    # A tilted, moving, turning robot under commands that change every 10 ms.
    model = RobotModel(ROBOT)
    rng = np.random.default_rng(5)
    x = model.hover_state(np.zeros(3), quat_from_axis_angle((1.0, 0.5, 0.0), 0.4))
    x[3:6], x[10:13], x[13:17] = rng.normal(size=3), rng.normal(size=3), rng.uniform(-1, 1, 4)
    flight = InFlight(latency_s, model.hover_input())
    for k in range(-6, 1):
        u = model.hover_input()
        u[:4] *= rng.uniform(0.6, 1.4, 4)
        u[4:] = rng.uniform(-1.0, 1.0, 4)
        flight.sent(0.01 * k, u)
    thrust = rng.uniform(5.0, 9.0, 4)
    ours = predict(model, x, thrust, np.zeros(6), flight, 0.0)
    plain = _fine(model, x, thrust, flight, 0.0)
    assert np.abs(ours[1] - plain[1]).max() < 1e-9  # exact lag either way
    # Far below what the loop can see: a fifth of the mocap's 0.5 mm noise, and 1 mm/s, 1 mrad.
    assert np.abs(ours[0][:3] - plain[0][:3]).max() < 1e-4  # m
    assert np.abs(ours[0][3:] - plain[0][3:]).max() < 1e-3  # m/s, unit quaternion, rad/s, rad
    moved = np.abs(plain[0] - x).max()
    assert moved > 20 * np.abs(ours[0] - plain[0]).max()  # the prediction is not the start


def test_the_disturbance_acts_over_the_latency() -> None:
    model = RobotModel(ROBOT)
    x, flight = model.hover_state(np.zeros(3)), InFlight(0.04, model.hover_input())
    push = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # 1 m/s^2 along x
    carried, _ = predict(model, x, model.hover_input()[:4], push, flight, 0.0)
    assert carried[3] == pytest.approx(0.04, rel=1e-6)
    assert carried[0] == pytest.approx(0.5 * 0.04**2, rel=1e-6)


def test_the_servo_model_moves_a_command_only_after_its_latency() -> None:
    servos = ServoModel(ROBOT.servo_time_constant_s, latency_s=0.03)
    servos.advance(0.0)
    servos.command(np.full(4, 0.5), 0.0)
    assert np.array_equal(servos.advance(0.029), np.zeros(4))
    tau = ROBOT.servo_time_constant_s
    expected = 0.5 * (1.0 - math.exp(-0.02 / tau))
    assert servos.advance(0.05) == pytest.approx(np.full(4, expected))


def test_without_latency_the_servo_model_is_the_plain_lag() -> None:
    servos = ServoModel(ROBOT.servo_time_constant_s)
    servos.advance(0.0)
    servos.command(np.full(4, 0.5), 0.0)
    tau = ROBOT.servo_time_constant_s
    assert servos.angles_at(0.01) == pytest.approx(np.full(4, 0.5 * (1.0 - math.exp(-0.01 / tau))))
