"""A reference nonlinear MPC (CasADi, Ipopt) that the benchmark holds the OSQP MPC against.

Multiple shooting over the same horizon and steps as ``Mpc``: states X_0..X_N (21 each: the
model's 17, then the four rotor thrusts, as ``Mpc`` predicts them), inputs U_0..U_(N-1) (8
each) and two slacks per step, with X_(k+1) = F(X_k, U_k, d̂) one RK4 step (quaternion
renormalised) of ``RobotModel.rates`` and ``RobotModel.rotor_rates`` evaluated on CasADi
symbols, so both controllers predict with one definition of the dynamics (RK4 keeps
e^(-dt/tau) = 0.31 of the servo lag at 0.33, where the QP's zero-order hold is exact; a second
substep doubles the solve time and moves the tracking figures by less than 1 %). The cost has the
same weights as the QP, each on its nonlinear quantity: 0.5 w (.)^2 on position, velocity,
``vec(q_target* ∘ q)`` (the authors' attitude error), body rate, servo angle against the hold
allocation, thrust against it and servo command minus angle; the speed and body-rate limits are
softened by the same exact-penalty slacks, and thrust and servo commands are bounded. The
disturbance observer, the hold allocation, the carrot and the target feedforward are the same
code as ``Mpc``'s (the target moves on over the horizon exactly, along q_target ∘ exp(omega t)),
so the comparison measures the linearization and nothing else.

Ipopt solves it every tick with the exact Hessian to tol 1e-6, warm-started from the previous
solution and its multipliers (a few iterations; its step time against ours is a figure of
`teleopd bench mpc`, docs/performance.md#nmpc_reference). Only the benchmark uses it; casadi
(the ``bench`` extra) is imported on first use.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from teleopd.config import MpcConfig, RobotConfig
from teleopd.control.airframe import Array
from teleopd.control.allocation import Allocator
from teleopd.control.latency import InFlight
from teleopd.control.model import (
    INPUT_DIM,
    SERVO_CMD,
    STATE_DIM,
    THRUST,
    Ops,
    P,
    Q,
    RobotModel,
    S,
    V,
    W,
)
from teleopd.control.mpc import (
    TARGET_PERIOD_S,
    DisturbanceObserver,
    TargetMotion,
    carrot,
    hold_input,
)
from teleopd.geometry import quat_exp, quat_mul

_IPOPT: dict[str, float | str] = {
    "print_level": 0,
    "sb": "yes",
    "tol": 1e-6,
    "acceptable_tol": 1e-4,
    "acceptable_iter": 3,
    "max_iter": 100,
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-6,
    "warm_start_mult_bound_push": 1e-6,
    "mu_init": 1e-4,
}
_NX = STATE_DIM + 4  # the prediction state: the model's, then the four rotor thrusts


def _layout(n: int) -> dict[str, slice]:
    """Where each parameter sits in the NLP's parameter vector, for n steps."""
    sizes = {
        "x0": _NX,  # the measured state, then the rotors' thrust
        "p_ref": 3 * n,  # reference positions of x_1..x_N
        "v_ref": 3,  # reference velocity (the target's)
        "q_ref": 4 * n,  # reference attitudes of x_1..x_N
        "w_ref": 3,  # reference body rate (the target's)
        "thrust": 4,  # the hold allocation's thrust ...
        "servo": 4,  # ... and servo angles
        "dist": 6,  # the disturbance estimate
    }
    slots, start = {}, 0
    for name, size in sizes.items():
        slots[name] = slice(start, start + size)
        start += size
    return slots


def casadi_ops() -> Ops:
    """The Ops of CasADi symbols, for RobotModel.rates: a column splits into SX/MX scalars."""
    import casadi as ca

    return Ops(ca.cos, ca.sin, ca.vertsplit, lambda parts: ca.vertcat(*parts))


