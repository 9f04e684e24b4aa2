"""What a simulated run achieved: the mode sequence, tracking RMSE per mode, and the docking.

Pure functions over the run's record (telemetry statuses and the plant's true trajectory), so a
test can check them on made-up records and ``teleopd sim`` prints them at the end.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from protocol.telemetry import FLYING_MODES, ModeName, Status
from teleopd.control.airframe import Array
from teleopd.geometry import quat_conj, quat_mul, quat_to_euler, quat_to_matrix
from teleopd.scenario import Valve


@dataclass(frozen=True)
class ModeRmse:
    """Tracking error of one mode: target (telemetry) against the plant's true pose."""

    mode: str
    samples: int
    position_m: tuple[float, float, float]
    attitude_deg: tuple[float, float, float]  # roll, pitch, yaw of target⁻¹ ∘ robot


@dataclass(frozen=True)
class Docking:
    """How close the fork came to the valve, whether it was within tolerance, and how long it
    stayed there (a valve is turned with the fork in the hub, not in passing)."""

    docked: bool
    closest_m: float
    angle_at_closest_deg: float
    held_s: float
    """The longest stretch of time the fork stayed within both tolerances."""


def _entered(statuses: Sequence[Status]) -> list[str]:
    """Every mode in the order it was entered, without repeats."""
    modes: list[str] = []
    for status in statuses:
        if modes[-1:] != [status.mode]:
            modes.append(status.mode)
    return modes


def mode_sequence(statuses: Sequence[Status]) -> list[str]:
    """The modes in the order they were entered, without repeats (the leading idle dropped); a
    failsafe ridden through (back in the mode it left, a brief loss of the robot pose) is not a
    change of mode, so it is left out (``ridden_through`` counts them)."""
    modes: list[str] = []
    for mode in _entered(statuses):
        if modes[-2:] == [mode, ModeName.FAILSAFE]:
            modes.pop()
        else:
            modes.append(mode)
    return modes[1:] if modes[:1] == [ModeName.IDLE] else modes


def ridden_through(statuses: Sequence[Status]) -> int:
    """How many failsafes ended back in the mode they had left."""
    modes = _entered(statuses)
    return sum(
        1
        for before, mode, after in zip(modes, modes[1:], modes[2:], strict=False)
        if mode == ModeName.FAILSAFE and before == after
    )


def failsafes(statuses: Sequence[Status]) -> int:
    """How many times the daemon entered failsafe (ridden through or not)."""
    return _entered(statuses).count(ModeName.FAILSAFE)


def faults_raised(statuses: Sequence[Status]) -> list[str]:
    """Every fault any status carried, sorted."""
    return sorted({fault for status in statuses for fault in status.faults})


def left_box(truth_p: Array, low: Sequence[float], high: Sequence[float]) -> bool:
    """Whether any true position (n, 3) was outside the box [low, high] on any axis."""
    if not len(truth_p):
        return False
    p = np.asarray(truth_p)
    return bool(np.any(p < np.asarray(low)) or np.any(p > np.asarray(high)))


def _nearest(times: Array, t: float) -> int:
    """Index of the sample nearest to t in sorted times."""
    i = int(np.searchsorted(times, t))
    if i == 0:
        return 0
    if i >= len(times):
        return len(times) - 1
    return i if times[i] - t < t - times[i - 1] else i - 1


def tracking_rmse(
    statuses: Sequence[Status],
    status_times: Sequence[float],
    truth_t: Array,
    truth_p: Array,
    truth_q: Array,
) -> list[ModeRmse]:
    """Per mode, RMSE per axis of target minus the true pose nearest each status's time."""
    errors: dict[str, tuple[list[Array], list[Array]]] = {}
    for status, t in zip(statuses, status_times, strict=True):
        if status.mode not in FLYING_MODES or status.target_p is None or status.target_q is None:
            continue
        i = _nearest(truth_t, t)
        position, attitude = errors.setdefault(status.mode, ([], []))
        position.append(np.asarray(status.target_p) - truth_p[i])
        relative = quat_mul(quat_conj(np.asarray(status.target_q)), truth_q[i])
        attitude.append(quat_to_euler(relative))
    out = []
    for mode in FLYING_MODES:
        if mode in errors:
            position_error, attitude_error = (np.array(e) for e in errors[mode])
            rms_p = np.sqrt(np.mean(position_error**2, axis=0))
            rms_q = np.degrees(np.sqrt(np.mean(attitude_error**2, axis=0)))
            out.append(
                ModeRmse(
                    mode,
                    len(position_error),
                    (float(rms_p[0]), float(rms_p[1]), float(rms_p[2])),
                    (float(rms_q[0]), float(rms_q[1]), float(rms_q[2])),
                )
            )
    return out


def valve_frame(valve: Valve) -> tuple[Array, Array]:
    """The valve's hub (m) and unit turning axis, for ``fork_off_valve``."""
    axis = np.asarray(valve.axis, dtype=float)
    return np.asarray(valve.position_m, dtype=float), axis / np.linalg.norm(axis)


def fork_off_valve(
    hub: Array, axis: Array, p: Array, q: Array, tool_offset_m: Array
) -> tuple[float, float]:
    """How far the fork is from sitting in the valve (hub, unit axis: ``valve_frame``) with the
    robot at (p, q): the tool point's distance from the hub (m) and the fork's angle off the
    axis (deg; the fork is the body z axis the tool sits on)."""
    r = quat_to_matrix(q)
    distance = float(np.linalg.norm(p + r @ tool_offset_m - hub))
    fork = r @ (tool_offset_m / np.linalg.norm(tool_offset_m))
    return distance, math.degrees(math.acos(max(-1.0, min(1.0, float(fork @ axis)))))


def docking(
    valve: Valve, truth_t: Array, truth_p: Array, truth_q: Array, tool_offset_m: Array
) -> Docking:
    """Closest approach of the tool point to the valve hub, if it was within tolerance, and
    the longest time it stayed within (samples at times truth_t).

    Docked means: at some instant the tool point was within tolerance_m of the hub while the
    fork's axis was within tolerance_deg of the valve's axis (``fork_off_valve``).
    """
    hub, axis = valve_frame(valve)
    best = (math.inf, math.nan)
    docked, held_s, since = False, 0.0, None
    for t, p, q in zip(truth_t, truth_p, truth_q, strict=True):
        distance, angle = fork_off_valve(hub, axis, p, q, tool_offset_m)
        if distance < best[0]:
            best = (distance, angle)
        if distance <= valve.tolerance_m and angle <= valve.tolerance_deg:
            docked = True
            since = t if since is None else since
            held_s = max(held_s, float(t - since))
        else:
            since = None
    return Docking(docked, best[0], best[1], held_s)
