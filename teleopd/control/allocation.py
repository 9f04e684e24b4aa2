"""Static decoupled allocation and the cascaded PD controller: the MPC's fallback and baseline.

Each rotor force ``T_i d_i`` with ``d_i = cos(a_i) z + sin(a_i) t_i`` is split into a tangential
part ``ft_i = T_i sin(a_i)`` along ``t_i`` and a vertical part ``fv_i = T_i cos(a_i)`` along body
z. The body wrench is then linear in ``f = [ft(4), fv(4)]`` through a constant 6×8 matrix, whose
pseudo-inverse gives the least-squares rotor forces for any wanted wrench; thrust and tilt follow
as ``T_i = hypot(ft_i, fv_i)`` and ``a_i = atan2(ft_i, fv_i)``.

The PD controller commands a world acceleration from the position error, turns it into a body
force ``R^T m (a + g z)``, adds an attitude PD torque plus ``ω × Jω``, and allocates. The robot is
fully actuated, so the position loop needs no attitude to point the thrust. The body turning at ω
makes the wanted body force rotate (``-ω × F``); the allocation leads the lagging servos and
rotors by their time constants along that rotation, which keeps a 90° pitch-up within ~3 cm.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from teleopd.config import FallbackConfig, RobotConfig
from teleopd.control.airframe import Airframe, Array
from teleopd.geometry import (
    all_finite,
    clip_floats,
    clip_norm,
    cross3,
    euler_to_quat,
    quat_conj,
    quat_log,
    quat_mul,
    quat_to_euler,
    quat_to_matrix,
)

_Z = np.array([0.0, 0.0, 1.0])
LEVEL_HOVER_THRUST_BAND = (0.5, 1.5)
"""The level hover's total thrust, as fractions of the weight: it neither drops nor climbs hard."""


def wrench_matrix(airframe: Airframe) -> Array:
    """The 6×8 map from [f_tangential(4), f_vertical(4)] N to body [force(3), torque(3)]."""
    directions = np.concatenate((airframe.tangential, np.tile(_Z, (4, 1))))  # (8, 3)
    positions = np.concatenate((airframe.positions, airframe.positions))
    drag = np.concatenate((airframe.spin, airframe.spin)) * airframe.kappa
    torques = np.cross(positions, directions) + drag[:, None] * directions
    return np.concatenate((directions.T, torques.T))


def null_space(matrix: Array) -> Array:
    """An orthonormal basis (8, 2) of the split forces that add up to no wrench: the rotors
    pushing against each other."""
    basis: Array = np.linalg.svd(matrix)[2][6:].T
    return basis


@dataclass(frozen=True)
class Allocation:
    """Actuator setpoints for one wrench, with whether the wrench was usable and reachable."""

    thrust: Array  # (4,) N, within [thrust_min, thrust_max]
    servo: Array  # (4,) rad, within [servo_min, servo_max]
    valid: bool  # False: the wanted wrench was not finite, the output is a level hover
    saturated: bool  # True: a thrust or servo limit was hit, the wrench is not met exactly
    lifted: tuple[bool, ...] = (False,) * 4  # rotors given upright force to stay off the floor


