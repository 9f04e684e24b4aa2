"""Linear time-varying MPC at actuator level: one sparse OSQP QP per tick for thrusts and servos.

A tick linearizes the model at the measured state x̄ and the last command ū, discretizes it by
zero-order hold (``model.discretize``: exact for the linear model, which matters with 0.1 s steps
and a 0.086 s servo lag), and solves for error states z_1..z_N (20 each: p, v, dtheta, omega, a
around x̄, then the four rotor thrusts), input deviations w_0..w_(N-1) (8 each, around ū) and
two slacks per step that soften |v_i| <= max_speed and |omega_i| <= max_body_rate (exact L1
penalty, so they are hard whenever that is feasible). z_0 = 0: x̄ is the measured state, and
the rotor thrusts are the commands flown through the rotors' known 94 ms lag
(``DisturbanceObserver.rotor_thrust``). With that lag in the prediction a command latency of
30 ms leaves the loop well damped and 50 ms still stable; without it 25 ms made it ring and
30 ms diverge in the benchmark's MuJoCo plant. A known command latency
(``command_latency_s``) is predicted too: x̄ is then the measured state carried over it under
the commands in flight (``teleopd.control.latency``), and the horizon starts where the command
being solved for starts to act; on the RK4 plant 80 ms then flies as 0 ms does (tests/test_mpc.py).
Costs are the authors' weights; thrust and servo angle are weighed against the static
allocation that would hold the current attitude (see hold_input), so no weight pulls the steady
state off target; the servo-command-minus-angle term damps servo motion. Feedforward
(``TargetMotion``): the stages are weighed against the target moving on at its own filtered
velocity and body rate, not against a target at rest, so a moving target is followed without
lag.

The QP's sparsity is fixed at init; a tick rewrites q, l and u and, once the linearization point
has moved by more than ``relinearize_tolerance``, the values of the dynamics blocks (index maps
precomputed). That refresh costs a KKT refactorization (more than the rest of the tick:
docs/performance.md#mpc), so in between the last Ad, Bd are reused while the affine term Gamma c
is recomputed at the new point every tick (Jacobian reuse, as in multi-level real-time
iterations); a 2 % change of the Jacobians is far below what the 100 Hz feedback absorbs. OSQP
warm-starts from its last iterates with over-relaxation off (alpha = 1): from a warm start it
converges in 1-5 iterations where the default 1.6 needs 10-20. A target farther than
``max_position_error_m`` is seen at that distance (a carrot), which keeps the speed limit slack
and the solve short after a target jump; likewise a target turned farther than
``max_attitude_error_rad`` (off by default) is seen turned that far, where the linearization
still predicts the thrust's direction (docs/brisk.md).

Real-time iteration: ``prepare`` builds the tick's QP ahead of it, around the state the estimator
predicts for the tick's time; the tick (``step``) then starts it from the measurement, z_0 =
x ⊟ x̄ entering the first dynamics row as Ad z_0 (all other data is relative to x̄ and stays
exact), and solves. That takes the build (about half of a step) off the path from a mocap frame
to its setpoint. A tick without a matching preparation builds around its own measurement, as
before, and so does one measured farther than ``relinearize_tolerance`` from the state its
preparation started from, where the linear step from there no longer holds. The disturbance
observer still takes each tick's measurement before its solve, and the change of its estimate
since the build corrects the affine term; only the reference input
(``hold_input``) uses the build's estimate.

Offset-free: a disturbance observer (``DisturbanceObserver``) low-passes the acceleration
residual between ticks into a constant world linear acceleration and body angular acceleration
that the prediction model carries; the allocated reference input includes it too. The observer,
the hold allocation and the feedforward are shared with the reference NMPC of the benchmark.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from protocol.telemetry import MPC_FAILED, MPC_OVERRUN
from teleopd.config import ModesConfig, MpcConfig, RobotConfig
from teleopd.control.airframe import Array
from teleopd.control.allocation import Allocation, Allocator, PdController
from teleopd.control.latency import InFlight, predict
from teleopd.control.model import (
    DIST_DIM,
    ERROR_DIM,
    ES,
    EV,
    EW,
    INPUT_DIM,
    SERVO_CMD,
    STATE_DIM,
    THRUST,
    P,
    Q,
    RobotModel,
    S,
    V,
    W,
    attitude_error,
    discretize,
    expm,
)
from teleopd.control.off_centre import OffCentreTorque
from teleopd.control.qp import TIME_LIMIT_VAL, QpSolver
from teleopd.geometry import all_finite, quat_mul_f, rotate_f

Index = NDArray[np.intp]
NE = ERROR_DIM + 4  # the QP's error state: the model's, then the four rotor thrusts
ET = slice(ERROR_DIM, NE)
NU = INPUT_DIM
NS = 2  # slacks per step: speed, body rate
_VW = np.r_[V, W]  # v and omega in the full state
_EVW = np.r_[EV, EW]  # v and omega in the error state
_ACCEPTED = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
TARGET_PERIOD_S = 1.0 / ModesConfig().rate_hz
"""The mode tick's period by default: how often a new target comes."""
PREPARED_WITHIN_S = 0.0025
"""A tick this close to the time a QP was prepared for uses it (the horizon then starts up to
2.5 ms off, 2.5 mm of a 1 m/s target); farther, the tick builds its own."""


