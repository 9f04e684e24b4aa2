"""A torque disturbance modelled as the rotors' force acting off the body origin.

A centre of gravity at c from the body origin (where the model puts it) adds the torque F × c
about it, F the rotors' body force: a torque that turns with F as the robot turns. A constant
body-frame estimate of it is wrong after every large turn and must be relearnt, which holds a
90° pitch off its target for the observer's time constant and more. Kept as the offset c, the
torque follows the turn at once. Only c's part across F shows in a torque, so the part along
F keeps its last value; a residual torque along F (in hover: yaw, from the rotors' drag) is a
body torque of its own.
"""

from __future__ import annotations

from collections.abc import Sequence

from teleopd.geometry import Vec3f, cross_f

CARRIED_FRACTION = 0.5
"""The offset learns only while the rotors' force is at least this fraction of the weight:
with the robot not carried (on the floor, falling) the torque tells little of c."""


class OffCentreTorque:
    """The torque disturbance (body frame, N m) as F × offset plus a body torque."""

    def __init__(self, weight_n: float, most_nm: Sequence[float]) -> None:
        """No offset and no body torque yet; weight_n (m g of the model) sets when c learns,
        most_nm (3) the largest torque per body axis the estimate may hold."""
        self._least_force_sq = (CARRIED_FRACTION * weight_n) ** 2
        self._most_nm = tuple(most_nm)
        self.offset_m: Vec3f = (0.0, 0.0, 0.0)
        self.body_nm: Vec3f = (0.0, 0.0, 0.0)

    def reset(self) -> None:
        """Forget the estimate."""
        self.offset_m = (0.0, 0.0, 0.0)
        self.body_nm = (0.0, 0.0, 0.0)

    def torque(self, force_n: Sequence[float]) -> Vec3f:
        """The disturbance torque with the rotors' body force force_n: F × c + the body torque."""
        tx, ty, tz = cross_f(force_n, self.offset_m)
        bx, by, bz = self.body_nm
        return (tx + bx, ty + by, tz + bz)

    def update(self, torque_nm: Sequence[float], force_n: Sequence[float], gain: float) -> None:
        """Move the estimate by gain (0..1) towards a measured disturbance torque torque_nm,
        seen with the rotors' body force force_n: its part across F moves the offset, its part
        along F the body torque (all of it while the rotors do not carry the robot). Then the
        estimate is scaled back until its torque at force_n is within most_nm on every axis,
        as a body torque is clamped: an offset left to grow past what the torque may be (a
        broken actuator's residual is no CoG) would swing that torque to any axis as F turns."""
        predicted = self.torque(force_n)
        ex, ey, ez = (m - p for m, p in zip(torque_nm, predicted, strict=True))
        fx, fy, fz = force_n
        force_sq = fx * fx + fy * fy + fz * fz
        bx, by, bz = self.body_nm
        if force_sq < self._least_force_sq:
            self.body_nm = (bx + gain * ex, by + gain * ey, bz + gain * ez)
        else:
            along = (ex * fx + ey * fy + ez * fz) / force_sq
            across = (ex - along * fx, ey - along * fy, ez - along * fz)
            dx, dy, dz = cross_f(across, force_n)  # F × (e⊥ × F) / |F|² = e⊥
            cx, cy, cz = self.offset_m
            step = gain / force_sq
            self.offset_m = (cx + step * dx, cy + step * dy, cz + step * dz)
            self.body_nm = (bx + gain * along * fx, by + gain * along * fy, bz + gain * along * fz)
        over = max(
            abs(t) / most for t, most in zip(self.torque(force_n), self._most_nm, strict=True)
        )
        if over > 1.0:
            self.offset_m = _divided(self.offset_m, over)
            self.body_nm = _divided(self.body_nm, over)


def _divided(v: Vec3f, by: float) -> Vec3f:
    """v / by on Python floats."""
    x, y, z = v
    return (x / by, y / by, z / by)
