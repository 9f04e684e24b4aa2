"""Quaternions and frames: products, rotations, Euler angles for display, Motive Y-up and NED.

Quaternions are numpy arrays (w, x, y, z) and rotate body vectors into the world frame (the
Hamilton convention, as the paper's ``^W_B q``). The world frame is Z-up (ENU-like, x forward).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
Quat = tuple[float, float, float, float]
"""A quaternion as Python floats (w, x, y, z). The *_f functions take and give floats, for
callers that keep them (the estimator, the mocap client), at a third of numpy's time on four
values (docs/performance.md#geometry); the array functions wrap them."""
Vec3f = tuple[float, float, float]

IDENTITY_Q: Array = np.array([1.0, 0.0, 0.0, 0.0])

# ENU <-> NED swaps x and y and flips z; the same matrix both ways.
ENU_NED: Array = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# World ENU -> NED as a quaternion, and body FLU -> FRD (pi about x), as mavros defines them.
_NED_FROM_ENU_Q: Array = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])
_FRD_FROM_FLU_Q: Array = np.array([0.0, 1.0, 0.0, 0.0])
_ENU_FROM_NED_Q: Array = _NED_FROM_ENU_Q * (1.0, -1.0, -1.0, -1.0)  # the conjugates
_FLU_FROM_FRD_Q: Array = _FRD_FROM_FLU_Q * (1.0, -1.0, -1.0, -1.0)
_FLU_FRD_RATES: Array = np.array([1.0, -1.0, -1.0])


def norm(v: Array) -> float:
    """Euclidean length of a small vector: math.hypot on its floats, the fastest form on three
    (docs/performance.md#geometry; inf if any component is)."""
    return math.hypot(*v.tolist())


def length(v: Array) -> float:
    """np.linalg.norm of a 1-D float vector without its checks: the same sqrt of v.dot(v), so
    the same bits (a float sum would differ, numpy's dot rounds fused), at a third of the time
    (docs/performance.md#modes)."""
    return math.sqrt(v.dot(v))


def clip_norm(v: Array, limit: float) -> Array:
    """v scaled down to norm limit if it is longer (np.linalg.norm's length, as ``length``)."""
    n = length(v)
    return v * (limit / n) if n > limit else v


def clip_floats(values: list[float], low: float, high: float) -> list[float]:
    """Each value clipped to [low, high], as np.clip does it, on a few floats without arrays."""
    return [low if v < low else high if v > high else v for v in values]


def cross3(a: Array, b: Array) -> Array:
    """a × b of two 3-vectors in Python floats: a tenth of np.cross's time at this size."""
    return np.array(cross_f(a.tolist(), b.tolist()))


def cross_f(a: Sequence[float], b: Sequence[float]) -> Vec3f:
    """a × b on Python floats."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return (a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0)


def all_finite(v: ArrayLike) -> bool:
    """True if every value of a small array is finite (a tenth of np.all(np.isfinite(v))'s time
    on 4 floats: this runs on every mocap sample and IMU message)."""
    return all(map(math.isfinite, np.asarray(v, dtype=float).ravel().tolist()))


def _floats(v: ArrayLike) -> list[float]:
    """The components as Python floats: unpacking those is faster than unpacking numpy's, and
    the quaternion functions written on them beat numpy's calls on 4 floats
    (docs/performance.md#geometry)."""
    return np.asarray(v, dtype=float).tolist()


def quat_mul(a: ArrayLike, b: ArrayLike) -> Array:
    """Hamilton product a ∘ b (apply b, then a)."""
    return np.array(quat_mul_f(_floats(a), _floats(b)))


def quat_mul_f(a: Sequence[float], b: Sequence[float]) -> Quat:
    """quat_mul on Python floats."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_conj(q: ArrayLike) -> Array:
    """Conjugate (the inverse of a unit quaternion)."""
    w, x, y, z = _floats(q)
    return np.array([w, -x, -y, -z])


def quat_normalize(q: ArrayLike) -> Array:
    """Unit quaternion with non-negative w; raises ValueError for a zero or non-finite input."""
    return np.array(quat_normalize_f(_floats(q)))


def quat_normalize_f(q: Sequence[float]) -> Quat:
    """quat_normalize on Python floats (ValueError for a zero or non-finite input)."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"cannot normalise quaternion {list(q)}")
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)