class Allocator:
    """Wanted body wrench -> rotor thrusts and servo angles through a precomputed pseudo-inverse."""

    def __init__(self, airframe: Airframe) -> None:
        """Precompute the pseudo-inverse and the level-hover output used for unusable wrenches."""
        self.airframe = airframe
        self.matrix = wrench_matrix(airframe)
        self._pinv = np.linalg.pinv(self.matrix)
        self._wrench = np.empty(6)
        self._forces = np.empty(8)
        self._tangential, self._vertical = self._forces[:4], self._forces[4:]
        self._pinv_force = self._pinv[:, :3]
        self._null = null_space(self.matrix)
        self._null_upright = self._null[4:]  # (4, 2): upright force per rotor per unit offset
        self._rates = np.empty(8)
        self._hover_thrust = np.full(4, airframe.mass * airframe.gravity / 4.0)
        np.clip(self._hover_thrust, airframe.thrust_min, airframe.thrust_max, self._hover_thrust)

    def allocate(
        self,
        force: Array,
        torque: Array,
        force_rate: Array | None = None,
        thrust_floor_n: float = 0.0,
    ) -> Allocation:
        """Thrusts and servo angles producing body force (3,) N and torque (3,) N m, clipped.

        With force_rate (3,) N/s, the body-frame rate of change of the wanted force, the commands
        lead by the rotor and servo time constants (``u + tau u'``), so the lagging actuators
        reach the setpoints that the turning body is about to need. With thrust_floor_n, a rotor
        whose least-squares thrust falls below it gets the shortfall as upright force (``_lift``).
        """
        af = self.airframe
        # The 4-vector arithmetic in Python floats, numpy's calls costing more than their work
        # at this size (docs/performance.md#allocation).
        if not all(map(math.isfinite, force.tolist() + torque.tolist())):
            return Allocation(self._hover_thrust.copy(), np.zeros(4), valid=False, saturated=False)
        self._wrench[:3], self._wrench[3:] = force, torque
        np.matmul(self._pinv, self._wrench, out=self._forces)
        lifted = self._lift(thrust_floor_n) if thrust_floor_n > 0.0 else (False,) * 4
        tangential, vertical = self._tangential, self._vertical
        raw_thrust = np.hypot(tangential, vertical).tolist()
        raw_servo = np.arctan2(tangential, vertical).tolist()
        if force_rate is not None and all_finite(force_rate):
            np.matmul(self._pinv_force, force_rate, out=self._rates)
            forces, rates = self._forces.tolist(), self._rates.tolist()
            for i in range(4):
                ft, fv, d_ft, d_fv = forces[i], forces[4 + i], rates[i], rates[4 + i]
                norm = max(raw_thrust[i], 1e-6)  # d/dt of hypot and atan2, safe at zero
                raw_thrust[i] += af.rotor_tau * (ft * d_ft + fv * d_fv) / norm
                raw_servo[i] += af.servo_tau * (fv * d_ft - ft * d_fv) / (norm * norm)
        thrust = clip_floats(raw_thrust, af.thrust_min, af.thrust_max)
        servo = clip_floats(raw_servo, af.servo_min, af.servo_max)
        saturated = thrust != raw_thrust or servo != raw_servo
        return Allocation(np.array(thrust), np.array(servo), True, saturated, lifted)

    def _lift(self, floor_n: float) -> tuple[bool, ...]:
        """Add to the least-squares rotor forces the smallest null-space offset that gives each
        rotor below floor_n its shortfall as upright force; which rotors were short.

        The least-squares forces of some attitudes (a 90° pitch twisted 45° about the fork: the
        paper's valve) pass two rotors through zero and then reverse them, so their servos would
        have to flip by half a turn. Lifted, those rotors turn through upright instead, keeping
        thrust the MPC can steer with (docs/brisk.md). Where no rotor is short, nothing changes.
        """
        forces = self._forces.tolist()
        short = [floor_n - math.hypot(forces[i], forces[4 + i]) for i in range(4)]
        rows = [i for i in range(4) if short[i] > 0.0]
        if not rows:
            return (False,) * 4
        upright, need = self._null_upright[rows], np.array([short[i] for i in rows])
        self._forces += self._null @ least_offset(upright, need)
        return tuple(s > 0.0 for s in short)


