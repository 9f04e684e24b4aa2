"""Scripted operator sessions: a world layout and a timeline of what the operator does, turned
into time-stamped hand, shoulder and glove samples at any rate.

The robot is not scripted: it is an input (a plant, simulated or real, follows the core's
targets). Scenario files are TOML; unknown keys are errors; metres, seconds, degrees::

    name = "paper_experiment"
    description = "..."

    [world]                          # for the simulated world, and to check a run against
    robot_start_m = [x, y, z]        # robot CoG at t = 0, hovering
    robot_start_attitude = ""        # an attitude string (below)
    corridor_m = [[x, y], ...]       # centre line of the exit corridor (a polyline)
    corridor_width_m = 1.0
    [[world.obstacles]]              # boxes the robot must not touch
    name = "ladder"
    center_m = [x, y, z]
    size_m = [dx, dy, dz]
    [world.valve]
    position_m = [x, y, z]           # centre of the valve's hub
    axis = [1.0, 0.0, 0.0]           # its turning axis: the fork must point along it
    attitude = "y90"                 # a robot attitude that inserts the fork
    tolerance_m = 0.03
    tolerance_deg = 45.0

    [operator]                       # at t = 0
    shoulder_m = [x, y, z]           # world frame
    hand_m = [x, y, z]               # relative to the shoulder, world axes
    hand_attitude = ""

    [[segments]]                     # played one after the other
    name = "engage"
    duration_s = 3.5
    gesture = "operation"            # a glove pattern's name, or "none" (relaxed hand)
    move_s = 0.5                     # waypoints reached by then (default: duration_s)
    hand_m = [[x, y, z], ...]        # hand waypoints, relative to the shoulder
    hand_attitude = ["y90", ...]     # hand attitude waypoints
    shoulder_m = [[x, y, z], ...]    # the operator walks through these (world frame)
    expect_mode = "operation"        # the core's mode at the segment's end (for checks)

Motion: each channel (hand offset, hand attitude, shoulder) goes from where it is at the
segment's start through its waypoints at evenly spaced times until ``move_s`` (positions
linearly, attitudes by slerp), then holds; a channel without waypoints holds.
Attitude strings are rotations about the world axes in degrees, applied left to right: ``""`` is
level with yaw 0, ``"z30"`` yaw 30°, ``"y90 x60"`` pitch 90° about y, then 60° about world x.
"""

from __future__ import annotations

import bisect
import math
import re
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import AfterValidator, Field, ValidationError, model_validator

from protocol.telemetry import ModeName
from teleopd.config import (
    ConfigError,
    FiniteFloat,
    PositiveFloat,
    Section,
    Vec3,
    format_validation_error,
)
from teleopd.geometry import (
    IDENTITY_Q,
    quat_error_angle,
    quat_from_axis_angle,
    quat_mul,
    quat_normalize,
)
from teleopd.safety import turn_toward

Array = NDArray[np.float64]
_ROTATION = re.compile(r"^([xyz])([+-]?\d+(?:\.\d+)?)$")
_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def parse_attitude(text: str) -> Array:
    """Unit quaternion of an attitude string: world-axis rotations in degrees, left to right."""
    q = IDENTITY_Q.copy()
    for token in text.split():
        match = _ROTATION.match(token)
        if match is None:
            raise ValueError(f"{token!r} is not a rotation like 'y90' or 'x-60.5'")
        step = quat_from_axis_angle(_AXES[match[1]], math.radians(float(match[2])))
        q = quat_mul(step, q)
    return quat_normalize(q)


def _checked_attitude(text: str) -> str:
    """Validate an attitude string at load time."""
    parse_attitude(text)
    return text


Attitude = Annotated[str, AfterValidator(_checked_attitude)]


def _expectable(mode: ModeName) -> ModeName:
    """A mode a segment can be made to end in: any but failsafe, which no gesture asks for."""
    if mode == ModeName.FAILSAFE:
        raise ValueError("a segment cannot expect failsafe (no gesture enters it)")
    return mode


ExpectedMode = Annotated[ModeName, AfterValidator(_expectable)]
Gesture = Literal["operation", "cartesian", "spherical", "locking", "exit", "none"]


class Obstacle(Section):
    """An axis-aligned box the robot must not touch."""

    name: str
    center_m: Vec3
    size_m: tuple[PositiveFloat, PositiveFloat, PositiveFloat]


class Valve(Section):
    """The valve to turn: where it is and how the fork must meet it."""

    position_m: Vec3
    axis: Vec3 = (1.0, 0.0, 0.0)
    attitude: Attitude = "y90"
    tolerance_m: PositiveFloat = 0.03
    tolerance_deg: PositiveFloat = 45.0


class World(Section):
    """The layout the operator works in."""

    robot_start_m: Vec3
    robot_start_attitude: Attitude = ""
    obstacles: list[Obstacle] = Field(default_factory=list)
    valve: Valve | None = None
    corridor_m: list[tuple[FiniteFloat, FiniteFloat]] = Field(default_factory=list)
    corridor_width_m: PositiveFloat = 1.0


class OperatorStart(Section):
    """Where the operator stands and holds the hand at t = 0."""

    shoulder_m: Vec3
    hand_m: Vec3
    hand_attitude: Attitude = ""