def is_unit_quat(q: ArrayLike, tol: float = 1e-3) -> bool:
    """True if q is finite and its norm is 1 within tol."""
    q = np.asarray(q, dtype=float)
    return q.shape == (4,) and is_unit_quat_f(q.tolist(), tol)


def is_unit_quat_f(q: Sequence[float], tol: float = 1e-3) -> bool:
    """is_unit_quat on four Python floats."""
    n = math.hypot(*q)  # NaN or inf if any component is
    return math.isfinite(n) and abs(n - 1.0) < tol


def quat_to_matrix(q: ArrayLike) -> Array:
    """Rotation matrix R (body -> world) of a unit quaternion."""
    w, x, y, z = _floats(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(r: ArrayLike) -> Array:
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method, stable for any angle)."""
    m = np.asarray(r, dtype=float)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    return quat_normalize(q)


def rotate(q: ArrayLike, v: ArrayLike) -> Array:
    """Rotate vector v by unit quaternion q (body -> world)."""
    return quat_to_matrix(q) @ np.asarray(v, dtype=float)


def rotate_f(q: Sequence[float], v: Sequence[float]) -> Vec3f:
    """rotate on Python floats, R as quat_to_matrix(q): a fifth of the time of the 3x3 matrix and
    its product at this size (the MPC's reference and hold input, every tick)."""
    w, x, y, z = q
    vx, vy, vz = v
    return (
        (1 - 2 * (y * y + z * z)) * vx + 2 * (x * y - w * z) * vy + 2 * (x * z + w * y) * vz,
        2 * (x * y + w * z) * vx + (1 - 2 * (x * x + z * z)) * vy + 2 * (y * z - w * x) * vz,
        2 * (x * z - w * y) * vx + 2 * (y * z + w * x) * vy + (1 - 2 * (x * x + y * y)) * vz,
    )


def quat_error_angle(a: ArrayLike, b: ArrayLike) -> float:
    """Angle in radians of the rotation between a and b, in [0, pi]."""
    dot = abs(float(np.dot(quat_normalize(a), quat_normalize(b))))
    return 2.0 * math.acos(min(1.0, dot))


def quat_from_axis_angle(axis: ArrayLike, angle_rad: float) -> Array:
    """Unit quaternion of a rotation by angle_rad about axis."""
    unit = np.asarray(axis, dtype=float)
    unit = unit / np.linalg.norm(unit)
    half = 0.5 * angle_rad
    return np.concatenate(([math.cos(half)], math.sin(half) * unit))


def quat_exp(rotation: ArrayLike) -> Array:
    """Unit quaternion of a rotation vector (axis × angle, rad)."""
    return np.array(quat_exp_f(_floats(rotation)))


def quat_exp_f(rotation: Sequence[float]) -> Quat:
    """quat_exp on Python floats."""
    x, y, z = rotation
    angle = math.sqrt(x * x + y * y + z * z)
    half = 0.5 * angle
    scale = 0.5 if angle < 1e-12 else math.sin(half) / angle
    return (math.cos(half), scale * x, scale * y, scale * z)


def quat_log(q: ArrayLike) -> Array:
    """Rotation vector (axis × angle in [0, π], rad) of a unit quaternion, the short way round."""
    return np.array(quat_log_f(_floats(q)))


def quat_log_f(q: Sequence[float]) -> Vec3f:
    """quat_log on Python floats."""
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    sin_half = math.sqrt(x * x + y * y + z * z)
    scale = 2.0 if sin_half < 1e-12 else 2.0 * math.atan2(sin_half, w) / sin_half
    return (scale * x, scale * y, scale * z)


def quat_to_euler(q: ArrayLike) -> Array:
    """Roll, pitch, yaw in radians (intrinsic Z-Y-X), for display and alignment checks."""
    return np.array(quat_to_euler_f(_floats(q)))


def quat_to_euler_f(q: Sequence[float]) -> Vec3f:
    """quat_to_euler on Python floats (the core's alignment check, every mode tick)."""
    w, x, y, z = quat_normalize_f(q)  # floats: numpy scalars' arithmetic costs more
    sin_pitch = 2.0 * (w * y - z * x)
    if abs(sin_pitch) > 1.0 - 1e-9:  # gimbal lock (the robot at the valve): report it as yaw
        return (
            0.0,
            math.copysign(math.pi / 2, sin_pitch),
            -2.0 * math.copysign(1.0, sin_pitch) * math.atan2(x, w),
        )
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return (roll, math.asin(sin_pitch), yaw)


def euler_to_quat(roll: float, pitch: float, yaw: float) -> Array:
    """Unit quaternion of intrinsic Z-Y-X Euler angles in radians (inverse of quat_to_euler)."""
    qx = quat_from_axis_angle((1.0, 0.0, 0.0), roll)
    qy = quat_from_axis_angle((0.0, 1.0, 0.0), pitch)
    qz = quat_from_axis_angle((0.0, 0.0, 1.0), yaw)
    return quat_normalize(quat_mul(qz, quat_mul(qy, qx)))


def _quarter_turn_about_x(
    position: Sequence[float], quaternion: Sequence[float], up_axis: str, sign: float
) -> tuple[Vec3f, Quat]:
    """Rotate a pose by sign × 90° about x when up_axis is "y": (x, y, z) -> (x, -sz, sy).

    Written out on the components rather than as matrix products: it runs on every rigid body
    of every frame (docs/performance.md#geometry).
    """
    if up_axis not in ("y", "z"):
        raise ValueError(f"up_axis must be 'y' or 'z', not {up_axis!r}")
    x, y, z = position
    w, qx, qy, qz = quaternion
    if up_axis == "z":
        return (x, y, z), (w, qx, qy, qz)
    return (x, -sign * z, sign * y), (w, qx, -sign * qz, sign * qy)


def motive_to_world(
    position: ArrayLike, quaternion: ArrayLike, up_axis: str
) -> tuple[Array, Array]:
    """Map a Motive pose into the Z-up world frame; "y" rotates +90° about x, "z" passes through."""
    p, q = motive_to_world_f(_floats(position), _floats(quaternion), up_axis)
    return np.array(p), np.array(q)


def motive_to_world_f(
    position: Sequence[float], quaternion: Sequence[float], up_axis: str
) -> tuple[Vec3f, Quat]:
    """motive_to_world on Python floats, for the decoder's tuples (no arrays on every pose)."""
    return _quarter_turn_about_x(position, quaternion, up_axis, 1.0)


def world_to_motive(
    position: ArrayLike, quaternion: ArrayLike, up_axis: str
) -> tuple[Array, Array]:
    """Map a world (Z-up) pose into Motive's streamed frame: the inverse of motive_to_world."""
    p, q = _quarter_turn_about_x(_floats(position), _floats(quaternion), up_axis, -1.0)
    return np.array(p), np.array(q)


def enu_ned(v: ArrayLike) -> Array:
    """Convert a vector ENU -> NED, or NED -> ENU (the map is its own inverse)."""
    return ENU_NED @ np.asarray(v, dtype=float)


def quat_enu_flu_to_ned_frd(q: ArrayLike) -> Array:
    """Attitude of a FLU body in the ENU world -> attitude of the FRD body in NED (MAVLink)."""
    return quat_normalize(quat_mul(_NED_FROM_ENU_Q, quat_mul(q, _FRD_FROM_FLU_Q)))


def quat_ned_frd_to_enu_flu(q: ArrayLike) -> Array:
    """Attitude of an FRD body in NED (MAVLink) -> attitude of the FLU body in ENU."""
    return quat_normalize(quat_mul(_ENU_FROM_NED_Q, quat_mul(q, _FLU_FROM_FRD_Q)))


def rates_frd_flu(rates: ArrayLike) -> Array:
    """Body rates FRD <-> FLU (flip y and z; its own inverse)."""
    return _FLU_FRD_RATES * np.asarray(rates, dtype=float)