def least_offset(rows: Array, need: Array) -> Array:
    """The shortest c (2,) with rows @ c >= need for each row (k, 2), or, if no c meets them
    all, the least-squares one.

    The shortest c meets some of the constraints with equality: one (c along that row) or two
    (a 2×2 solve); of those candidates, the shortest that meets every constraint.
    """
    candidates = [row * (n / (row @ row)) for row, n in zip(rows, need, strict=True) if row @ row]
    for i, j in itertools.combinations(range(len(rows)), 2):
        pair = rows[[i, j]]
        if abs(np.linalg.det(pair)) > 1e-12:
            candidates.append(np.linalg.solve(pair, need[[i, j]]))
    feasible = [c for c in candidates if np.all(rows @ c >= need - 1e-9)]
    if feasible:
        return min(feasible, key=lambda c: float(c @ c))
    return np.asarray(np.linalg.lstsq(rows, need, rcond=None)[0], dtype=float)


def attitude_error(q: Array, target_q: Array) -> Array:
    """Rotation vector (3,) rad, body frame, that turns attitude q into target_q the short way."""
    return quat_log(quat_mul(quat_conj(q), target_q))


def yaw_only(q: Array) -> Array:
    """The level attitude (roll = pitch = 0) with the heading of q."""
    return euler_to_quat(0.0, 0.0, float(quat_to_euler(q)[2]))


class PdController:
    """Cascaded PD on position and attitude, allocated statically: flies without the MPC."""

    def __init__(self, robot: RobotConfig, gains: FallbackConfig | None = None) -> None:
        """Build the airframe and allocator once; gains default to the [fallback] section."""
        self.gains = gains if gains is not None else FallbackConfig()
        self.airframe = Airframe.from_config(robot)
        self.allocator = Allocator(self.airframe)
        weight = self.airframe.mass * self.airframe.gravity
        self._hover = self.allocator.allocate(np.array([0.0, 0.0, weight]), np.zeros(3))

    def command(
        self, p: Array, v: Array, q: Array, omega: Array, target_p: Array, target_q: Array
    ) -> Allocation:
        """Setpoints that drive the robot (p, v world; q body->world; omega body) to the target."""
        g, af = self.gains, self.airframe
        accel = g.kp_position_1_s2 * (target_p - p) - g.kd_position_1_s * v
        accel = clip_norm(accel, g.max_accel_m_s2)
        force = quat_to_matrix(q).T @ (af.mass * (accel + af.gravity * _Z))
        alpha = g.kp_attitude_1_s2 * attitude_error(q, target_q) - g.kd_attitude_1_s * omega
        alpha = clip_norm(alpha, g.max_angular_accel_rad_s2)
        # cross3, not np.cross: the same products at a fraction of the time (performance.md).
        torque = af.inertia * alpha + cross3(omega, af.inertia * omega)
        # A world-fixed force seen from the turning body rotates at -omega: the actuators' lead.
        return self.allocator.allocate(force, torque, cross3(force, omega))

    def level_hover(
        self, p: Array, v: Array, q: Array, omega: Array, target_p: Array
    ) -> Allocation:
        """Setpoints that hold target_p level, keeping the current heading (the failsafe hover).

        The total thrust stays within LEVEL_HOVER_THRUST_BAND of the weight's: a command outside
        it is blended towards the plain hover (the weight alone, allocated) until it is on the
        band's edge, so rates no real robot has cannot command full thrust through the rate and
        lead terms. A blend of two setpoints within the actuator limits is within them too.
        """
        command = self.command(p, v, q, omega, target_p, yaw_only(q))
        af, hover = self.airframe, self._hover
        weight = af.mass * af.gravity
        low, high = LEVEL_HOVER_THRUST_BAND
        total, base = float(np.sum(command.thrust)), float(np.sum(hover.thrust))
        bound = min(max(total, low * weight), high * weight)  # np.clip's, without an array
        if total == bound:
            return command
        # The command's share of the blend; 0 (the hover) if even that is off the band (a
        # thrust_min above a quarter of the band's top).
        share = (bound - base) / (total - base) if total != base else 0.0
        share = min(max(share, 0.0), 1.0)
        return Allocation(
            hover.thrust + share * (command.thrust - hover.thrust),
            hover.servo + share * (command.servo - hover.servo),
            valid=command.valid,
            saturated=True,
        )