class Plan:
    """The horizon behind one tick's command, expanded only when asked for: the daemon never
    reads it, and expanding it every tick cost a tenth of the step (docs/performance.md#mpc)."""

    def __init__(
        self,
        model: RobotModel,
        x_bar: Array,
        z0: Array,
        u: Array,
        n: int,
        z: Array | None,
        w: Array | None,
    ) -> None:
        """Plan from x̄ ⊞ z0, the measured state at the horizon's start: error states z (n, 16)
        around x_bar and input deviations w (n, 8) from u, or (z, w None) u and x_bar held over
        the horizon (the fallback flew)."""
        self._model, self._x_bar, self._z0, self._u = model, x_bar, z0, u
        self._n, self._z, self._w = n, z, w

    def states(self) -> Array:
        """(N + 1, 17) predicted states, [0] the measured one (carried over the latency)."""
        if self._z is None:
            return np.tile(np.nan_to_num(self._x_bar), (self._n + 1, 1))
        return self._model.retract(self._x_bar, np.vstack((self._z0, self._z)))

    def inputs(self) -> Array:
        """(N, 8) predicted inputs."""
        if self._w is None:
            return np.tile(self._u, (self._n, 1))
        return self._u + self._w


@dataclass(frozen=True, slots=True)
class _Preparation:
    """What a prepared QP was built for: its tick's time, target and feedforward."""

    at: float
    target_p: Array
    target_q: Array
    feedforward: bool

    def matches(self, target_p: Array, target_q: Array, now: float, feedforward: bool) -> bool:
        """True if the tick at now with this target may use it."""
        return (
            abs(now - self.at) <= PREPARED_WITHIN_S
            and feedforward == self.feedforward
            and target_p.tolist() == self.target_p.tolist()
            and target_q.tolist() == self.target_q.tolist()
        )


@dataclass(frozen=True)
class MpcResult:
    """One tick's command and what the solver saw."""

    thrust: Array  # (4,) N, finite and within [thrust_min, thrust_max]
    servo_cmd: Array  # (4,) rad, finite and within [servo_min, servo_max]
    solve_ms: float  # wall time of the whole step (linearize, update, solve, extract)
    status: str  # OSQP's status text, or "invalid input"
    fault: str | None  # None, MPC_FAILED or MPC_OVERRUN: the fallback flew this tick
    plan: Plan  # the predicted horizon (held on a fault)
    disturbance: Array  # (6,) estimated world linear and body angular acceleration
    iterations: int  # OSQP iterations
    relinearized: bool  # the dynamics matrices were refreshed this tick
    prepared: bool = False  # the tick used a preparation (``Mpc.prepare``)

    @property
    def predicted_x(self) -> Array:
        """(N + 1, 17) predicted states, [0] the measured one (held on a fault)."""
        return self.plan.states()

    @property
    def predicted_u(self) -> Array:
        """(N, 8) predicted inputs (held on a fault)."""
        return self.plan.inputs()


class _Triplets:
    """COO entries of a sparse matrix, each tagged -1 (constant) or with a varying-value slot."""

    def __init__(self) -> None:
        """Start empty."""
        self.rows: list[Index] = []
        self.cols: list[Index] = []
        self.vals: list[Array] = []
        self.tags: list[Index] = []

    def add(self, rows: Index, cols: Index, vals: Array, tags: Index | None = None) -> None:
        """Append entries; tags name where each varying entry's value lives."""
        self.rows.append(rows)
        self.cols.append(cols)
        self.vals.append(np.broadcast_to(vals, rows.shape).astype(float))
        self.tags.append(np.full(rows.shape, -1) if tags is None else tags)

    def csc(self, shape: tuple[int, int]) -> tuple[sp.csc_matrix, Index]:
        """The CSC matrix and, for each varying-value slot, its position in the CSC data."""
        rows, cols = np.concatenate(self.rows), np.concatenate(self.cols)
        order = sp.csc_matrix((np.arange(1.0, len(rows) + 1.0), (rows, cols)), shape=shape)
        if order.nnz != len(rows):
            raise ValueError("duplicate entries in a QP matrix pattern")
        entry = order.data.astype(np.intp) - 1  # COO entry held by each CSC slot
        tags = np.concatenate(self.tags)[entry]
        data = np.concatenate(self.vals)[entry]
        slots = np.empty(int((tags >= 0).sum()), dtype=np.intp)
        slots[tags[tags >= 0]] = np.nonzero(tags >= 0)[0]
        return sp.csc_matrix((data, order.indices, order.indptr), shape=shape), slots


