"""Rigid-body model of the tiltable quadrotor with first-order servos: dynamics, Jacobians, RK4.

State x (17) = [p (3) world, v (3) world, q (4) body->world (w, x, y, z), omega (3) body,
a (4) servo angles]; input u (8) = [T (4) rotor thrusts N, a_cmd (4) servo commands rad].
An optional disturbance d (6) = [world linear acceleration (3), body angular acceleration (3)]
is added to v-dot and omega-dot (what the MPC's disturbance observer estimates). The dynamics
are written once (``RobotModel.rates``) against a few backend operations (``Ops``), so numpy and
the CasADi reference NMPC evaluate the same definition.

The MPC works in a 16-dim error state z = x ⊟ x̄ around a linearization point x̄ (plus the
rotors' thrust, ``rotor_rates``, as four more prediction states): additive in p, v, omega, a
and ``dtheta = 2 vec(q̄* ∘ q)`` for the attitude. That chart is linear in q, so the error-state
Jacobians are exact projections of the full ones, ``Ae = Ginv A G`` and ``Be = Ginv B``. Its
size is ``2 sin(phi/2)``: one-to-one over the hemisphere w >= 0, so a 90° attitude is an
ordinary point (1.41) with no singularity, unlike Euler angles.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from teleopd.config import RobotConfig
from teleopd.control.airframe import Airframe, Array
from teleopd.geometry import quat_mul_f, quat_to_matrix

STATE_DIM = 17
INPUT_DIM = 8
ERROR_DIM = 16
DIST_DIM = 6

# Slices of the full state x.
P = slice(0, 3)
V = slice(3, 6)
Q = slice(6, 10)
W = slice(10, 13)
S = slice(13, 17)
_DISTURBED_ROWS = (*range(V.start, V.stop), *range(W.start, W.stop))  # where d adds to x-dot
# Slices of the input u.
THRUST = slice(0, 4)
SERVO_CMD = slice(4, 8)
# Slices of the error state z (p, v, dtheta, omega, a).
EP = slice(0, 3)
EV = slice(3, 6)
ETH = slice(6, 9)
EW = slice(9, 12)
ES = slice(12, 16)

# Entries of a 17-vector that line up with the 16 error entries; slots 6:9 (attitude) are then
# overwritten, since q's four entries carry three error entries.
_ERROR_ROWS = np.r_[0:9, 10:17]
_EXPM_ORDER = 8  # Taylor terms after scaling to norm <= 1/2: truncation below 1e-9


Vec = Any
"""A numpy array or a CasADi column (SX or MX): what RobotModel.rates computes with."""


@dataclass(frozen=True)
class Ops:
    """The backend of RobotModel.rates, which is written in scalars so numpy and CasADi share it.

    Scalar arithmetic serves both: Python floats are 3-5x faster than numpy's calls on 3- and
    4-vectors, and CasADi SX scalars build the same expression.
    """

    cos: Callable[[Vec], Vec]  # of one scalar
    sin: Callable[[Vec], Vec]
    split: Callable[[Vec], Sequence[Vec]]  # a vector into its scalars
    stack: Callable[[Sequence[Vec]], Vec]  # scalars into one vector, in order


def _as_is(v: Vec) -> Vec:
    """A list of floats is already its scalars (FLOAT_OPS's split and stack)."""
    return v


FLOAT_OPS = Ops(math.cos, math.sin, _as_is, _as_is)
"""Ops of lists of Python floats: RobotModel.dynamics and step compute on these."""


def skew(v: Array) -> Array:
    """Cross-product matrix [v]x, so that skew(v) @ w == cross(v, w)."""
    x, y, z = v.tolist()
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def quat_left_vec(q: Array) -> Array:
    """(4, 3) matrix L with q ∘ (0, w) == L @ w (the vector columns of left multiplication)."""
    qw, qx, qy, qz = q.tolist()  # floats: faster than indexing the array (performance.md)
    return np.array([[-qx, -qy, -qz], [qw, -qz, qy], [qz, qw, -qx], [-qy, qx, qw]])


def _quat_right_pure(w: Array) -> Array:
    """(4, 4) matrix M with q ∘ (0, w) == M @ q (right multiplication by a pure quaternion)."""
    wx, wy, wz = w.tolist()
    return np.array(
        [[0.0, -wx, -wy, -wz], [wx, 0.0, wz, -wy], [wy, -wz, 0.0, wx], [wz, wy, -wx, 0.0]]
    )


def _rotate_jacobian(q: Array, f: Array) -> Array:
    """(3, 4) derivative of quat_to_matrix(q) @ f, whose form is I + 2w[u]x + 2[u]x², w.r.t. q.

    Columns: d/dw = 2 u x f and d/du = 2 ((u.f) I + u f' - 2 f u' - w [f]x), written out in
    scalars because numpy's per-call overhead dominates at this size.
    """
    w, x, y, z = q.tolist()
    fx, fy, fz = f.tolist()
    d = x * fx + y * fy + z * fz
    return 2.0 * np.array(
        [
            [
                y * fz - z * fy,
                d - x * fx,
                x * fy - 2.0 * fx * y + w * fz,
                x * fz - 2.0 * fx * z - w * fy,
            ],
            [
                z * fx - x * fz,
                y * fx - 2.0 * fy * x - w * fz,
                d - y * fy,
                y * fz - 2.0 * fy * z + w * fx,
            ],
            [
                x * fy - y * fx,
                z * fx - 2.0 * fz * x + w * fy,
                z * fy - 2.0 * fz * y - w * fx,
                d - z * fz,
            ],
        ]
    )


def attitude_error(q_bar: Array, q: Array) -> Array:
    """The attitude chart dtheta = 2 vec(q̄* ∘ q) (3,), body frame of q̄, on the w >= 0 side."""
    # On Python floats, through geometry's quat_mul_f (docs/performance.md#model).
    bw, bx, by, bz = q_bar.tolist()
    w, x, y, z = quat_mul_f((bw, -bx, -by, -bz), q.tolist())
    two = math.copysign(2.0, w)
    return np.array([two * x, two * y, two * z])


class RobotModel:
    """Continuous dynamics f(x, u, d), analytic Jacobians, error-state charts and an RK4 step."""

    def __init__(self, robot: RobotConfig) -> None:
        """Sample Airframe.wrench into per-rotor cos/sin columns and build the chart matrices."""
        self.airframe = af = Airframe.from_config(robot)
        self.mass = af.mass
        self.gravity = af.gravity
        self.inertia = af.inertia
        self.servo_tau = af.servo_tau
        # Rotor i's thrust direction is cos(a) z + sin(a) t_i, so its wrench per newton is
        # cos(a) Wz[:, i] + sin(a) Wt[:, i]: two columns taken from Airframe.wrench itself, which
        # makes the hot path a 6x4 product instead of two np.cross calls.
        self._wz = np.empty((6, 4))
        self._wt = np.empty((6, 4))
        for i, one in enumerate(np.eye(4)):
            self._wz[:, i] = np.concatenate(af.wrench(one, np.zeros(4)))
            self._wt[:, i] = np.concatenate(af.wrench(one, 0.5 * math.pi * one))
        # The same as rows of Python floats, [Wz Wt] (6, 8), with the inertia: what rates uses.
        self._wrench_rows = tuple(map(tuple, np.hstack((self._wz, self._wt)).tolist()))
        self._inertia = tuple(self.inertia.tolist())
        # The constant parts of A and B: p-dot = v and the servo lag.
        self._inv_inertia = 1.0 / self.inertia[:, None]
        self._a_const = np.zeros((STATE_DIM, STATE_DIM))
        self._a_const[P, V] = np.eye(3)
        self._a_const[S, S] = -np.eye(4) / self.servo_tau
        self._b_const = np.zeros((STATE_DIM, INPUT_DIM))
        self._b_const[S, SERVO_CMD] = np.eye(4) / self.servo_tau
        # Error-state charts dx = G dz and dz = Ginv dx at z = 0; only the q blocks vary.
        self._g = np.zeros((STATE_DIM, ERROR_DIM))
        self._g_inv = np.zeros((ERROR_DIM, STATE_DIM))
        for rows, cols in ((P, EP), (V, EV), (W, EW), (S, ES)):
            self._g[rows, cols] = np.eye(rows.stop - rows.start)
            self._g_inv[cols, rows] = np.eye(rows.stop - rows.start)

    def input_bounds(self) -> tuple[Array, Array]:
        """Lower and upper bounds (8) of u: the thrust range, then the servo range."""
        af = self.airframe
        low = np.array([af.thrust_min] * 4 + [af.servo_min] * 4)
        return low, np.array([af.thrust_max] * 4 + [af.servo_max] * 4)

    def hover_input(self) -> Array:
        """Static hover allocation: each rotor carries mg/4 straight up, servos at zero."""
        thrust = np.full(4, self.mass * self.gravity / 4.0)
        return np.concatenate((thrust, np.zeros(4)))

    def hover_state(self, p: Array, q: Array | None = None) -> Array:
        """State at rest at position p and attitude q (level if None), servos at zero."""
        x = np.zeros(STATE_DIM)
        x[P] = p
        x[Q] = (1.0, 0.0, 0.0, 0.0) if q is None else q
        return x

    def wrench(self, thrust: Array, servo: Array) -> Array:
        """Body [force (3), torque (3)] of thrusts (4) at servo angles (4), as Airframe.wrench."""
        return np.array(self._body_wrench(FLOAT_OPS, thrust.tolist(), servo.tolist()))

    def _body_wrench(self, ops: Ops, thrust: Sequence[Vec], servo: Sequence[Vec]) -> list[Vec]:
        """The body wrench [Wz Wt] [T cos(a), T sin(a)] (6) with ops' backend.

        Each 4-term sum is paired as OpenBLAS pairs numpy's 6x4 product, so on floats it equals
        that product to the bit (else to rounding).
        """
        t0, t1, t2, t3 = thrust
        a0, a1, a2, a3 = servo
        cos, sin = ops.cos, ops.sin
        z0, z1, z2, z3 = t0 * cos(a0), t1 * cos(a1), t2 * cos(a2), t3 * cos(a3)
        s0, s1, s2, s3 = t0 * sin(a0), t1 * sin(a1), t2 * sin(a2), t3 * sin(a3)
        return [
            ((r0 * z0 + r2 * z2) + (r1 * z1 + r3 * z3))
            + ((r4 * s0 + r6 * s2) + (r5 * s1 + r7 * s3))
            for r0, r1, r2, r3, r4, r5, r6, r7 in self._wrench_rows
        ]

    def rates(self, ops: Ops, x: Vec, u: Vec) -> Vec:
        """x-dot (17) for state x and input u, with ops' backend (Python floats or CasADi).

        The one definition of the dynamics: RobotModel.dynamics and step evaluate it on Python
        floats (FLOAT_OPS: docs/performance.md#model) and the reference NMPC on CasADi columns.
        Rotation and quaternion rate are written with cross products, R(q) f = f + q_w k +
        vec(q) × k with k = 2 vec(q) × f.
        """
        _, _, _, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, a0, a1, a2, a3 = ops.split(x)
        t0, t1, t2, t3, c0, c1, c2, c3 = ops.split(u)
        fx, fy, fz, mx, my, mz = self._body_wrench(ops, (t0, t1, t2, t3), (a0, a1, a2, a3))
        kx, ky, kz = 2.0 * (qy * fz - qz * fy), 2.0 * (qz * fx - qx * fz), 2.0 * (qx * fy - qy * fx)
        m, (jx, jy, jz), tau = self.mass, self._inertia, self.servo_tau
        hx, hy, hz = jx * wx, jy * wy, jz * wz  # the angular momentum
        return ops.stack(
            [
                vx,
                vy,
                vz,
                (fx + qw * kx + (qy * kz - qz * ky)) / m,
                (fy + qw * ky + (qz * kx - qx * kz)) / m,
                (fz + qw * kz + (qx * ky - qy * kx)) / m - self.gravity,
                -0.5 * (qx * wx + qy * wy + qz * wz),
                0.5 * (qw * wx + (qy * wz - qz * wy)),
                0.5 * (qw * wy + (qz * wx - qx * wz)),
                0.5 * (qw * wz + (qx * wy - qy * wx)),
                (mx - (wy * hz - wz * hy)) / jx,
                (my - (wz * hx - wx * hz)) / jy,
                (mz - (wx * hy - wy * hx)) / jz,
                (c0 - a0) / tau,
                (c1 - a1) / tau,
                (c2 - a2) / tau,
                (c3 - a3) / tau,
            ]
        )

    def rotor_rates(self, thrust: Vec, u: Vec) -> Vec:
        """Rotor thrust rates (4): each rotor's thrust lags its command u[THRUST] first-order.

        Not part of x: the MPCs carry the rotors' thrust as extra prediction states, the
        plant's rotors being 94 ms slow.
        """
        return (u[THRUST] - thrust) / self.airframe.rotor_tau

    def dynamics(self, x: Array, u: Array, d: Array | None = None) -> Array:
        """x-dot (17) for state x, input u and optional disturbance accelerations d (6)."""
        return np.array(self._rates_f(x.tolist(), u.tolist(), None if d is None else d.tolist()))

    def _rates_f(self, x: list[float], u: list[float], d: list[float] | None) -> list[float]:
        """x-dot (17) as dynamics, on lists of floats (d: the disturbance accelerations)."""
        xdot: list[float] = self.rates(FLOAT_OPS, x, u)
        if d is not None:
            for row, value in zip(_DISTURBED_ROWS, d, strict=True):
                xdot[row] += value
        return xdot

    def jacobians(self, x: Array, u: Array) -> tuple[Array, Array]:
        """Analytic A = df/dx (17, 17) and B = df/du (17, 8) at (x, u)."""
        q, w, a, thrust = x[Q], x[W], x[S], u[THRUST]
        cos_a, sin_a = np.cos(a), np.sin(a)
        per_newton = self._wz * cos_a + self._wt * sin_a  # (6, 4) wrench per N of each rotor
        per_radian = (self._wt * cos_a - self._wz * sin_a) * thrust  # (6, 4) per rad of tilt
        rot_m = quat_to_matrix(q) / self.mass
        a_mat = self._a_const.copy()
        a_mat[V, Q] = _rotate_jacobian(q, per_newton[:3] @ thrust) / self.mass
        a_mat[V, S] = rot_m @ per_radian[:3]
        a_mat[Q, Q] = 0.5 * _quat_right_pure(w)
        a_mat[Q, W] = 0.5 * quat_left_vec(q)
        a_mat[W, W] = (skew(self.inertia * w) - skew(w) * self.inertia) * self._inv_inertia
        a_mat[W, S] = per_radian[3:] * self._inv_inertia
        b_mat = self._b_const.copy()
        b_mat[V, THRUST] = rot_m @ per_newton[:3]
        b_mat[W, THRUST] = per_newton[3:] * self._inv_inertia
        return a_mat, b_mat

    def error_jacobians(self, x: Array, u: Array) -> tuple[Array, Array]:
        """Error-state Ae = Ginv A G (16, 16) and Be = Ginv B (16, 8) at z = 0."""
        a_mat, b_mat = self.jacobians(x, u)
        lq = quat_left_vec(x[Q])
        self._g[Q, ETH] = 0.5 * lq
        self._g_inv[ETH, Q] = 2.0 * lq.T
        return self._g_inv @ a_mat @ self._g, self._g_inv @ b_mat

    def error_rate(self, x: Array, xdot: Array) -> Array:
        """Error-state rate Ginv xdot (16) at z = 0 of x-dot (17) at x: dtheta moves at omega."""
        rate = xdot[_ERROR_ROWS]
        rate[ETH] = x[W]
        return rate

    def local(self, x_bar: Array, x: Array) -> Array:
        """Error state z = x ⊟ x̄ (16) of state x around x̄."""
        z = (x - x_bar)[_ERROR_ROWS]
        z[ETH] = attitude_error(x_bar[Q], x[Q])
        return z

    def retract(self, x_bar: Array, z: Array) -> Array:
        """States x̄ ⊞ z (n, 17) for error states z (n, 16); the inverse of local."""
        x = np.empty((z.shape[0], STATE_DIM))
        x[:, :6] = x_bar[:6] + z[:, :6]
        x[:, 10:] = x_bar[10:] + z[:, 9:]
        half = 0.5 * z[:, ETH]
        e_w = np.sqrt(np.maximum(0.0, 1.0 - np.einsum("ij,ij->i", half, half)))
        left = np.column_stack((x_bar[Q], quat_left_vec(x_bar[Q])))  # q̄ ∘ e == left @ e
        q = e_w[:, None] * left[:, 0] + half @ left[:, 1:].T
        x[:, Q] = q / np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]
        return x

    def step(self, x: Array, u: Array, dt: float, d: Array | None = None) -> Array:
        """One RK4 step of length dt with u held, quaternion renormalised afterwards.

        Its stages run on Python floats, each operation in the order the numpy form
        x + (dt / 6) (k1 + 2 k2 + 2 k3 + k4) takes it, so the result is the same to the bit
        and faster (docs/performance.md#model; tests/test_model.py checks it).
        """
        xs, us = x.tolist(), u.tolist()
        ds = None if d is None else d.tolist()
        half = 0.5 * dt
        k1 = self._rates_f(xs, us, ds)
        k2 = self._rates_f([a + half * k for a, k in zip(xs, k1, strict=True)], us, ds)
        k3 = self._rates_f([a + half * k for a, k in zip(xs, k2, strict=True)], us, ds)
        k4 = self._rates_f([a + dt * k for a, k in zip(xs, k3, strict=True)], us, ds)
        sixth = dt / 6.0
        out = np.array(
            [
                a + sixth * (((r1 + 2.0 * r2) + 2.0 * r3) + r4)
                for a, r1, r2, r3, r4 in zip(xs, k1, k2, k3, k4, strict=True)
            ]
        )
        out[Q] /= np.linalg.norm(out[Q])
        return out


