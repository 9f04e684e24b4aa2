"""Scenario files: the loader, and the paper's experiment played through the core at 50 Hz."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from teleopd.config import Config
from teleopd.core import Core, ModeChanged, PoseSample
from teleopd.geometry import quat_error_angle, quat_from_axis_angle, rotate
from teleopd.gestures import GestureClassifier, flexion_showing
from teleopd.safety import turn_toward
from teleopd.scenario import (
    Scenario,
    ScenarioError,
    load_scenario,
    parse_attitude,
)

PAPER = Path(__file__).resolve().parents[1] / "configs" / "scenarios" / "paper_experiment.toml"
CONFIG = Config()  # the paper's parameters
UNIT_Q = np.array([1.0, 0.0, 0.0, 0.0])
RATE_HZ = 50.0
T_P_S = 0.3  # eq. (1): the robot's position time constant
T_Q_S = 0.3  # and its attitude time constant
ROBOT_RADIUS_M = 0.3  # wheelbase 0.55 m
SMALL = """
name = "small"
[world]
robot_start_m = [0.0, 0.0, 1.0]
[operator]
shoulder_m = [-2.0, 0.0, 1.4]
hand_m = [0.3, 0.0, -0.1]
[[segments]]
name = "reach"
duration_s = 2.0
move_s = 1.0
gesture = "operation"
hand_m = [[0.3, 0.2, -0.1], [0.5, 0.2, -0.1]]
hand_attitude = ["z90"]
[[segments]]
name = "walk"
duration_s = 1.0
shoulder_m = [[-1.0, 0.0, 1.4]]
expect_mode = "operation"
"""


def small(tmp_path: Path, text: str = SMALL) -> Scenario:
    """Load a scenario written to a temporary file."""
    path = tmp_path / "small.toml"
    path.write_text(text, encoding="utf-8")
    return load_scenario(path)


@pytest.mark.parametrize(
    ("text", "q"),
    [
        ("", (1.0, 0.0, 0.0, 0.0)),
        ("z90", (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))),
        ("y90", (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0)),
        # Rx(60)·Ry(90) = (cos30·cos45, sin30·cos45, cos30·sin45, sin30·sin45)
        ("y90 x60", (0.6123724, 0.3535534, 0.6123724, 0.3535534)),
        ("x-90", (math.sqrt(0.5), -math.sqrt(0.5), 0.0, 0.0)),
    ],
)
def test_attitude_strings(text: str, q: tuple[float, ...]) -> None:
    """World-axis rotations in degrees, applied left to right."""
    assert quat_error_angle(parse_attitude(text), np.array(q)) < 1e-6


def test_bad_attitude_string() -> None:
    """Anything but x, y or z with a number is refused."""
    with pytest.raises(ValueError, match="not a rotation"):
        parse_attitude("pitch90")


def test_channels_interpolate_then_hold(tmp_path: Path) -> None:
    """Two waypoints over move_s = 1 s: the first at 0.5 s, the second at 1 s, then held.

    Hand offsets: (0.3, 0, -0.1) -> (0.3, 0.2, -0.1) at 0.5 s -> (0.5, 0.2, -0.1) at 1.0 s.
    Attitude "" -> "z90" over 1 s: yaw 45 deg at 0.5 s. The walk moves the shoulder from
    x = -2 to x = -1 over the second segment: x = -1.5 at t = 2.5.
    """
    scenario = small(tmp_path)
    at = scenario.at(0.25)
    np.testing.assert_allclose(at.hand_p - at.shoulder_p, [0.3, 0.1, -0.1], atol=1e-12)
    at = scenario.at(0.5)
    np.testing.assert_allclose(at.hand_p - at.shoulder_p, [0.3, 0.2, -0.1], atol=1e-12)
    yaw_45 = quat_from_axis_angle((0.0, 0.0, 1.0), math.pi / 4)
    assert quat_error_angle(at.hand_q, yaw_45) < 1e-9
    at = scenario.at(1.5)
    np.testing.assert_allclose(at.hand_p - at.shoulder_p, [0.5, 0.2, -0.1], atol=1e-12)
    assert at.gesture == "operation"
    at = scenario.at(2.5)
    np.testing.assert_allclose(at.shoulder_p, [-1.5, 0.0, 1.4], atol=1e-12)
    np.testing.assert_allclose(at.hand_p, [-1.0, 0.2, 1.3], atol=1e-12)
    assert at.gesture is None
    assert scenario.expected_modes() == ["operation"]
    assert scenario.span("walk") == (2.0, 3.0)


@pytest.mark.parametrize("rate_hz", [50.0, 120.0, 7.0])
def test_samples_at_any_rate(tmp_path: Path, rate_hz: float) -> None:
    """Samples at t = k / rate from 0 to the end (3 s)."""
    times = [s.t for s in small(tmp_path).samples(rate_hz)]
    assert len(times) == math.floor(3.0 * rate_hz) + 1
    assert times[1] == pytest.approx(1.0 / rate_hz)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            ("duration_s = 1.0", "duration_s = 1.0\ncolour = 3"),
            r"segments\[1\]\.colour: Extra inputs",
        ),
        (("move_s = 1.0", "move_s = 2.5"), "move_s must not exceed"),
        (('hand_attitude = ["z90"]', 'hand_attitude = ["yaw90"]'), "not a rotation"),
        (('gesture = "operation"', 'gesture = "wave"'), "gesture"),
        (
            ('expect_mode = "operation"', 'expect_mode = "hover"'),
            r"segments\[1\]\.expect_mode: Input should be 'operation'",
        ),
        (('expect_mode = "operation"', 'expect_mode = "failsafe"'), "cannot expect failsafe"),
        (("[world]", "[world\n"), "TOML syntax error"),
    ],
)
def test_scenario_errors_name_the_key(tmp_path: Path, edit: tuple[str, str], message: str) -> None:
    """Unknown keys, bad values and bad TOML are errors naming the file and the key."""
    with pytest.raises(ScenarioError, match=message) as error:
        small(tmp_path, SMALL.replace(*edit))
    assert "small.toml" in str(error.value)


@pytest.mark.parametrize(
    ("gesture", "flexion"),
    [
        # C: threshold + 0.3 (thumb 1.5 -> 1.8, others 1.2 -> 1.5); E: 0.4 - 0.3 = 0.1
        ("operation", (1.8, 0.1, 1.5, 1.5, 1.5)),
        ("locking", (1.8, 0.1, 0.1, 0.1, 0.1)),
        # relaxed: midway, thumb (1.5 + 0.4) / 2 = 0.95, others (1.2 + 0.4) / 2 = 0.8
        (None, (0.95, 0.8, 0.8, 0.8, 0.8)),
    ],
)
def test_flexion_for_gestures(gesture: str | None, flexion: tuple[float, ...]) -> None:
    """Scripted flexion shows the configured pattern (and is recognised as it)."""
    values = flexion_showing(gesture, CONFIG.glove)
    assert values == pytest.approx(flexion)
    assert GestureClassifier(CONFIG.glove).classify(values) == gesture


# --- the paper's experiment -----------------------------------------------------------------


def distance_to_box(p: np.ndarray, center: tuple, size: tuple) -> float:
    """Distance from a point to an axis-aligned box (0 inside)."""
    outside = np.maximum(np.abs(p - np.array(center)) - np.array(size) / 2.0, 0.0)
    return float(np.linalg.norm(outside))


def distance_to_polyline(xy: np.ndarray, points: list) -> float:
    """Horizontal distance from a point to a polyline."""
    best = math.inf
    for start, end in itertools.pairwise(points):
        a, b = np.array(start), np.array(end)
        f = np.clip(np.dot(xy - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
        best = min(best, float(np.linalg.norm(xy - (a + f * (b - a)))))
    return best


def test_the_gesture_shown_is_each_segments_own() -> None:
    """gesture_at (what the fake glove shows) names each segment's gesture, None for "none",
    and agrees with the whole operator sample at every time of the session."""
    scenario = load_scenario(PAPER)
    start = 0.0
    for segment in scenario.spec.segments:
        expected = None if segment.gesture == "none" else segment.gesture
        for t in np.linspace(start, start + segment.duration_s, 7, endpoint=False):
            assert scenario.gesture_at(t) == expected == scenario.at(t).gesture
        start += segment.duration_s
    assert scenario.gesture_at(start + 10.0) == scenario.gesture_at(start - 1e-6)  # then held


def test_paper_experiment() -> None:
    """Engage, Spherical to the valve round the ladder, Operation/Locking at the valve, Cartesian
    out through a right turn, exit; the robot follows with the first-order lag of eq. (1).
    """
    scenario = load_scenario(PAPER)
    world = scenario.spec.world
    assert world.valve is not None
    valve = world.valve
    core = Core(CONFIG)
    robot_p = np.array(world.robot_start_m)
    robot_q = parse_attitude(world.robot_start_attitude)
    tool = np.array(CONFIG.robot.end_effector_offset_m)
    dt = 1.0 / RATE_HZ
    changes: list[tuple[float, str, str]] = []
    turning = (scenario.span("turn_valve")[0], scenario.span("hold_turned")[1])
    for s in scenario.samples(RATE_HZ):
        assert np.linalg.norm(s.hand_p - s.shoulder_p) <= 0.45  # as in the paper
        core.on_mocap(
            s.t,
            {
                "robot": PoseSample(robot_p.copy(), robot_q.copy(), True, s.t),
                "hand": PoseSample(s.hand_p, s.hand_q, True, s.t),
                "shoulder": PoseSample(s.shoulder_p, UNIT_Q, True, s.t),
            },
        )
        core.on_glove(s.t, flexion_showing(s.gesture, CONFIG.glove))
        result = core.tick(s.t)
        assert result.target_p is not None and result.target_q is not None
        assert result.faults == ()  # no stale input, and no safety limit ever needed
        changes += [
            (e.t, e.from_mode, e.to_mode) for e in result.events if isinstance(e, ModeChanged)
        ]
        for box in world.obstacles:
            assert distance_to_box(robot_p, box.center_m, box.size_m) > ROBOT_RADIUS_M
        if turning[0] <= s.t < turning[1]:  # fork in the valve, within the docking tolerance
            tip = robot_p + rotate(robot_q, tool)
            assert np.linalg.norm(tip - valve.position_m) < valve.tolerance_m
            fork = rotate(robot_q, (0.0, 0.0, 1.0))
            assert np.dot(fork, valve.axis) > math.cos(math.radians(valve.tolerance_deg))
        if result.mode == "cartesian":
            assert distance_to_polyline(robot_p[:2], world.corridor_m) < world.corridor_width_m / 2
        robot_p = robot_p + dt / T_P_S * (result.target_p - robot_p)
        robot_q = turn_toward(
            robot_q, result.target_q, dt / T_Q_S * quat_error_angle(robot_q, result.target_q)
        )

    modes = ["operation", "spherical", "operation", "locking", "operation", "cartesian", "idle"]
    assert [to for _, _, to in changes] == modes
    assert ["idle", *modes] == ["idle", *scenario.expected_modes()]
    gestures = ["engage", "to_spherical", "to_operation", "to_locking", "to_operation_again",
                "to_cartesian", "exit"]  # fmt: skip
    for (t, _, _), name in zip(changes, gestures, strict=True):  # each after a 3.0 s hold
        assert t == pytest.approx(scenario.span(name)[0] + 3.0, abs=0.5 / RATE_HZ)
    # Cartesian out: leg 1 along -y to y = -0.4988, right turn, leg 2 along -x to x = 1.2000
    np.testing.assert_allclose(robot_p, [1.2000, -0.4988, 1.0], atol=0.005)


def test_the_brisk_operation_scenario_moves_the_hand_at_0_3_m_s_and_45_deg_s() -> None:
    brisk = load_scenario(PAPER.with_name("operation_brisk.toml"))
    dt = 0.005
    samples = list(brisk.samples(1.0 / dt))
    speed = [np.linalg.norm(b.hand_p - a.hand_p) / dt for a, b in itertools.pairwise(samples)]
    rate = [
        math.degrees(quat_error_angle(a.hand_q, b.hand_q)) / dt
        for a, b in itertools.pairwise(samples)
    ]
    assert max(speed) == pytest.approx(0.3, rel=0.02)
    assert max(rate) == pytest.approx(45.0, rel=0.02)
    turned = {round(math.degrees(quat_error_angle(s.hand_q, UNIT_Q))) for s in samples}
    assert {60, 90} <= turned
    assert brisk.expected_modes() == ["operation", "idle"]