class ReferenceNmpc:
    """Ipopt-solved nonlinear MPC with Mpc's weights, limits, observer and hold allocation."""

    def __init__(self, robot: RobotConfig, mpc: MpcConfig) -> None:
        """Build the NLP once (SX symbols) and start from a level hover."""
        import casadi as ca

        self.model = RobotModel(robot)
        self.cfg = mpc
        self.n = n = mpc.steps
        self.dt = mpc.horizon_s / n
        self.u_min, self.u_max = self.model.input_bounds()
        self.observer = DisturbanceObserver(self.model, mpc, self.dt)
        self.failures = 0  # ticks whose solve stopped short of Ipopt's tolerance
        self._allocator = Allocator(self.model.airframe)
        self.motion = TargetMotion(mpc, self.dt, TARGET_PERIOD_S)
        self._slots = slots = _layout(n)
        nx, nu = _NX, INPUT_DIM
        par = ca.SX.sym("par", slots["dist"].stop)
        p_refs = ca.reshape(par[slots["p_ref"]], 3, n)
        q_refs = ca.reshape(par[slots["q_ref"]], 4, n)
        v_ref, w_ref = par[slots["v_ref"]], par[slots["w_ref"]]
        t_hold, a_hold = par[slots["thrust"]], par[slots["servo"]]
        xs, us, slack = ca.SX.sym("x", nx, n + 1), ca.SX.sym("u", nu, n), ca.SX.sym("s", 2, n)
        flow, dist = self._interval(ca), par[slots["dist"]]
        w_p = np.array([mpc.w_p_xy, mpc.w_p_xy, mpc.w_p_z])
        w_q = np.array([mpc.w_q_xy, mpc.w_q_xy, mpc.w_q_z])
        cost, gaps, soft = ca.SX(0.0), [xs[:, 0] - par[slots["x0"]]], []
        for k in range(n):
            x_k, u_k, x_next = xs[:, k], us[:, k], xs[:, k + 1]
            s_v, s_w = slack[0, k], slack[1, k]
            gaps.append(x_next - flow(x_k, u_k, dist))
            soft += [x_next[V] - s_v, x_next[V] + s_v, x_next[W] - s_w, x_next[W] + s_w]
            cost += (
                mpc.w_thrust * ca.sumsqr(u_k[THRUST] - t_hold)
                + mpc.w_servo_cmd_minus_angle * ca.sumsqr(u_k[SERVO_CMD] - x_k[S])
                + ca.dot(w_p, (x_next[P] - p_refs[:, k]) ** 2)
                + mpc.w_v * ca.sumsqr(x_next[V] - v_ref)
                + ca.dot(w_q, _quat_error_vec(q_refs[:, k], x_next[Q]) ** 2)
                + mpc.w_omega * ca.sumsqr(x_next[W] - w_ref)
                + mpc.w_servo_angle * ca.sumsqr(x_next[S] - a_hold)
                + mpc.w_slack_quadratic * (s_v**2 + s_w**2)
                + 2.0 * mpc.w_slack_linear * (s_v + s_w)
            )
        nlp = {
            "x": ca.vertcat(ca.vec(xs), ca.vec(us), ca.vec(slack)),
            "p": par,
            "f": 0.5 * cost,
            "g": ca.vertcat(*gaps, *soft),
        }
        self._solver = ca.nlpsol("nmpc", "ipopt", nlp, {"ipopt": _IPOPT, "print_time": False})
        # Bounds: states free, inputs boxed, slacks >= 0; gaps = 0, then the soft limits.
        self._iu = nx * (n + 1)
        free, slacks = np.full(self._iu, np.inf), np.zeros(2 * n)
        self._lbx = np.concatenate((-free, np.tile(self.u_min, n), slacks))
        self._ubx = np.concatenate((free, np.tile(self.u_max, n), slacks + np.inf))
        side = np.ones(3)
        v_max, w_max = mpc.max_speed_m_s * side, mpc.max_body_rate_rad_s * side
        lo = np.concatenate((-np.inf * side, -v_max, -np.inf * side, -w_max))
        hi = np.concatenate((v_max, np.inf * side, w_max, np.inf * side))
        self._lbg = np.concatenate((np.zeros(self._iu), np.tile(lo, n)))
        self._ubg = np.concatenate((np.zeros(self._iu), np.tile(hi, n)))
        self._par = np.zeros(slots["dist"].stop)
        self._stage_t = self.dt * np.arange(1.0, n + 1.0)
        self._u_bar = self.model.hover_input()
        self.flight = InFlight(0.0, self._u_bar)  # the authors' NMPC predicts no latency
        hover = np.concatenate((self.model.hover_state(np.zeros(3)), self._u_bar[THRUST]))
        self._guess = np.concatenate((np.tile(hover, n + 1), np.tile(self._u_bar, n), slacks))
        self._lam_x = np.zeros_like(self._guess)
        self._lam_g = np.zeros_like(self._lbg)

    def _interval(self, ca: Any) -> Any:
        """F(x, u, d): one shooting interval, an RK4 step of the model plus disturbance d."""
        ops = casadi_ops()
        x, u, d = ca.SX.sym("x", _NX), ca.SX.sym("u", INPUT_DIM), ca.SX.sym("d", 6)
        extra = ca.vertcat(ca.SX.zeros(3), d[0:3], ca.SX.zeros(4), d[3:6], ca.SX.zeros(8))

        def rate(state: Any) -> Any:
            """d/dt [x, rotor thrust] of the model plus the disturbance."""
            acting = ca.vertcat(state[STATE_DIM:], u[SERVO_CMD])
            rotors = self.model.rotor_rates(state[STATE_DIM:], u)
            return ca.vertcat(self.model.rates(ops, state[:STATE_DIM], acting), rotors) + extra

        h = self.dt
        k1 = rate(x)
        k2 = rate(x + 0.5 * h * k1)
        k3 = rate(x + 0.5 * h * k2)
        k4 = rate(x + h * k3)
        out = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        out = ca.vertcat(out[0:6], out[Q] / ca.norm_2(out[Q]), out[10:_NX])
        return ca.Function("interval", [x, u, d], [out])

    def step(
        self, x: Array, target_p: Array, target_q: Array, now: float
    ) -> tuple[Array, Array, float]:
        """Thrust (4) N, servo command (4) rad and the step's wall time in ms, for state x."""
        start = time.perf_counter()
        x = np.array(x, dtype=float)
        x[Q] /= math.sqrt(x[Q] @ x[Q])
        self.observer.update(x, self.flight, now)
        self.flight.forget(now)
        dist = self.observer.estimate
        hold = hold_input(self.model, self._allocator, x[Q], dist)
        target_q = np.asarray(target_q, dtype=float)
        target_q = target_q / math.sqrt(target_q @ target_q)
        target_p = np.asarray(target_p, dtype=float)
        gap = carrot(target_p - x[P], self.cfg.max_position_error_m)
        motion = self.motion
        motion.update(target_p, target_q, now)
        par, slots = self._par, self._slots
        par[slots["x0"]] = np.concatenate((x, self.observer.rotor_thrust))
        par[slots["p_ref"]] = (x[P] + gap + np.outer(self._stage_t, motion.velocity)).ravel()
        par[slots["v_ref"]] = motion.velocity
        par[slots["q_ref"]] = np.concatenate(
            [quat_mul(target_q, quat_exp(t * motion.rate)) for t in self._stage_t]
        )
        par[slots["w_ref"]] = motion.rate
        par[slots["thrust"]] = hold.thrust
        par[slots["servo"]] = hold.servo
        par[slots["dist"]] = dist
        self._guess[:_NX] = par[slots["x0"]]
        sol = self._solver(
            x0=self._guess,
            lam_x0=self._lam_x,
            lam_g0=self._lam_g,
            p=par,
            lbx=self._lbx,
            ubx=self._ubx,
            lbg=self._lbg,
            ubg=self._ubg,
        )
        self.failures += not self._solver.stats()["success"]
        self._guess = sol["x"].full().ravel()
        self._lam_x = sol["lam_x"].full().ravel()
        self._lam_g = sol["lam_g"].full().ravel()
        u = np.clip(self._guess[self._iu : self._iu + INPUT_DIM], self.u_min, self.u_max)
        self._u_bar = u
        self.flight.sent(now, u)
        return u[THRUST].copy(), u[SERVO_CMD].copy(), (time.perf_counter() - start) * 1e3


def _quat_error_vec(q_t: Any, q: Any) -> Any:
    """vec(q_t* ∘ q) (3): the attitude error the authors weigh, in the target's body frame."""
    import casadi as ca

    w_t, v_t, w, v = q_t[0], q_t[1:4], q[0], q[1:4]
    return w_t * v - w * v_t - ca.cross(v_t, v)