def expm(m: Array) -> Array:
    """Matrix exponential by scaling and squaring a Taylor series (small dense matrices).

    About ten times faster than scipy.linalg.expm on the 32x32 augmented matrix of an MPC step
    (it matters at 100 Hz); the scaled 1-norm is kept at or below 1/2, so the truncation
    after _EXPM_ORDER terms is below (1/2)^9 / 9! ≈ 5e-9 before squaring.
    """
    norm = float(np.abs(m).sum(axis=0).max())
    squarings = math.ceil(math.log2(norm / 0.5)) if norm > 0.5 else 0
    scaled = m / (2.0**squarings)
    eye = np.eye(m.shape[0])
    out = eye + scaled / _EXPM_ORDER
    for k in range(_EXPM_ORDER - 1, 0, -1):
        out = eye + (scaled @ out) / k
    for _ in range(squarings):
        out = out @ out
    return out


def discretize(a_e: Array, dt: float) -> tuple[Array, Array]:
    """Zero-order-hold Phi = e^(Ae dt) and Gamma = integral of e^(Ae s) over [0, dt].

    Then Ad = Phi, Bd = Gamma Be and cd = Gamma c, exact for the linearized model at any dt:
    with 0.1 s steps and the 0.086 s servo constant the servo pole is e^(-dt/tau) = 0.31, where
    forward Euler would put it at 1 - dt/tau = -0.16 (a sign-alternating servo) and RK4 at 0.33.
    Both come from one exponential of [[Ae, I], [0, 0]] dt.
    """
    n = a_e.shape[0]
    aug = np.zeros((2 * n, 2 * n))
    aug[:n, :n] = a_e * dt
    aug[:n, n:] = np.eye(n) * dt
    e = expm(aug)
    return e[:n, :n], e[:n, n:]
