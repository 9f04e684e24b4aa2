"""The MPC in closed loop with the RK4 model as plant (1 kHz physics, 100 Hz control)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import osqp
import pytest

from teleopd.bench.mpc import ModelFlight, fly_model
from teleopd.config import AUTHORS_MPC, MpcConfig, RobotConfig
from teleopd.control.allocation import PdController
from teleopd.control.model import RobotModel, discretize
from teleopd.control.mpc import TARGET_PERIOD_S, Mpc, MpcResult, TargetMotion
from teleopd.control.qp import QpResult
from teleopd.geometry import IDENTITY_Q, quat_error_angle, quat_from_axis_angle, quat_mul

ROBOT = RobotConfig()
# A generous budget keeps closed-loop runs deterministic on a busy machine; the budget itself
# is tested on its own below.
CFG = MpcConfig(time_budget_ms=1000.0)
AUTHORS = MpcConfig(time_budget_ms=1000.0, **AUTHORS_MPC)  # the paper's controller
CAPPED = AUTHORS.model_copy(update={"max_attitude_error_rad": 0.5})  # an attitude carrot
HOVER_THRUST = 3.04 * 9.798 / 4.0
PITCH_90 = quat_from_axis_angle((0.0, 1.0, 0.0), 0.5 * math.pi)


def fly(
    target_p: np.ndarray,
    target_q: np.ndarray | Callable[[float], np.ndarray],
    seconds: float,
    plant: RobotModel | None = None,
    disturbance: np.ndarray | None = None,
    cfg: MpcConfig = CFG,
) -> ModelFlight:
    """Start level at rest at the origin and fly toward the target (an attitude, or one for
    each time) for some seconds."""
    return fly_model(ROBOT, cfg, target_p, target_q, seconds, plant, disturbance)


def assert_within_limits(commands: np.ndarray) -> None:
    """Every command finite and inside the configured thrust and servo ranges."""
    assert np.all(np.isfinite(commands))
    assert commands[:, :4].min() >= ROBOT.thrust_min_n and commands[:, :4].max() <= 30.0
    assert np.abs(commands[:, 4:]).max() <= math.pi


def angles_deg(flight: ModelFlight, target_q: np.ndarray) -> np.ndarray:
    """Attitude error to target_q at every tick, degrees."""
    return np.degrees([quat_error_angle(s[6:10], target_q) for s in flight.states])


def test_first_input_at_hover_is_the_static_hover_allocation() -> None:
    mpc = Mpc(ROBOT, CFG)
    result = mpc.step(mpc.model.hover_state(np.zeros(3)), np.zeros(3), IDENTITY_Q, 0.0)
    assert result.fault is None and result.status == "solved"
    assert np.allclose(result.thrust, HOVER_THRUST, rtol=0.01)
    assert np.abs(result.servo_cmd).max() < 0.01
    assert result.predicted_x.shape == (21, 17) and result.predicted_u.shape == (20, 8)
    assert np.allclose(result.predicted_x[:, :3], 0.0, atol=1e-3)


def test_hover_holds_for_ten_seconds() -> None:
    # An imperfect plant: 20 % more inertia than the model and a constant 0.01 N m torque on
    # every axis (a CoG about 0.3 mm off), so there is something to hold against.
    plant = RobotModel(RobotConfig(inertia_kg_m2=(0.0628 * 1.2, 0.0621 * 1.2, 0.0949 * 1.2)))
    torque = np.array([0.0, 0.0, 0.0, 0.01 / 0.0628, 0.01 / 0.0621, 0.01 / 0.0949])
    flight = fly(np.zeros(3), IDENTITY_Q, 10.0, plant=plant, disturbance=torque)
    assert np.abs(flight.states[:, :3]).max() < 0.005
    assert angles_deg(flight, IDENTITY_Q).max() < 0.5
    assert all(r.fault is None for r in flight.results)


def test_one_metre_step_in_x_settles_without_overshoot() -> None:
    flight = fly(np.array([1.0, 0.0, 0.0]), IDENTITY_Q, 6.0)
    x = flight.states[:, 0]
    assert x.max() < 1.1  # overshoot below 10 %
    settled = flight.states[400:]  # from 4 s on
    assert np.abs(settled[:, 0] - 1.0).max() < 0.01
    assert np.abs(settled[:, 1:3]).max() < 0.01
    assert np.abs(flight.states[:, 3:6]).max() < 1.05 * CFG.max_speed_m_s  # the soft limit
    assert_within_limits(flight.commands)
    assert all(r.fault is None for r in flight.results)


def test_reaches_and_holds_ninety_degrees_of_pitch() -> None:
    flight = fly(np.zeros(3), PITCH_90, 6.0)
    held = angles_deg(flight, PITCH_90)[400:]  # from 4 s on
    assert held.max() < 2.0
    assert np.abs(flight.states[400:, :3]).max() < 0.02
    assert np.abs(flight.states[:, :3]).max() < 0.2  # the turn does not wander off
    # Pitched 90°, the rotors push along world z by tilting near ±90°: far from level hover.
    assert np.abs(flight.commands[-1, 4:]).min() > 1.0
    assert_within_limits(flight.commands)


def test_the_attitude_carrot_keeps_a_large_turn_from_wandering() -> None:
    """Beyond max_attitude_error_rad the model linearized at the measured attitude mispredicts
    the thrust's direction; with the target seen no farther than 0.5 rad, the 90° step wanders
    less than with it seen whole (the paper's MPC), and still reaches and holds the attitude."""
    uncapped = fly(np.zeros(3), PITCH_90, 6.0, cfg=AUTHORS)
    capped = fly(np.zeros(3), PITCH_90, 6.0, cfg=CAPPED)
    wander = [np.abs(f.states[:, :3]).max() for f in (capped, uncapped)]
    assert wander[0] < 0.9 * wander[1]
    assert angles_deg(capped, PITCH_90)[400:].max() < 2.0


def test_limits_hold_for_a_violent_target() -> None:
    upside_down_and_far = quat_from_axis_angle((1.0, 0.0, 0.0), math.pi)
    flight = fly(np.array([3.0, -2.0, 1.0]), upside_down_and_far, 3.0)
    assert_within_limits(flight.commands)
    assert np.abs(flight.states[:, 3:6]).max() < 1.2 * CFG.max_speed_m_s


def test_constant_lateral_force_leaves_no_steady_state_error() -> None:
    push = np.array([2.0 / 3.04, 0.0, 0.0, 0.0, 0.0, 0.0])  # 2 N along world x
    flight = fly(np.zeros(3), IDENTITY_Q, 8.0, disturbance=push)
    assert np.abs(flight.states[-100:, :3]).max() < 0.005
    assert flight.results[-1].disturbance == pytest.approx(push, abs=0.01)


def test_mass_error_leaves_no_steady_state_error() -> None:
    heavier = RobotModel(RobotConfig(mass_kg=3.04 * 1.1))
    flight = fly(np.array([0.0, 0.0, 0.5]), IDENTITY_Q, 8.0, plant=heavier)
    assert np.abs(flight.states[-100:, :3] - [0.0, 0.0, 0.5]).max() < 0.005
    # The plant needs 10 % more thrust than the model's hover: the observer found it.
    assert flight.commands[-1, :4].mean() == pytest.approx(1.1 * HOVER_THRUST, rel=0.01)


def assert_fallback(result: MpcResult, fault: str, x: np.ndarray, target: np.ndarray) -> None:
    """The tick flew the PD fallback's command for x, with the fault flagged."""
    expected = PdController(ROBOT).command(x[:3], x[3:6], x[6:10], x[10:13], target, IDENTITY_Q)
    assert result.fault == fault
    assert np.allclose(result.thrust, expected.thrust) and np.allclose(
        result.servo_cmd, expected.servo
    )
    assert_within_limits(np.concatenate((result.thrust, result.servo_cmd))[None])


def test_unconverged_solve_flies_the_fallback() -> None:
    mpc = Mpc(ROBOT, MpcConfig(time_budget_ms=1000.0, osqp_max_iter=1))
    x, target = mpc.model.hover_state(np.zeros(3)), np.array([1.0, 0.0, 0.0])
    result = mpc.step(x, target, IDENTITY_Q, 0.0)
    assert result.status == "maximum iterations reached"
    assert_fallback(result, "mpc_failed", x, target)


def test_failed_solver_status_flies_the_fallback(monkeypatch: pytest.MonkeyPatch) -> None:
    mpc = Mpc(ROBOT, CFG)
    failed = QpResult(
        "primal infeasible", osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, 7, np.full(mpc.nvar, np.nan)
    )
    monkeypatch.setattr(mpc._solver, "solve", lambda: failed)
    x, target = mpc.model.hover_state(np.zeros(3)), np.array([0.0, 0.5, 0.0])
    result = mpc.step(x, target, IDENTITY_Q, 0.0)
    assert_fallback(result, "mpc_failed", x, target)
    assert np.all(np.isfinite(result.predicted_x)) and np.all(np.isfinite(result.predicted_u))


def test_a_refused_dynamics_refresh_flies_the_fallback_and_is_retried(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    mpc = Mpc(ROBOT, CFG)
    x, target = mpc.model.hover_state(np.zeros(3)), np.zeros(3)
    assert mpc.step(x, target, IDENTITY_Q, 0.0).fault is None
    tilted = x.copy()
    tilted[6:10] = quat_from_axis_angle((1.0, 0.0, 0.0), 0.1)  # past relinearize_tolerance
    accept = mpc._solver.update_a

    def refuse(ax: np.ndarray) -> None:
        raise osqp.OSQPException(1)

    monkeypatch.setattr(mpc._solver, "update_a", refuse)
    assert not mpc.prepare(tilted, target, IDENTITY_Q, 0.01)
    result = mpc.step(tilted, target, IDENTITY_Q, 0.01)
    assert result.status.startswith("solver error")
    assert_fallback(result, "mpc_failed", tilted, target)
    monkeypatch.setattr(mpc._solver, "update_a", accept)
    # Back at the last accepted linearization point, yet OSQP's matrix is the refused one.
    result = mpc.step(x, target, IDENTITY_Q, 0.02)
    assert result.relinearized and result.fault is None


def test_overrun_flies_the_fallback() -> None:
    mpc = Mpc(ROBOT, MpcConfig(time_budget_ms=1e-6))
    x, target = mpc.model.hover_state(np.zeros(3)), np.zeros(3)
    assert_fallback(mpc.step(x, target, IDENTITY_Q, 0.0), "mpc_overrun", x, target)


def test_non_finite_state_gives_a_finite_command_in_limits() -> None:
    mpc = Mpc(ROBOT, CFG)
    x = mpc.model.hover_state(np.zeros(3))
    x[3] = math.nan
    result = mpc.step(x, np.zeros(3), IDENTITY_Q, 0.0)
    assert result.fault == "mpc_failed" and result.status == "invalid input"
    assert_within_limits(np.concatenate((result.thrust, result.servo_cmd))[None])
    assert np.all(np.isfinite(result.predicted_x))
    with pytest.raises(ValueError):
        mpc.step(np.zeros(13), np.zeros(3), IDENTITY_Q, 0.01)


def test_dynamics_pattern_covers_every_state() -> None:
    # The QP's sparsity is fixed at init from one generic point; at any other point the
    # discretized dynamics (rotor states included) must have nothing outside it.
    mpc = Mpc(ROBOT, CFG)
    outside_a, outside_b = np.ones((20, 20), bool), np.ones((20, 8), bool)
    outside_a[mpc._ad_rc], outside_b[mpc._bd_rc] = False, False
    rng = np.random.default_rng(4)
    for _ in range(5):
        q = rng.normal(size=4)
        x = mpc.model.hover_state(rng.normal(size=3), q / np.linalg.norm(q))
        x[3:6], x[10:13], x[13:] = rng.normal(size=3), rng.normal(size=3), rng.normal(size=4)
        u = np.concatenate((rng.uniform(0.5, 30.0, 4), rng.normal(size=4)))
        a_e, b_e = mpc._jacobians(x, u, rng.uniform(0.5, 30.0, 4))
        phi, gamma = discretize(a_e, mpc.dt)
        assert not phi[outside_a].any() and not (gamma @ b_e)[outside_b].any()


def follow(config: MpcConfig, seconds: float) -> tuple[float, float]:
    """RMS errors (m, deg) from 2 s on behind a target at 0.5 m/s along x and 0.5 rad/s in yaw."""
    # Sent at 50 Hz and held between the 100 Hz ticks, as the core's mode tick does.
    mpc = Mpc(ROBOT, config)
    x = mpc.model.hover_state(np.zeros(3))
    err_p, err_q = [], []
    for tick in range(round(seconds * 100)):
        now = tick * 0.01
        sent = math.floor(now * 50.0) / 50.0
        yaw = quat_from_axis_angle((0.0, 0.0, 1.0), 0.5 * sent)
        result = mpc.step(x, np.array([0.5 * sent, 0.0, 0.0]), yaw, now)
        assert result.fault is None
        u = np.concatenate((result.thrust, result.servo_cmd))
        for _ in range(10):
            x = mpc.model.step(x, u, 1e-3)
        if now >= 2.0:
            later = now + 0.01
            err_p.append(float(np.linalg.norm(x[:3] - [0.5 * later, 0.0, 0.0])))
            moved = quat_from_axis_angle((0.0, 0.0, 1.0), 0.5 * later)
            err_q.append(math.degrees(quat_error_angle(x[6:10], moved)))
    return float(np.sqrt(np.mean(np.square(err_p)))), float(np.sqrt(np.mean(np.square(err_q))))


def test_feedforward_follows_a_moving_target_without_lag() -> None:
    rms_p, rms_q = follow(CFG, 5.0)
    assert rms_p < 0.01 and rms_q < 0.5
    # Weighed against rest instead, velocity and body rate pull the robot behind the target.
    lag_p, lag_q = follow(CFG.model_copy(update={"feedforward": False}), 5.0)
    assert lag_p > 0.2 and lag_q > 5.0


def test_target_motion_takes_a_jump_for_a_jump() -> None:
    motion = TargetMotion(CFG, 0.1, TARGET_PERIOD_S)
    for tick in range(50):  # 0.4 m/s, sent at 50 Hz, seen at 100 Hz
        motion.update(
            np.array([0.4 * math.floor(tick / 2) * 0.02, 0.0, 0.0]), IDENTITY_Q, tick * 0.01
        )
    assert motion.velocity == pytest.approx([0.4, 0.0, 0.0], abs=0.03)
    motion.update(np.array([5.0, 0.0, 0.0]), PITCH_90, 0.5)  # a step, not a motion
    assert np.abs(motion.velocity).max() < 0.4 and np.abs(motion.rate).max() < 1e-9
    motion.update(np.array([5.0, 0.0, 0.0]), PITCH_90, 2.0)  # after a gap: at rest
    assert not motion.velocity.any() and not motion.rate.any()


@pytest.mark.parametrize("control_hz", [100.0, 120.0, 180.0])
def test_target_motion_follows_a_fast_target_at_every_control_rate(control_hz: float) -> None:
    """0.9 m/s (under the 1 m/s limit), sent at 50 Hz and seen on the first control tick at
    or after each mode deadline: at 180 Hz one difference holds 22 ms of motion over 5.6 ms,
    four times the speed, and is still a motion, not a jump."""
    motion = TargetMotion(CFG, 0.1, TARGET_PERIOD_S)
    speed, target_at = 0.9, 0.0
    for tick in range(int(control_hz)):
        now = tick / control_hz
        if now >= target_at - 1e-9:  # a mode tick ran: the target moved on to now
            target_at += TARGET_PERIOD_S
            p = np.array([speed * now, 0.0, 0.0])
        motion.update(p, IDENTITY_Q, now)
    assert motion.velocity == pytest.approx([speed, 0.0, 0.0], abs=0.1)


def _late_step(cfg: MpcConfig, latency_ticks: int) -> tuple[list[float], np.ndarray]:
    """A 0.5 m step in x on the RK4 model whose rotors lag 94 ms and whose commands arrive
    latency_ticks control ticks (10 ms each) late: attitude error (deg) and position per tick."""
    mpc = Mpc(ROBOT, cfg)
    model, target = mpc.model, np.array([0.5, 0.0, 0.0])
    x, acting = model.hover_state(np.zeros(3)), model.hover_input()
    in_flight = [model.hover_input()] * latency_ticks  # commands sent, not yet arrived
    settle = 1.0 - math.exp(-1e-3 / ROBOT.rotor_time_constant_s)
    angles, positions = [], []
    for tick in range(500):
        result = mpc.step(x, target, IDENTITY_Q, tick * 0.01)
        in_flight.append(np.concatenate((result.thrust, result.servo_cmd)))
        command = in_flight.pop(0)
        for _ in range(10):
            acting[:4] += settle * (command[:4] - acting[:4])
            acting[4:] = command[4:]
            x = model.step(x, acting, 1e-3)
        angles.append(math.degrees(quat_error_angle(x[6:10], IDENTITY_Q)))
        positions.append(x[:3].copy())
    return angles, np.array(positions) - target


@pytest.mark.parametrize(("latency_ticks", "settled_tick"), [(3, 200), (5, 400)])
def test_rotor_lag_and_command_latency_leave_a_step_damped(
    latency_ticks: int, settled_tick: int
) -> None:
    # The plant's rotors lag their commands by 94 ms and commands arrive 30 or 50 ms late: the
    # MPC predicts the first (its rotor states), its feedback absorbs the second. Without the
    # rotor states 30 ms left an 8° oscillation and 50 ms overturned the robot.
    angles, errors = _late_step(CFG, latency_ticks)
    assert max(angles) < 10.0 and max(angles[settled_tick:]) < 0.5
    assert np.abs(errors[300:]).max() < 0.01


PREPARED_AT = (1, 3, 10, 30, 57, 62, 100, 150, 250)
"""Ticks of the 3 s flight below at which a prepared tick is compared with a built one: the
start, the turn and the step under way, and the hold."""


def _prepared_ticks(predict_ahead: bool, cfg: MpcConfig) -> list[tuple[MpcResult, MpcResult]]:
    """A 90 degree pitch and a 1 m step flown by two Mpcs with the same history (both build
    every tick, so they command alike) up to each tick k of PREPARED_AT; at k one builds its
    QP at the tick and the other ticks on a preparation from a constant-velocity guess of the
    last tick's state (predict_ahead; else that state as it was). Their results at each k."""
    target_p = np.array([1.0, 0.0, 1.0])
    pairs = []
    for k in PREPARED_AT:
        built, prepared = Mpc(ROBOT, cfg), Mpc(ROBOT, cfg)
        x = built.model.hover_state(np.array([0.0, 0.0, 1.0]))
        guess = x
        for tick in range(k):
            a = built.step(x, target_p, PITCH_90, tick * 0.01)
            prepared.step(x, target_p, PITCH_90, tick * 0.01)
            u = np.concatenate((a.thrust, a.servo_cmd))
            guess = x.copy()
            for _ in range(10):
                x = built.model.step(x, u, 1e-3)
            if predict_ahead:
                guess[:3] += 0.01 * guess[3:6]
        now = k * 0.01
        prepared.prepare(guess, target_p, PITCH_90, now)
        pairs.append(
            (built.step(x, target_p, PITCH_90, now), prepared.step(x, target_p, PITCH_90, now))
        )
    return pairs


@pytest.mark.parametrize("latency_s", [0.0, 0.03])
@pytest.mark.parametrize(
    ("predict_ahead", "cfg"),
    [(True, CFG), (True, AUTHORS), (False, AUTHORS)],
    ids=["defaults", "authors", "authors-unpredicted"],
)
def test_a_prepared_tick_commands_what_a_tick_built_at_the_measurement_would(
    predict_ahead: bool, cfg: MpcConfig, latency_s: float
) -> None:
    # The tick adds z_0 = x - x_pred to the prepared QP: the prediction's error (a guess of
    # the position 10 ms ahead, or no prediction at all) changes the command only through
    # the linearization point, far below the command's own scale. With a latency the tick
    # carries that deviation over it by the linearized flow, where a built tick carries the
    # measurement itself through the model. A measurement farther from the guess than the
    # linearization's tolerance is built at the tick instead. (Unpredicted at the default
    # weights, one tick's servo command was 0.011 rad off where the built tick had refreshed
    # its Jacobians and the prepared one reused them; the daemon always predicts.)
    late = cfg.model_copy(update={"command_latency_s": latency_s})
    pairs = _prepared_ticks(predict_ahead, late)
    assert all(b.fault is None for _, b in pairs)
    used = [(a, b) for a, b in pairs if b.prepared]
    assert len(used) >= len(pairs) // 2
    for a, b in used:
        assert np.abs(a.thrust - b.thrust).max() < 0.02 * HOVER_THRUST
        assert np.abs(a.servo_cmd - b.servo_cmd).max() < 0.01  # rad


def test_a_preparation_the_measurement_strayed_from_is_not_used() -> None:
    mpc = Mpc(ROBOT, CFG)
    x = mpc.model.hover_state(np.array([0.0, 0.0, 1.0]))
    target = np.array([0.2, 0.0, 1.0])
    mpc.step(x, target, IDENTITY_Q, 0.0)
    turned = x.copy()
    turned[6:10] = quat_from_axis_angle((1.0, 0.0, 0.0), 2.0 * CFG.relinearize_tolerance)
    tilted = x.copy()
    tilted[13] += 2.0 * CFG.relinearize_tolerance
    for measured, used in ((x, True), (turned, False), (tilted, False)):
        assert mpc.prepare(x, target, IDENTITY_Q, 0.01)
        result = mpc.step(measured, target, IDENTITY_Q, 0.01)
        assert result.prepared is used and result.fault is None
        mpc.step(x, target, IDENTITY_Q, 0.0)  # back to the first tick's history


def test_a_preparation_for_another_tick_target_or_feedforward_is_not_used() -> None:
    mpc = Mpc(ROBOT, CFG)
    x = mpc.model.hover_state(np.array([0.0, 0.0, 1.0]))
    target = np.array([0.2, 0.0, 1.0])
    mpc.step(x, target, IDENTITY_Q, 0.0)
    other = np.array([0.3, 0.0, 1.0])
    cases = [  # prepared for (target, at, feedforward), then ticked at 0.01 with target
        ((other, 0.01, True), False),
        ((target, 0.02, True), False),
        ((target, 0.01, False), False),
        ((target, 0.0105, True), True),  # within PREPARED_WITHIN_S
    ]
    for (p, at, feedforward), used in cases:
        assert mpc.prepare(x, p, IDENTITY_Q, at, feedforward)
        result = mpc.step(x, target, IDENTITY_Q, 0.01)
        assert result.prepared is used and result.fault is None
    # A preparation serves one tick only.
    assert not mpc.step(x, target, IDENTITY_Q, 0.02).prepared


def test_an_unusable_prediction_prepares_nothing_and_the_tick_builds_its_own() -> None:
    mpc = Mpc(ROBOT, CFG)
    x = mpc.model.hover_state(np.array([0.0, 0.0, 1.0]))
    target = np.array([0.2, 0.0, 1.0])
    bad = x.copy()
    bad[0] = math.nan
    assert not mpc.prepare(bad, target, IDENTITY_Q, 0.01)
    result = mpc.step(x, target, IDENTITY_Q, 0.01)
    assert not result.prepared and result.fault is None
    with pytest.raises(ValueError):
        mpc.prepare(x[:10], target, IDENTITY_Q, 0.02)


def test_the_float_written_reference_is_the_quaternion_algebra() -> None:
    """_reference and hold_input, written on Python floats for speed, agree with the chart's
    definition in quaternion and matrix algebra at random states, targets and motions; a target
    turned farther than max_attitude_error_rad is seen that far about the same axis."""
    from teleopd.control.model import ES, ETH, EV, EW, P, Q, S, V, W
    from teleopd.control.mpc import carrot, hold_input
    from teleopd.geometry import cross3, quat_conj, quat_mul, quat_to_matrix

    mpc = Mpc(ROBOT, CAPPED)
    rng = np.random.default_rng(7)
    for _ in range(200):
        x = rng.normal(size=17)
        x[Q] /= np.linalg.norm(x[Q])
        target_p, target_q = rng.normal(size=3), rng.normal(size=4)
        target_q /= np.linalg.norm(target_q)
        mpc.motion.velocity[:], mpc.motion.rate[:] = rng.normal(size=3), rng.normal(size=3)
        dist = rng.normal(size=6)
        servo = rng.normal(size=4)
        mpc._reference(x, target_p, target_q, servo)
        turn = quat_mul(quat_conj(x[Q]), target_q)
        turn *= math.copysign(1.0, turn[0])
        omega = mpc.motion.rate
        want = np.zeros(20)
        want[:3] = carrot(target_p - x[P], CFG.max_position_error_m)
        want[EV] = mpc.motion.velocity - x[V]
        angle = 2.0 * math.acos(min(1.0, turn[0]))  # the target's turn, seen capped
        seen = quat_from_axis_angle(turn[1:], min(angle, CAPPED.max_attitude_error_rad))
        want[ETH] = 2.0 * seen[1:]
        want[EW] = quat_to_matrix(turn) @ omega - x[W]
        want[ES] = servo - x[S]
        np.testing.assert_allclose(mpc._ref, want, rtol=0, atol=1e-12)
        want_rate = np.zeros(20)
        want_rate[:3] = mpc.motion.velocity
        want_rate[ETH] = turn[0] * omega + cross3(turn[1:], omega)
        np.testing.assert_allclose(mpc._ref_rate, want_rate, rtol=0, atol=1e-12)
        hold = hold_input(mpc.model, mpc._pd.allocator, x[Q], dist)
        weight = mpc.model.mass * (np.array([0.0, 0.0, mpc.model.gravity]) - dist[:3])
        alloc = mpc._pd.allocator.allocate(
            quat_to_matrix(x[Q]).T @ weight, -mpc.model.inertia * dist[3:]
        )
        np.testing.assert_allclose(hold.thrust, alloc.thrust, rtol=0, atol=1e-9)
        np.testing.assert_allclose(hold.servo, alloc.servo, rtol=0, atol=1e-9)


LIFTED = AUTHORS.model_copy(update={"hold_thrust_floor_n": 3.0, "low_thrust_servo_pull": 40.0})


def valve_twist(t: float) -> np.ndarray:
    """The paper's valve: pitched 90°, then from 5 s twisted about body z by 60° over 3 s."""
    twist = math.radians(60.0) * min(max((t - 5.0) / 3.0, 0.0), 1.0)
    return quat_mul(PITCH_90, quat_from_axis_angle((0.0, 0.0, 1.0), twist))


def test_lifted_low_rotors_carry_the_valve_twist_through_the_allocation_singularity() -> None:
    """Twisting past 45° asks two rotors for zero thrust in the least-squares hold reference:
    the MPC then stops about 15° short of the twist. With the thrust floor and the servo pull
    the reference turns those rotors through upright and the robot follows the twist."""
    errors = {}
    for name, cfg in (("plain", AUTHORS), ("lifted", LIFTED)):
        flight = fly(np.zeros(3), valve_twist, 12.0, cfg=cfg)
        errors[name] = angles_deg(flight, valve_twist(12.0))
        assert np.abs(flight.states[500:, :3]).max() < 0.1  # holds its place while turning
    assert errors["plain"][-100:].min() > 10.0
    assert errors["lifted"][-1] < 2.0


@pytest.mark.parametrize(("cfg", "latency_ticks"), [(CFG, 5), (AUTHORS, 8)])
def test_predicting_over_the_latency_keeps_a_step_damped(
    cfg: MpcConfig, latency_ticks: int
) -> None:
    # Carried over the latency, the loop flies as it does without one; blind, 50 ms rang at
    # the default weights (5° after 2 s) and 80 ms overturned the robot at the authors'.
    predicted = cfg.model_copy(update={"command_latency_s": 0.01 * latency_ticks})
    angles, errors = _late_step(predicted, latency_ticks)
    assert max(angles) < 10.0 and max(angles[200:]) < 0.5
    assert np.abs(errors[300:]).max() < 0.01
    blind_angles, blind_errors = _late_step(
        cfg.model_copy(update={"command_latency_s": 0.0}), latency_ticks
    )
    assert max(blind_angles[200:]) > 0.5 or np.abs(blind_errors[300:]).max() > 0.01