class Segment(Section):
    """One stretch of the session: a gesture shown and the motions made meanwhile."""

    name: str
    duration_s: PositiveFloat
    gesture: Gesture = "none"
    move_s: PositiveFloat | None = None
    hand_m: list[Vec3] = Field(default_factory=list)
    hand_attitude: list[Attitude] = Field(default_factory=list)
    shoulder_m: list[Vec3] = Field(default_factory=list)
    expect_mode: ExpectedMode | None = None

    @model_validator(mode="after")
    def _move_within(self) -> Segment:
        if self.move_s is not None and self.move_s > self.duration_s:
            raise ValueError("move_s must not exceed duration_s")
        return self


class ScenarioFile(Section):
    """A whole scenario file."""

    name: str
    description: str = ""
    world: World
    operator: OperatorStart
    segments: list[Segment] = Field(min_length=1)


@dataclass(frozen=True, slots=True)
class OperatorSample:
    """What the operator does at time t: hand pose and shoulder (world frame), gesture shown."""

    t: float
    hand_p: Array
    hand_q: Array
    shoulder_p: Array
    gesture: str | None


def _lerp(a: Array, b: Array, f: float) -> Array:
    """Linear interpolation of positions."""
    return a + f * (b - a)


def _slerp(a: Array, b: Array, f: float) -> Array:
    """Spherical interpolation of attitudes, the short way round."""
    return turn_toward(a, b, f * quat_error_angle(a, b))


class _Channel:
    """Keyframes of one scripted quantity, interpolated piecewise."""

    def __init__(self, start: Array, mix: Callable[[Array, Array, float], Array]) -> None:
        """Start holding ``start`` at t = 0."""
        self._times = [0.0]
        self._values = [start]
        self._mix = mix

    def move(self, t0: float, move_s: float, waypoints: list[Array]) -> None:
        """From t0, pass through the waypoints at evenly spaced times until t0 + move_s."""
        if not waypoints:
            return
        self._times.append(t0)
        self._values.append(self._values[-1])
        for i, waypoint in enumerate(waypoints, start=1):
            self._times.append(t0 + move_s * i / len(waypoints))
            self._values.append(waypoint)

    def at(self, t: float) -> Array:
        """The value at time t (held before the first and after the last keyframe)."""
        i = bisect.bisect_right(self._times, max(t, 0.0))
        if i >= len(self._times):
            return self._values[-1].copy()
        t_a, t_b = self._times[i - 1], self._times[i]
        return self._mix(self._values[i - 1], self._values[i], (t - t_a) / (t_b - t_a))


class Scenario:
    """A loaded scenario: the world, and the operator's state at any time."""

    def __init__(self, spec: ScenarioFile) -> None:
        """Lay the segments end to end and build the motion channels."""
        self.spec = spec
        start = spec.operator
        self._hand = _Channel(np.array(start.hand_m, dtype=float), _lerp)
        self._attitude = _Channel(parse_attitude(start.hand_attitude), _slerp)
        self._shoulder = _Channel(np.array(start.shoulder_m, dtype=float), _lerp)
        self._starts: list[float] = []
        t0 = 0.0
        for segment in spec.segments:
            self._starts.append(t0)
            move_s = segment.duration_s if segment.move_s is None else segment.move_s
            self._hand.move(t0, move_s, [np.array(w, dtype=float) for w in segment.hand_m])
            self._attitude.move(t0, move_s, [parse_attitude(a) for a in segment.hand_attitude])
            self._shoulder.move(t0, move_s, [np.array(w, dtype=float) for w in segment.shoulder_m])
            t0 += segment.duration_s
        self.duration_s = t0

    def segment_at(self, t: float) -> Segment:
        """The segment being played at time t (the last one after the end)."""
        return self.spec.segments[max(0, bisect.bisect_right(self._starts, t) - 1)]

    def span(self, name: str) -> tuple[float, float]:
        """Start and end time of the first segment called name."""
        for start, segment in zip(self._starts, self.spec.segments, strict=True):
            if segment.name == name:
                return start, start + segment.duration_s
        raise KeyError(name)

    def gesture_at(self, t: float) -> str | None:
        """The gesture shown at time t (None: none), without interpolating the poses: the
        glove's 90 Hz stream needs only this."""
        gesture = self.segment_at(t).gesture
        return None if gesture == "none" else gesture

    def at(self, t: float) -> OperatorSample:
        """The operator's hand pose, shoulder position and gesture at time t."""
        shoulder = self._shoulder.at(t)
        return OperatorSample(
            t=t,
            hand_p=shoulder + self._hand.at(t),
            hand_q=self._attitude.at(t),
            shoulder_p=shoulder,
            gesture=self.gesture_at(t),
        )

    def samples(self, rate_hz: float) -> Iterator[OperatorSample]:
        """The operator's state at t = k / rate_hz from the start to the end of the session."""
        for k in range(math.floor(self.duration_s * rate_hz) + 1):
            yield self.at(k / rate_hz)

    def expected_modes(self) -> list[str]:
        """The modes the segments expect, in order, without repeats."""
        modes: list[str] = []
        for segment in self.spec.segments:
            if segment.expect_mode is not None and modes[-1:] != [segment.expect_mode]:
                modes.append(segment.expect_mode)
        return modes


class ScenarioError(ConfigError):
    """A scenario file that cannot be used; the message names the file, key and value."""


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise ScenarioError(f"{path}: cannot read: {error.strerror}") from None
    except tomllib.TOMLDecodeError as error:
        raise ScenarioError(f"{path}: TOML syntax error: {error}") from None
    try:
        return Scenario(ScenarioFile.model_validate(data))
    except ValidationError as error:
        raise ScenarioError(format_validation_error(str(path), error)) from None