def _reach(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Reachability closure of a square sparsity mask: the sparsity of its exponential."""
    reach = mask | np.eye(mask.shape[0], dtype=bool)
    while True:
        grown = (reach.astype(int) @ reach.astype(int)) > 0
        if np.array_equal(grown, reach):
            return reach
        reach = grown


class DisturbanceObserver:
    """Low-passes the acceleration residual between ticks into a constant disturbance d̂ (6).

    The residual is the measured change of v and omega over the tick minus the model's
    trapezoidal prediction with the command that was flown, its thrust passed through the
    rotors' first-order lag (that estimate of the rotors' thrust is also the MPC's rotor
    state): an observer that took the 94 ms lag for a disturbance would, through the MPC,
    chase its own tail once a command latency adds to it. A first-order low-pass with time
    constant tau (gain h / (tau + h)) averages out measurement noise, which differencing
    amplifies by 1/h. Because the residual measures the disturbance directly, not through the
    tracking error, the estimate converges with tau whatever the controller does, so tau only
    trades noise against how long a new force shows as a position error. After a gap longer
    than one prediction step the last command may not have flown: no update, and the rotors
    are taken to have settled. The angular part is kept, by default, as the rotors' force
    acting off the body origin (teleopd.control.off_centre), so a centre of gravity's torque
    turns with the robot; [mpc] disturbance_torque "body" keeps it as one body-frame torque.
    """

    def __init__(self, model: RobotModel, cfg: MpcConfig, dt: float) -> None:
        """An observer with no estimate yet; gaps longer than dt restart the residual."""
        self.model = model
        self.estimate = np.zeros(DIST_DIM)  # world linear and body angular acceleration
        self._tau = cfg.disturbance_time_constant_s
        self._dt = dt
        self._max = np.array(
            [cfg.max_disturbance_accel_m_s2] * 3 + [cfg.max_disturbance_angular_accel_rad_s2] * 3
        )
        self._min = -self._max
        self._x = np.zeros(STATE_DIM)
        self._u = model.hover_input()  # the rotors' thrust and the servo command at _now
        self.rotor_thrust = self._u[THRUST]  # a view: the rotors' thrust (4) at the last sample
        self.rates = np.zeros(STATE_DIM)  # the model's x-dot at the last sample, that thrust
        self._now: float | None = None
        self._off_centre = (
            OffCentreTorque(model.mass * model.gravity, (model.inertia * self._max[3:]).tolist())
            if cfg.disturbance_torque == "off_centre"
            else None
        )  # None: one body-frame torque

    def reset(self) -> None:
        """Forget the estimate and the last sample."""
        self.estimate[:] = 0.0
        if self._off_centre is not None:
            self._off_centre.reset()
        self._now = None

    def skip(self) -> None:
        """Start the residual afresh at the next sample (this tick's state was unusable)."""
        self._now = None

    def rotors_at(self, flight: InFlight, now: float) -> Array:
        """The rotors' thrust (4, a new array) at now under the commands (8) in flight since
        the last sample (settled on the one acting at now after a gap); the observer is not
        changed."""
        last = self._now
        if last is None or not 0.0 <= now - last <= self._dt:
            return flight.acting(now)[THRUST].copy()
        return flight.lag(self._u[THRUST], last, now, self.model.airframe.rotor_tau, THRUST)

    def update(self, x: Array, flight: InFlight, now: float) -> None:
        """Advance the rotors under the commands (8) in flight to now, then fold the residual
        into d̂."""
        h = 0.0 if self._now is None else now - self._now
        interval = 0.0 < h <= self._dt
        self._u[THRUST] = self.rotors_at(flight, now)
        self._u[SERVO_CMD] = flight.acting(now)[SERVO_CMD]
        start = self.rates[_VW]  # this interval's start is the last one's end
        self.rates = self.model.dynamics(x, self._u)
        estimate, off_centre = self.estimate, self._off_centre
        force = [] if off_centre is None else self.model.wrench(self._u[THRUST], x[S])[:3].tolist()
        if interval:
            sample = (x[_VW] - self._x[_VW]) / h - 0.5 * (start + self.rates[_VW])
            gain = h / (self._tau + h)
            if off_centre is None:
                estimate += gain * (sample - estimate)
            else:
                estimate[:3] += gain * (sample[:3] - estimate[:3])
                off_centre.update((self.model.inertia * sample[3:]).tolist(), force, gain)
        if off_centre is not None:
            estimate[3:] = off_centre.torque(force)  # at this force, even without a new sample
            estimate[3:] /= self.model.inertia
        if interval or off_centre is not None:
            np.maximum(estimate, self._min, out=estimate)  # np.clip's, in a third
            np.minimum(estimate, self._max, out=estimate)
        self._now = now
        self._x[:] = x


class TargetMotion:
    """The target's velocity (world, m/s) and body rate (its own frame, rad/s): the feedforward.

    Finite differences of successive targets, low-passed with feedforward_time_constant_s. A
    difference over h that moved the target farther than the speed or body-rate limit allows
    in target_period_s + h is a jump (a step, a mode change), not a motion, and counts as rest:
    targets come at the mode rate (period target_period_s), slower than the control ticks that
    difference them, and a mode tick runs in the first control tick at or after its deadline,
    so one difference can hold a whole mode interval of motion, up to target_period_s + h
    (teleopd.schedule). A steady motion's differences are zero or that. After a gap longer than
    one prediction step both restart from rest; with feedforward off they stay there.
    """

    def __init__(self, cfg: MpcConfig, dt: float, target_period_s: float) -> None:
        """At rest, with no target seen yet."""
        self.velocity = np.zeros(3)
        self.rate = np.zeros(3)
        self._on = cfg.feedforward
        self._tau = cfg.feedforward_time_constant_s
        self._dt = dt
        self._target_period_s = target_period_s
        self._max_speed = cfg.max_speed_m_s
        self._max_rate = cfg.max_body_rate_rad_s
        self._p = np.zeros(3)
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self._now: float | None = None

    def reset(self) -> None:
        """Back to rest, forgetting the last target."""
        self.velocity[:] = 0.0
        self.rate[:] = 0.0
        self._now = None

    def update(self, p: Array, q: Array, now: float) -> None:
        """Fold the target (p world, q unit) at now into the velocity and body rate."""
        if self._now is None or not 0.0 < now - self._now <= self._dt:
            self.velocity[:] = 0.0
            self.rate[:] = 0.0
        elif self._on:
            h = now - self._now
            gain = h / (self._tau + h)
            speed = (p - self._p) / h
            turn = attitude_error(self._q, q) / h  # 2 vec(q_prev* q): the small rotation
            reach = (self._target_period_s + h) / h  # the most motion one difference holds
            if speed @ speed > (reach * self._max_speed) ** 2:
                speed[:] = 0.0  # a jump
            if turn @ turn > (reach * self._max_rate) ** 2:
                turn[:] = 0.0
            self.velocity += gain * (speed - self.velocity)
            self.rate += gain * (turn - self.rate)
        self._p[:] = p
        self._q[:] = q
        self._now = now


def carrot(gap: Array, limit: float) -> Array:
    """The position error gap (3) shortened to at most limit m: a far target is seen nearby."""
    length = math.sqrt(gap @ gap)
    return gap * (limit / length) if length > limit else gap


def attitude_carrot(ex: float, ey: float, ez: float, most: float) -> tuple[float, float, float]:
    """vec(e) of the attitude error e (w >= 0) turned back about its own axis to |vec(e)| <= most
    (the sine of half the largest turn): a target turned far away is seen that far, as
    ``carrot`` does for position."""
    norm = math.sqrt(ex * ex + ey * ey + ez * ez)
    if norm <= most:
        return ex, ey, ez
    scale = most / norm
    return ex * scale, ey * scale, ez * scale


def hold_input(
    model: RobotModel, allocator: Allocator, q: Array, dist: Array, thrust_floor_n: float = 0.0
) -> Allocation:
    """Static allocation of the wrench that holds attitude q still against gravity and d̂.

    Thrust and servo angle are weighed against it (the authors weigh them against an
    allocated reference too), which settles the allocation's two-dimensional null space
    instead of letting it drift. At rest at the target it is an exact equilibrium of the
    model, so the weights leave no offset; taking the current attitude, not the target's,
    keeps a large turn from pulling the servos ahead of the body. thrust_floor_n lifts rotors
    that would fall below it (``Allocator.allocate``).
    """
    # The wrench on Python floats, not numpy calls on 3-vectors (docs/performance.md#mpc).
    d0, d1, d2, d3, d4, d5 = dist.tolist()
    w, x, y, z = q.tolist()
    mass, (i0, i1, i2) = model.mass, model.inertia.tolist()
    force = rotate_f((w, -x, -y, -z), (-mass * d0, -mass * d1, mass * (model.gravity - d2)))
    torque = np.array([-i0 * d3, -i1 * d4, -i2 * d5])
    return allocator.allocate(np.array(force), torque, thrust_floor_n=thrust_floor_n)


class Mpc:
    """Pose-tracking MPC for the tiltable quadrotor (see the module docstring)."""

    def __init__(
        self, robot: RobotConfig, mpc: MpcConfig, target_period_s: float = TARGET_PERIOD_S
    ) -> None:
        """Build the model, the fixed-pattern QP and every work buffer once; targets come every
        target_period_s (the mode tick's period)."""
        self.model = RobotModel(robot)
        self.cfg = mpc
        af = self.model.airframe
        self.n = n = mpc.steps
        self.dt = mpc.horizon_s / n
        self.u_min, self.u_max = self.model.input_bounds()
        self._pd = PdController(robot)
        self._thrust_scale = af.mass * af.gravity / 4.0
        # Stage weights on z; the chart is 2 vec(qe) and the authors weigh vec(qe), hence / 4.
        self._wz = np.array(
            [mpc.w_p_xy, mpc.w_p_xy, mpc.w_p_z]
            + [mpc.w_v] * 3
            + [mpc.w_q_xy / 4.0, mpc.w_q_xy / 4.0, mpc.w_q_z / 4.0]
            + [mpc.w_omega] * 3
            + [mpc.w_servo_angle] * 4
            + [0.0] * 4  # rotor thrust: weighed as the commanded input
        )
        self._wc = mpc.w_servo_cmd_minus_angle
        self._most_turn = math.sin(0.5 * mpc.max_attitude_error_rad)  # |vec(e)| at the cap
        # Decision vector: z_1..z_N, then w_0..w_(N-1), then the slacks of steps 1..N.
        self._iw = n * NE
        self._is = n * (NE + NU)
        self.nvar = n * (NE + NU + NS)
        self._pattern()
        self._setup()
        # Per-tick state.
        self._u_bar = self.model.hover_input()
        self._lin = np.zeros(STATE_DIM)  # state the current Ad, Bd were built at
        self._lin_thrust = np.zeros(4)
        self._a_d = np.zeros((NE, NE))
        self._gamma = np.zeros((NE, NE))
        self._gamma_vw = self._gamma[:, _EVW]  # its v and omega columns (the disturbance's)
        self._drift = np.zeros(NE)
        self._c_d = np.zeros(NE)  # the affine term Gamma c of every dynamics row
        self._fresh = False  # Ad, Bd have been built at least once
        self._x_bar = np.zeros(STATE_DIM)  # the state the QP was built around
        self._rotors = np.zeros(4)  # the rotors' thrust at the build's time
        self._acting = np.zeros(INPUT_DIM)  # that thrust and the servo command
        self._lag = np.zeros(4)  # w_servo_cmd_minus_angle (a_cmd - a) at the build
        self._z0 = np.zeros(NE)  # the measured deviation from x̄ at the horizon's start
        self._deviation = np.zeros(NE)  # ... and from the build's start at the tick
        self._from = np.zeros(STATE_DIM)  # the state the build carried over the latency ...
        self._from_rotors = np.zeros(4)  # ... and the rotors' thrust then
        self._carry = np.eye(NE)  # the linearized flow over the latency, exp(A L)
        self._dist_built = np.zeros(DIST_DIM)  # the disturbance estimate the build used
        self._prepared: _Preparation | None = None
        self.observer = DisturbanceObserver(self.model, mpc, self.dt)
        self._dist = self.observer.estimate
        self.motion = TargetMotion(mpc, self.dt, target_period_s)
        self.flight = InFlight(mpc.command_latency_s, self._u_bar)

    # -- QP construction (init only) ---------------------------------------------------------

    def _z(self, k: int, entries: slice | Index = slice(0, NE)) -> Index:
        """Decision indices of error state z_k (k = 1..N), optionally some of its entries."""
        return (k - 1) * NE + np.arange(NE)[entries]

    def _w(self, k: int, entries: slice | Index = slice(0, NU)) -> Index:
        """Decision indices of input deviation w_k (k = 0..N-1), optionally some entries."""
        return self._iw + k * NU + np.arange(NU)[entries]

    def _pattern(self) -> None:
        """Fix the sparsity of Ad and Bd from the model's structure at a generic point."""
        rng = np.random.default_rng(1)
        q = rng.normal(size=4)
        x = self.model.hover_state(rng.normal(size=3), q / np.linalg.norm(q))
        x[V], x[W], x[S] = rng.normal(size=3), rng.normal(size=3), rng.uniform(-1, 1, 4)
        u = np.concatenate((rng.uniform(2.0, 9.0, 4), rng.uniform(-1, 1, 4)))
        a_e, b_e = self._jacobians(x, u, u[THRUST])
        reach = _reach(a_e != 0.0)
        self._ad_rc = np.nonzero(reach)
        self._bd_rc = np.nonzero((reach.astype(int) @ (b_e != 0.0)) > 0)

    def _jacobians(self, x: Array, u: Array, thrust: Array) -> tuple[Array, Array]:
        """QP error-state A (20, 20) and B (20, 8) at state x, rotor thrust (4) and input u.

        The model's error-state Jacobians taken at the rotors' thrust, their thrust columns
        moved from B onto the rotor states, which lag the commanded thrust.
        """
        a_e, b_e = self.model.error_jacobians(x, np.concatenate((thrust, u[SERVO_CMD])))
        lag = np.eye(4) / self.model.airframe.rotor_tau
        a_mat, b_mat = np.zeros((NE, NE)), np.zeros((NE, NU))
        a_mat[:ERROR_DIM, :ERROR_DIM] = a_e
        a_mat[:ERROR_DIM, ET] = b_e[:, THRUST]
        a_mat[ET, ET] = -lag
        b_mat[:ERROR_DIM, SERVO_CMD] = b_e[:, SERVO_CMD]
        b_mat[ET, THRUST] = lag
        return a_mat, b_mat

    def _setup(self) -> None:
        """Assemble P and A with scipy.sparse, map the varying entries, and set OSQP up."""
        n, cfg = self.n, self.cfg
        servo = np.arange(12, 16)
        cost = _Triplets()  # 0.5 X' P X + q' X, upper triangle
        for k in range(1, n + 1):
            diag = self._wz.copy()
            if k < n:
                diag[servo] += self._wc  # (a_cmd,k - a_k)^2 also weighs a_k
            cost.add(self._z(k), self._z(k), diag)
        for k in range(n):
            cost.add(self._w(k), self._w(k), np.array([cfg.w_thrust] * 4 + [self._wc] * 4))
            if k >= 1:
                cost.add(self._z(k, servo), self._w(k, SERVO_CMD), np.array(-self._wc))
        slacks = self._is + np.arange(n * NS)
        cost.add(slacks, slacks, np.array(cfg.w_slack_quadratic))
        p_mat, _ = cost.csc((self.nvar, self.nvar))

        # Rows: dynamics (16 N), input bounds (8 N), soft v and omega (12 N), slacks >= 0 (2 N).
        cons = _Triplets()
        (ad_r, ad_c), (bd_r, bd_c) = self._ad_rc, self._bd_rc
        n_ad, n_bd = len(ad_r), len(bd_r)
        for k in range(n):  # z_(k+1) - Ad z_k - Bd w_k = cd
            row = k * NE
            cons.add(row + np.arange(NE), self._z(k + 1), np.array(1.0))
            if k >= 1:
                tags = (k - 1) * n_ad + np.arange(n_ad)
                cons.add(row + ad_r, self._z(k, ad_c), np.array(1.0), tags)
            tags = (n - 1) * n_ad + k * n_bd + np.arange(n_bd)
            cons.add(row + bd_r, self._w(k, bd_c), np.array(1.0), tags)
        row = n * NE
        cons.add(row + np.arange(n * NU), self._iw + np.arange(n * NU), np.array(1.0))
        row = n * (NE + NU)
        sides = np.array([-1.0] * 3 + [1.0] * 3)  # z - s <= hi, then z + s >= lo
        for k in range(1, n + 1):
            for g, block in enumerate((EV, EW)):
                rows = row + (k - 1) * 12 + g * 6 + np.arange(6)
                cons.add(rows, np.tile(self._z(k, block), 2), np.array(1.0))
                cons.add(rows, np.full(6, self._is + (k - 1) * NS + g), sides)
        row += 12 * n
        cons.add(row + np.arange(n * NS), slacks, np.array(1.0))
        self.ncon = row + n * NS
        a_mat, slots = cons.csc((self.ncon, self.nvar))
        self._ax = a_mat.data.copy()
        self._ax_ad = slots[: (n - 1) * n_ad].reshape(n - 1, n_ad)
        self._ax_bd = slots[(n - 1) * n_ad :].reshape(n, n_bd)

        # Vectors: fixed entries set here, the rest rewritten every tick through these views.
        self._q = np.zeros(self.nvar)
        self._l = np.zeros(self.ncon)
        self._u = np.zeros(self.ncon)
        self._q[slacks] = cfg.w_slack_linear
        self._q_z = self._q[: n * NE].reshape(n, NE)
        self._q_w = self._q[self._iw : self._is].reshape(n, NU)
        r_in, r_soft = n * NE, n * (NE + NU)
        self._l_dyn = self._l[:r_in].reshape(n, NE)
        self._u_dyn = self._u[:r_in].reshape(n, NE)
        self._l_in = self._l[r_in:r_soft].reshape(n, NU)
        self._u_in = self._u[r_in:r_soft].reshape(n, NU)
        self._l_soft = self._l[r_soft:row].reshape(n, 2, 2, 3)  # step, v|omega, side, axis
        self._u_soft = self._u[r_soft:row].reshape(n, 2, 2, 3)
        self._l_soft[:, :, 0] = -np.inf
        self._u_soft[:, :, 1] = np.inf
        self._u[row:] = np.inf
        self._limits = np.array([[cfg.max_speed_m_s], [cfg.max_body_rate_rad_s]])
        self._ref = np.zeros(NE)  # z the stages are weighed against at t = 0 ...
        self._ref_rate = np.zeros(NE)  # ... and its rate over the horizon (p and dtheta)
        # Time of z_1..z_N from the tick: the horizon starts once the command acts.
        self._stage_t = cfg.command_latency_s + self.dt * np.arange(1.0, n + 1.0)[:, None]
        self._solver = QpSolver(
            p_mat,
            self._q,
            a_mat,
            self._l,
            self._u,
            verbose=False,
            eps_abs=cfg.osqp_eps_abs,
            eps_rel=cfg.osqp_eps_rel,
            max_iter=cfg.osqp_max_iter,
            polishing=False,
            adaptive_rho=True,
            check_dualgap=False,
            check_termination=2,
            alpha=1.0,
            warm_starting=True,
            time_limit=cfg.time_budget_ms * 1e-3,
        )

    # -- per tick ------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the last command and the disturbance estimate (e.g. after a failsafe)."""
        self._u_bar = self.model.hover_input()
        self.observer.reset()
        self.motion.reset()
        self.flight.reset(self._u_bar)
        self._prepared = None

    def prepare(
        self,
        x: Array,
        target_p: Array,
        target_q: Array,
        at: float,
        feedforward: bool = True,
    ) -> bool:
        """Build the QP of the tick expected at `at` around x (17), the state predicted for then.

        The preparation phase of a real-time iteration: everything but the measurement is
        written now, between ticks, so that the tick (``step`` with the same target and
        feedforward, within ``PREPARED_WITHIN_S`` of at) only adds the measured deviation from
        x and solves. False (nothing prepared) if x or the target is unusable, or OSQP refused
        the refreshed dynamics.
        """
        x_bar, target_p, target_q = _arguments(x, target_p, target_q)
        self._prepared = None
        unit_q = _normalised(x_bar, target_p, target_q)
        if unit_q is None:
            return False
        target_q = unit_q
        if not feedforward:
            self.motion.reset()
        self.motion.update(target_p, target_q, at)
        try:
            self._build(x_bar, target_p, target_q, at)
        except osqp.OSQPException:
            return False  # OSQP refused the new dynamics: the tick builds (and retries) its own
        self._prepared = _Preparation(at, target_p.copy(), target_q, feedforward)
        return True

    def step(
        self,
        x: Array,
        target_p: Array,
        target_q: Array,
        now: float,
        feedforward: bool = True,
        overrun: bool = False,
    ) -> MpcResult:
        """Command for measured state x (17) to track target_p (3) world and target_q (4) at now.

        A matching preparation (``prepare``) leaves only the measured deviation to add and the
        QP to solve; otherwise, or if x strayed past relinearize_tolerance from the state the
        preparation started from, the whole QP is built here around x.
        overrun True judges this tick over its time budget whatever the solve took (it solves
        as always, then the fallback flies): a replay repeats the daemon clock's verdict so.
        feedforward False treats the target as at rest this tick: for targets defined relative
        to the robot itself (Cartesian mode's p_B + Δd·d̂), whose motion is the robot's own, so
        feeding it forward would be positive feedback and run the robot away.

        Never returns a non-finite or out-of-limit command: a state or target that is not
        finite, a solver error, a status other than solved, or a tick longer than
        time_budget_ms hands the tick to the PD fallback and sets the fault. Raises ValueError
        only for wrongly shaped arguments, which are programming errors.
        """
        start = time.perf_counter()
        x_meas, target_p, target_q = _arguments(x, target_p, target_q)
        prepared, self._prepared = self._prepared, None
        n = self.n
        status, iterations, relinearized = "invalid input", 0, False
        fault: str | None = MPC_FAILED
        x_lin, z_start = x_meas, self._z0[:ERROR_DIM]
        used = False
        unit_q = _normalised(x_meas, target_p, target_q)
        if unit_q is not None:
            target_q = unit_q
            try:
                self.observer.update(x_meas, self.flight, now)  # also the rotors' thrust at now
                self.flight.forget(now)
                used = (
                    prepared is not None
                    and prepared.matches(target_p, target_q, now, feedforward)
                    and not self._strayed(x_meas, self.observer.rotor_thrust)
                )
                if used:
                    self._feed_back(x_meas, self.observer.rotor_thrust)
                else:
                    if not feedforward:
                        self.motion.reset()
                    if prepared is None:  # a stale preparation has already moved the target on
                        self.motion.update(target_p, target_q, now)
                    relinearized = self._build(x_meas, target_p, target_q, now)
                x_lin, z_start = self._x_bar.copy(), self._z0[:ERROR_DIM].copy()
                self._solver.update(self._q, self._l, self._u)
                result = self._solver.solve()
            except (osqp.OSQPException, ValueError) as error:
                status = f"solver error {error!r}"
            else:
                status, iterations = result.status, result.iterations
                fault = self._judge(result.status_val, result.x, start, overrun)
        else:
            self.observer.skip()
        if fault is None:
            sol = result.x  # an array of its own (the plan keeps views of it)
            z = sol[: n * NE].reshape(n, NE)[:, :ERROR_DIM]
            w = sol[self._iw : self._is].reshape(n, NU)
            plan_u = self._u_bar
            u = self._within_limits(plan_u + w[0])
        else:
            u = self._within_limits(self._fallback(x_meas, target_p, target_q))
        if not all_finite(u):
            u, fault = self.model.hover_input(), MPC_FAILED
        plan = (
            Plan(self.model, x_lin, z_start, plan_u, n, z, w)
            if fault is None
            else Plan(self.model, x_meas, z_start, u, n, None, None)
        )
        self._u_bar = u
        self.flight.sent(now, u)
        return MpcResult(
            thrust=u[THRUST].copy(),
            servo_cmd=u[SERVO_CMD].copy(),
            solve_ms=(time.perf_counter() - start) * 1e3,
            status=status,
            fault=fault,
            plan=plan,
            disturbance=self._dist.copy(),
            iterations=iterations,
            relinearized=relinearized,
            prepared=used,
        )

    def _build(self, x_bar: Array, target_p: Array, target_q: Array, at: float) -> bool:
        """Write the QP data for the tick at `at` around x̄, the state x_bar then carried over
        the command latency, z_0 = 0 (and, if stale, refresh the dynamics values in the solver;
        the vectors are handed over at the tick); True if refreshed.

        The target's motion (``self.motion``) must already include target at at.
        """
        u_bar, drift = self._u_bar, self._drift
        rotors = self.observer.rotors_at(self.flight, at)
        self._from[:] = x_bar
        self._from_rotors[:] = rotors
        self._z0[:] = 0.0
        x_bar, rotors = self._ahead(x_bar, rotors, at)
        thrust = self._rotors
        thrust[:] = rotors
        self._acting[THRUST] = thrust
        self._acting[SERVO_CMD] = u_bar[SERVO_CMD]
        drift[:ERROR_DIM] = self.model.error_rate(x_bar, self.model.dynamics(x_bar, self._acting))
        drift[_EVW] += self._dist
        self._dist_built[:] = self._dist
        drift[ET] = self.model.rotor_rates(thrust, u_bar)
        refresh = self._stale(x_bar, thrust)
        if refresh:
            self._relinearize(x_bar, thrust)
        np.dot(self._gamma, drift, out=self._c_d)
        self._l_dyn[:] = self._c_d
        self._u_dyn[:] = self._c_d
        np.subtract(self.u_min, u_bar, out=self._l_in[0])
        np.subtract(self.u_max, u_bar, out=self._u_in[0])
        self._l_in[1:] = self._l_in[0]
        self._u_in[1:] = self._u_in[0]
        rates = x_bar[_VW].reshape(2, 3)
        self._u_soft[:, :, 0] = self._limits - rates
        self._l_soft[:, :, 1] = -self._limits - rates
        hold = hold_input(
            self.model, self._pd.allocator, x_bar[Q], self._dist, self.cfg.hold_thrust_floor_n
        )
        self._reference(x_bar, target_p, target_q, self._servo_reference(x_bar, hold))
        np.multiply(self._stage_t, self._ref_rate, out=self._q_z)
        self._q_z += self._ref
        self._q_z *= -self._wz
        lag = self._lag
        np.subtract(u_bar[SERVO_CMD], x_bar[S], out=lag)
        lag *= self._wc  # weighed (a_cmd - a) at w = z = 0
        self._q_z[:-1, ES] -= lag
        self._q_w[:, 4:] = lag
        self._q_w[:, :4] = self.cfg.w_thrust * (u_bar[THRUST] - hold.thrust)
        self._x_bar[:] = x_bar
        return refresh

    def _servo_reference(self, x_bar: Array, hold: Allocation) -> Array:
        """The servo angles the stages are weighed against: the hold's, a lifted rotor's seen
        low_thrust_servo_pull times as far from its measured angle (the way the reference turns
        it, within the servo range: never wrapped)."""
        if not any(hold.lifted):
            return hold.servo
        servo, pull = hold.servo.copy(), self.cfg.low_thrust_servo_pull
        measured = x_bar[S]
        for i, lifted in enumerate(hold.lifted):
            if lifted:
                servo[i] = measured[i] + pull * (servo[i] - measured[i])
        return servo

    def _reference(self, x_bar: Array, target_p: Array, target_q: Array, servo: Array) -> None:
        """Write the stages' reference z at t = 0 (self._ref) and its rate over the horizon
        (self._ref_rate): the target, moving on at its own velocity and body rate, in the chart
        around x̄, and the servo angles that hold the attitude.

        In that chart the target sits at 2 vec(e), e = q̄* ∘ q_target (w >= 0 side), moving at
        e_w omega + vec(e) × omega, and its body rate reads R(e) omega in x̄'s frame. Written
        on Python floats, not numpy calls on 3- and 4-vectors (docs/performance.md#mpc).
        """
        state = x_bar.tolist()
        vx, vy, vz = state[V]
        qw, qx, qy, qz = state[Q]
        wx, wy, wz = state[W]
        a0, a1, a2, a3 = state[S]
        s0, s1, s2, s3 = servo.tolist()
        ox, oy, oz = self.motion.rate.tolist()
        mx, my, mz = self.motion.velocity.tolist()
        gx, gy, gz = carrot(target_p - x_bar[P], self.cfg.max_position_error_m).tolist()
        ew, ex, ey, ez = quat_mul_f((qw, -qx, -qy, -qz), target_q.tolist())  # e = q̄* ∘ q_target
        if math.copysign(1.0, ew) < 0.0:
            ew, ex, ey, ez = -ew, -ex, -ey, -ez
        rx, ry, rz = rotate_f((ew, ex, ey, ez), (ox, oy, oz))
        cx, cy, cz = attitude_carrot(ex, ey, ez, self._most_turn)
        self._ref[:ES.stop] = [
            gx, gy, gz,
            mx - vx, my - vy, mz - vz,
            2.0 * cx, 2.0 * cy, 2.0 * cz,
            rx - wx, ry - wy, rz - wz,
            s0 - a0, s1 - a1, s2 - a2, s3 - a3,
        ]  # fmt: skip
        self._ref_rate[:EW.start] = [
            mx, my, mz,
            0.0, 0.0, 0.0,
            ew * ox + (ey * oz - ez * oy),
            ew * oy + (ez * ox - ex * oz),
            ew * oz + (ex * oy - ey * ox),
        ]  # fmt: skip

    def _ahead(self, x: Array, thrust: Array, at: float) -> tuple[Array, Array]:
        """State x (17) and the rotors' thrust (4) at at, carried over the command latency
        under the commands in flight: where the horizon starts (teleopd.control.latency)."""
        if self.flight.latency_s == 0.0:
            return x, thrust
        return predict(self.model, x, thrust, self._dist, self.flight, at)

    def _feed_back(self, x: Array, thrust: Array) -> None:
        """Start the prepared QP from measured x and the rotors' thrust (the observer's): their
        deviation from what the build started from, carried over the command latency by the
        linearized flow (exp(A L); the identity without latency), is z_0, which enters the
        first dynamics row as Ad z_0 and the first servo-lag term as (a_cmd - a_0); the
        observer's newest estimate corrects Gamma c.
        """
        z0, deviation = self._z0, self._deviation
        deviation[:ERROR_DIM] = self.model.local(self._from, x)
        np.subtract(thrust, self._from_rotors, out=deviation[ET])
        np.dot(self._carry, deviation, out=z0)  # the identity carries exactly
        c_d = self._c_d + self._gamma_vw @ (self._dist - self._dist_built)
        self._l_dyn[:] = c_d
        self._u_dyn[:] = c_d
        row = c_d + self._a_d @ z0
        self._l_dyn[0] = row
        self._u_dyn[0] = row
        self._q_w[0, 4:] = self._lag - self._wc * z0[ES]

    def _stale(self, x_bar: Array, thrust: Array) -> bool:
        """True if the linearization point moved past relinearize_tolerance since the refresh."""
        return not self._fresh or self._moved(self._lin, self._lin_thrust, x_bar, thrust)

    def _strayed(self, x: Array, thrust: Array) -> bool:
        """True if measured x and the rotors' thrust are past relinearize_tolerance from the
        state the preparation started from: the tick then builds its own QP."""
        return self._moved(self._from, self._from_rotors, x, thrust)

    def _moved(self, x_a: Array, thrust_a: Array, x_b: Array, thrust_b: Array) -> bool:
        """True if state and rotors' thrust b are past relinearize_tolerance from a.

        The measures are radians of attitude and of any servo, any thrust change relative to
        the hover thrust, and any body-rate change times the step: each is roughly the relative
        change it makes in Ad and Bd, and past it the linear model around a no longer holds.
        """
        tx, ty, tz = attitude_error(x_a[Q], x_b[Q]).tolist()
        change = np.abs(x_b - x_a).tolist()  # one call, not three (performance.md#mpc)
        moved = max(
            math.sqrt(tx * tx + ty * ty + tz * tz),
            max(change[S]),
            max(np.abs(thrust_b - thrust_a).tolist()) / self._thrust_scale,
            max(change[W]) * self.dt,
        )
        return moved > self.cfg.relinearize_tolerance

    def _relinearize(self, x_bar: Array, thrust: Array) -> None:
        """Rebuild Ad, Bd and Gamma at (x̄, ū, the rotors' thrust) into the constraint values
        and hand them to OSQP (its KKT refactorization; the vectors go in at the tick)."""
        a_e, b_e = self._jacobians(x_bar, self._u_bar, thrust)
        self._a_d, self._gamma = discretize(a_e, self.dt)
        if self.flight.latency_s > 0.0:
            self._carry = expm(a_e * self.flight.latency_s)
        self._gamma_vw = self._gamma[:, _EVW]
        b_d = self._gamma @ b_e
        self._ax[self._ax_ad] = -self._a_d[self._ad_rc]
        self._ax[self._ax_bd] = -b_d[self._bd_rc]
        self._fresh = False  # until OSQP has taken them: if it refuses, the next build retries
        self._solver.update_a(self._ax)
        self._lin[:] = x_bar
        self._lin_thrust[:] = thrust
        self._fresh = True

    def _judge(self, status_val: int, sol: Array, start: float, overrun: bool) -> str | None:
        """This tick's fault: the solve overran the time budget or did not converge, or None."""
        if (
            overrun
            or status_val == TIME_LIMIT_VAL
            or (time.perf_counter() - start) * 1e3 > self.cfg.time_budget_ms
        ):
            return MPC_OVERRUN
        if status_val not in _ACCEPTED or not math.isfinite(float(sol.sum())):
            return MPC_FAILED
        return None

    def _within_limits(self, u: Array) -> Array:
        """u (8) clipped to the input bounds in place, NaN kept: np.clip's result in less than
        half its time (docs/performance.md#mpc)."""
        np.maximum(u, self.u_min, out=u)
        return np.minimum(u, self.u_max, out=u)

    def _fallback(self, x: Array, target_p: Array, target_q: Array) -> Array:
        """The cascaded PD controller with static allocation: what flies when the QP cannot."""
        cmd = self._pd.command(x[P], x[V], x[Q], x[W], target_p, target_q)
        return np.concatenate((cmd.thrust, cmd.servo))


def _arguments(x: Array, target_p: Array, target_q: Array) -> tuple[Array, Array, Array]:
    """State (a copy), target position and attitude as float arrays; ValueError if misshapen."""
    x_bar = np.array(x, dtype=float)
    target_p = np.asarray(target_p, dtype=float)
    target_q = np.asarray(target_q, dtype=float)
    if x_bar.shape != (STATE_DIM,) or target_p.shape != (3,) or target_q.shape != (4,):
        raise ValueError("x, target_p and target_q must have shapes (17,), (3,) and (4,)")
    return x_bar, target_p, target_q


def _normalised(x: Array, target_p: Array, target_q: Array) -> Array | None:
    """If state and target are finite and hold quaternions that can be normalised: x's
    normalised in place and target_q's unit copy returned; else None."""
    # On Python floats (docs/performance.md#mpc). One sum is finite only if every term is (finite
    # values so huge that it overflows are unusable too).
    state, target = x.tolist(), target_q.tolist()
    if not math.isfinite(sum(state) + sum(target_p.tolist()) + sum(target)):
        return None
    qw, qx, qy, qz = state[6:10]
    tw, tx, ty, tz = target
    q_sq, target_sq = qw * qw + qx * qx + qy * qy + qz * qz, tw * tw + tx * tx + ty * ty + tz * tz
    if not (q_sq > 0.25 and target_sq > 0.25):
        return None
    x[Q] /= math.sqrt(q_sq)
    length = math.sqrt(target_sq)
    return np.array([tw / length, tx / length, ty / length, tz / length])
