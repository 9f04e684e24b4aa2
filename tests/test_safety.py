"""Safety: the input door, staleness, level hover, and the keep-out, geofence and rate limit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.telemetry import GEOFENCE, KEEPOUT, ROBOT_OUTSIDE_GEOFENCE, TRACKING_DIVERGED
from teleopd.config import SafetyConfig
from teleopd.geometry import euler_to_quat, quat_error_angle, quat_from_axis_angle
from teleopd.safety import (
    BodyTrack,
    Failsafe,
    PoseSample,
    RobotWatch,
    SafetyFilter,
    flexion_problem,
    level_attitude,
    pose_problem,
    turn_toward,
)
from tests.helpers import v

UNIT_Q = np.array([1.0, 0.0, 0.0, 0.0])
SAFETY = SafetyConfig()  # box x ±3.5, y ±3, z 0..2; keep-out 1.5 m; 1 m/s; 1.5 rad/s
RATE_HZ = 50.0
STEP_M = 1.0 / 50.0  # max_speed_m_s / rate_hz = 0.02 m per tick
TURN_RAD = 1.5 / 50.0  # 0.03 rad per tick
Z = (0.0, 0.0, 1.0)


def sample(
    p: object = (0.0, 0.0, 1.0), q: object = UNIT_Q, valid: bool = True, t: float = 0.0
) -> PoseSample:
    """A pose sample with defaults."""
    return PoseSample(np.asarray(p, dtype=float), np.asarray(q, dtype=float), valid, t)


def started(p: np.ndarray, q: np.ndarray = UNIT_Q, config: SafetyConfig = SAFETY) -> SafetyFilter:
    """A filter whose last target is (p, q) at t = 0."""
    f = SafetyFilter(config, RATE_HZ)
    f.start(p, q, None, 0.0)
    return f


# --- the door --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("s", "now", "expected"),
    [
        (sample(), 0.0, None),
        (sample(q=(0.0, 0.0, 0.0, 1.0)), 0.0, None),
        (sample(p=(math.nan, 0.0, 1.0)), 0.0, "non_finite_position"),
        (sample(p=(math.inf, 0.0, 1.0)), 0.0, "non_finite_position"),
        (sample(q=(math.nan, 0.0, 0.0, 0.0)), 0.0, "non_finite_quaternion"),
        (sample(q=(0.9, 0.0, 0.0, 0.0)), 0.0, "non_unit_quaternion"),  # norm 0.9
        (sample(q=(0.0, 0.0, 0.0, 0.0)), 0.0, "non_unit_quaternion"),
        (sample(p=(0.0, 1.0)), 0.0, "bad_shape"),
        (sample(t=math.nan), 0.0, "bad_time"),
        (sample(t=1.0), 0.5, "bad_time"),  # from the future
        (sample(p=(math.nan,) * 3, q=(0.0,) * 4, valid=False), 0.0, None),  # untracked: no values
    ],
)
def test_pose_door(s: PoseSample, now: float, expected: str | None) -> None:
    """Non-finite or non-unit values, wrong shapes and bad times are refused, by reason."""
    assert pose_problem(s, now) == expected


@pytest.mark.parametrize(
    ("flexion", "expected"),
    [
        ([0.1] * 5, None),
        ([0.1] * 4, "bad_length"),
        ([0.1] * 6, "bad_length"),
        ([0.1, 0.1, math.nan, 0.1, 0.1], "non_finite_flexion"),
        ([0.1, 0.1, math.inf, 0.1, 0.1], "non_finite_flexion"),
    ],
)
def test_glove_door(flexion: list[float], expected: str | None) -> None:
    """Five finite flexion values are needed."""
    assert flexion_problem(flexion) == expected


def test_body_track_freshness() -> None:
    """Fresh while tracked and younger than the timeout; untracked is stale at once."""
    track = BodyTrack(0.2)
    assert not track.fresh(0.0)  # never seen
    assert track.update(sample(t=1.0))
    assert track.fresh(1.2)  # age 0.2 = timeout: still fresh
    assert not track.fresh(1.21)
    assert track.update(sample(p=(9.0, 9.0, 9.0), valid=False, t=1.1))
    assert not track.fresh(1.1)  # tracking lost
    assert track.last is not None and track.last.p.tolist() == [0.0, 0.0, 1.0]  # not used
    assert not track.update(sample(p=(5.0, 0.0, 0.0), t=1.05))  # older than newest: ignored
    assert track.update(sample(p=(1.0, 0.0, 1.0), t=1.3))
    assert track.fresh(1.3)
    assert track.last is not None and track.last.p.tolist() == [1.0, 0.0, 1.0]


# --- attitudes -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("q", "yaw"),
    [
        (euler_to_quat(0.0, 0.0, 0.5), 0.5),  # already level
        (euler_to_quat(0.0, 0.35, 0.5), 0.5),  # pitched 20 deg: yaw 0.5 kept exactly
        (euler_to_quat(-0.3, 0.0, -2.0), -2.0),  # rolled
        (quat_from_axis_angle((0.0, 1.0, 0.0), math.pi / 2), 0.0),  # pitched 90 deg (valve)
        (quat_from_axis_angle((1.0, 0.0, 0.0), math.pi), 0.0),  # upside down: no yaw, identity
    ],
)
def test_level_attitude_keeps_yaw(q: np.ndarray, yaw: float) -> None:
    """Level hover: roll = pitch = 0 with the yaw of the last attitude."""
    expected = quat_from_axis_angle(Z, yaw)
    assert quat_error_angle(level_attitude(q), expected) < 1e-9


def test_turn_toward_limits_the_angle() -> None:
    """Identity towards yaw 90 deg by at most 0.03 rad gives yaw 0.03; within reach, the goal."""
    goal = quat_from_axis_angle(Z, math.pi / 2)
    step = turn_toward(UNIT_Q, goal, 0.03)
    assert quat_error_angle(step, quat_from_axis_angle(Z, 0.03)) < 1e-9
    assert quat_error_angle(turn_toward(UNIT_Q, goal, 2.0), goal) < 1e-9
    assert (
        quat_error_angle(turn_toward(UNIT_Q, -goal, 0.03), step) < 1e-9
    )  # -q is the same attitude


def test_failsafe_ladder() -> None:
    """Hold the last target; past level_hover_after_s (0.5 s) hover level where the robot was."""
    fs = Failsafe(SAFETY)
    tilted = euler_to_quat(0.2, 0.1, 1.0)
    fs.enter((v(1.0, 1.0, 1.0), UNIT_Q), sample(p=(1.2, 1.0, 0.9), q=tilted, t=10.0), 10.1)
    p, q, level = fs.target(10.3)
    assert (p.tolist(), q.tolist(), level) == ([1.0, 1.0, 1.0], UNIT_Q.tolist(), False)
    p, q, level = fs.target(10.51)  # robot pose 0.51 s old
    assert level and p.tolist() == [1.2, 1.0, 0.9]
    assert quat_error_angle(q, level_attitude(tilted)) < 1e-12


# --- the filter: worked cases ----------------------------------------------------------------


def test_rate_limit_and_geofence() -> None:
    """A target outside the box is clamped to it, then approached at 0.02 m per tick."""
    f = started(v(3.4, 0.0, 1.0))
    out = f.apply(v(5.0, 0.0, 1.0), UNIT_Q, None, 0.02)
    assert GEOFENCE in out.flags
    np.testing.assert_allclose(out.p, [3.42, 0.0, 1.0], atol=1e-12)  # 3.4 + 0.02
    for k in range(2, 60):  # the goal (3.5, 0, 2) is 1.0032 m away: 51 more steps
        out = f.apply(v(5.0, 0.0, 3.0), UNIT_Q, None, 0.02 * k)
    np.testing.assert_allclose(out.p, [3.5, 0.0, 2.0], atol=1e-12)  # clamped at x and z max


def test_rate_limit_uses_elapsed_time() -> None:
    """Two ticks at the same time: no motion on the second; a late tick still moves one step."""
    f = started(v(0.0, 0.0, 1.0))
    first = f.apply(v(1.0, 0.0, 1.0), UNIT_Q, None, 0.02)
    again = f.apply(v(1.0, 0.0, 1.0), UNIT_Q, None, 0.02)
    assert first.p.tolist() == again.p.tolist()
    late = f.apply(v(1.0, 0.0, 1.0), UNIT_Q, None, 5.0)
    np.testing.assert_allclose(late.p, [0.04, 0.0, 1.0], atol=1e-12)


def test_angular_rate_limit() -> None:
    """Yaw 90 deg asked at once: 0.03 rad per tick (1.5 rad/s at 50 Hz)."""
    f = started(v(0.0, 0.0, 1.0))
    goal = quat_from_axis_angle(Z, math.pi / 2)
    out = f.apply(v(0.0, 0.0, 1.0), goal, None, 0.02)
    assert quat_error_angle(out.q, quat_from_axis_angle(Z, 0.03)) < 1e-9


def test_keepout_projects_radially() -> None:
    """Hand at the origin, target asked 1 m away: it stops on the 1.5 m rim, on the same ray."""
    f = started(v(2.0, 0.0, 1.0))
    hand = v(0.0, 0.0, 1.3)
    out = f.apply(v(1.0, 0.0, 1.0), UNIT_Q, hand, 0.02)
    assert KEEPOUT in out.flags
    np.testing.assert_allclose(out.p, [1.98, 0.0, 1.0], atol=1e-12)  # 2.0 - 0.02 towards 1.5
    for k in range(2, 40):
        out = f.apply(v(1.0, 0.0, 1.0), UNIT_Q, hand, 0.02 * k)
    np.testing.assert_allclose(out.p, [1.5, 0.0, 1.0], atol=1e-12)


def test_keepout_hand_directly_under_target() -> None:
    """Target straight above the hand: it goes out on the side of the last target."""
    f = started(v(0.0, 2.0, 1.0))
    hand = v(0.0, 0.0, 1.3)
    for k in range(1, 60):  # (0, 2, 1) -> (0, 1.5, 1.8) is 0.943 m: 48 steps
        out = f.apply(v(0.0, 0.0, 1.8), UNIT_Q, hand, 0.02 * k)
    np.testing.assert_allclose(out.p, [0.0, 1.5, 1.8], atol=1e-12)


def test_keepout_against_a_wall() -> None:
    """Hand 0.5 m from the x = 3.5 wall: the ray out is blocked, so the rim meets the wall.

    Rim-wall crossings: x = 3.5, y = ±sqrt(1.5² - 0.5²) = ±1.414214; the last target was on +y.
    """
    f = started(v(3.4, 2.0, 1.0))
    hand = v(3.0, 0.0, 1.3)
    for k in range(1, 60):
        out = f.apply(v(3.4, 0.0, 1.0), UNIT_Q, hand, 0.02 * k)
    np.testing.assert_allclose(out.p, [3.5, math.sqrt(2.0), 1.0], atol=1e-9)


def test_keepout_covering_the_box() -> None:
    """A box smaller than the disc: the corner farthest from the hand (0.4, 0.4) is (1, 1)."""
    tiny = SafetyConfig(geofence_min_m=(0.0, 0.0, 0.0), geofence_max_m=(1.0, 1.0, 1.0))
    f = started(v(0.5, 0.5, 0.5), config=tiny)
    for k in range(1, 80):
        out = f.apply(v(0.5, 0.5, 0.5), UNIT_Q, v(0.4, 0.4, 0.5), 0.02 * k)
    np.testing.assert_allclose(out.p, [1.0, 1.0, 0.5], atol=1e-12)


def test_step_across_the_disc_slides_round_the_rim() -> None:
    """Target on the rim at (1.5, 0), goal straight across at (-2, 0): it goes round clockwise.

    The rim points within 0.02 m of (1.5, 0) span ±2·asin(0.02 / 3) = ±0.0133334 rad, so the
    first step lands on (1.5·cos 0.0133334, -1.5·sin 0.0133334) = (1.4998667, -0.0199996).
    """
    f = started(v(1.5, 0.0, 1.0))
    hand = v(0.0, 0.0, 1.3)
    out = f.apply(v(-2.0, 0.0, 1.0), UNIT_Q, hand, 0.02)
    angle = 2.0 * math.asin(0.02 / 3.0)
    np.testing.assert_allclose(
        out.p, [1.5 * math.cos(angle), -1.5 * math.sin(angle), 1.0], atol=1e-12
    )
    prev = out.p
    for k in range(2, 400):
        out = f.apply(v(-2.0, 0.0, 1.0), UNIT_Q, hand, 0.02 * k)
        assert np.linalg.norm(out.p[:2] - hand[:2]) >= 1.5 - 1e-9
        assert np.linalg.norm(out.p - prev) <= STEP_M + 1e-12
        prev = out.p
    np.testing.assert_allclose(out.p, [-2.0, 0.0, 1.0], atol=1e-12)  # got round


def test_hand_walking_onto_target_backs_it_away() -> None:
    """Hand 1 m from the target (inside 1.5 m): it backs away radially at 0.02 m per tick."""
    f = started(v(1.0, 0.0, 1.0))
    hand = v(0.0, 0.0, 1.3)
    out = f.apply(v(1.0, 0.0, 1.0), UNIT_Q, hand, 0.02)
    assert KEEPOUT in out.flags
    np.testing.assert_allclose(out.p, [1.02, 0.0, 1.0], atol=1e-12)


def test_hand_exactly_under_a_target_inside_the_disc() -> None:
    """Target straight above the hand, no last side to prefer: it backs away along +x."""
    f = started(v(0.0, 0.0, 1.0))
    out = f.apply(v(0.0, 0.0, 1.0), UNIT_Q, v(0.0, 0.0, 0.5), 0.02)
    np.testing.assert_allclose(out.p, [0.02, 0.0, 1.0], atol=1e-12)


@pytest.mark.parametrize(
    ("robot", "hand", "seed"),
    [
        ((1.0, 2.0, 1.0), None, (1.0, 2.0, 1.0)),
        ((5.0, -4.0, 2.5), None, (3.5, -3.0, 2.0)),  # outside the box: its nearest point
        ((0.5, 0.0, 1.0), (0.0, 0.0, 1.3), (1.5, 0.0, 1.0)),  # in the keep-out: to the rim
        ((0.0, 0.0, 1.0), (0.0, 0.0, 0.5), (1.5, 0.0, 1.0)),  # straight above the hand: +x
    ],
)
def test_start_seeds_at_the_nearest_safe_point(
    robot: tuple[float, ...], hand: tuple[float, ...] | None, seed: tuple[float, ...]
) -> None:
    """A (re-)seed at a robot pose is that pose moved into the box and out of the keep-out."""
    f = SafetyFilter(SAFETY, RATE_HZ)
    f.start(v(*robot), UNIT_Q, None if hand is None else v(*hand), 3.0)
    np.testing.assert_allclose(f.last[0], seed, atol=1e-12)
    out = f.apply(v(*robot), UNIT_Q, None if hand is None else v(*hand), 3.02)
    np.testing.assert_allclose(out.p, seed, atol=1e-12)  # the mode's own target: no step


def test_robot_watch_geofence_margin() -> None:
    """robot_outside_geofence only beyond 0.3 m outside the box (any side, by distance)."""
    watch = RobotWatch(SAFETY)
    for p, outside in [((3.79, 0.0, 1.0), False), ((3.81, 0.0, 1.0), True),
                       ((0.0, 0.0, -0.31), True), ((3.7, 3.2, 1.0), False),
                       ((3.75, 3.25, 1.0), True)]:  # fmt: skip
        faults = watch.update(0.0, v(*p), True, v(*p))
        assert (ROBOT_OUTSIDE_GEOFENCE in faults) is outside, p


def test_robot_watch_divergence_timing() -> None:
    """More than 1 m off from 0.0: raised at 1.0; back within it from 1.5: cleared at 2.5. A tick
    without a fresh pose restarts the clock but keeps the fault as it was."""
    watch = RobotWatch(SAFETY)
    target = v(0.0, 0.0, 1.0)
    off, near = v(1.01, 0.0, 1.0), v(0.99, 0.0, 1.0)
    assert watch.update(0.0, off, True, target) == set()
    assert watch.update(0.98, off, True, target) == set()
    assert watch.update(1.0, off, True, target) == {TRACKING_DIVERGED}
    assert watch.update(1.5, near, True, target) == {TRACKING_DIVERGED}
    assert watch.update(1.6, near, False, target) == {TRACKING_DIVERGED}  # stale: clock stops
    assert watch.update(1.7, near, True, target) == {TRACKING_DIVERGED}
    assert watch.update(2.68, near, True, target) == {TRACKING_DIVERGED}
    assert watch.update(2.7, near, True, target) == set()
    assert watch.update(2.72, off, True, target) == set()  # the clock starts again
    assert watch.update(3.7, near, True, target) == set()


# --- the filter: properties ------------------------------------------------------------------

coord = st.floats(-6.0, 6.0, allow_nan=False)
point = st.tuples(coord, coord, st.floats(-1.0, 3.0, allow_nan=False))
unit_q = st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4).filter(
    lambda q: np.linalg.norm(q) > 0.1
)
tick = st.tuples(
    point,  # the mode's target
    unit_q,
    st.one_of(st.none(), point),  # the hand (None: never seen)
    st.sampled_from([0.02, 0.02, 0.02, 0.01, 0.05, 0.0]),  # time since the last tick
)


@pytest.mark.fuzz
@settings(max_examples=200, deadline=None)
@given(start=point, ticks=st.lists(tick, min_size=1, max_size=60))
def test_filter_invariants(start: tuple[float, float, float], ticks: list) -> None:
    """Whatever is asked: finite, inside the box, rate-limited, and never entering the keep-out.

    The hand here jumps anywhere, so the disc can land on the target; then the target must
    not get any closer to the hand (it backs away at the speed limit).
    """
    f = started(v(*start))
    lo, hi = np.array(SAFETY.geofence_min_m), np.array(SAFETY.geofence_max_m)
    prev_p, prev_q = f.last
    now = 0.0
    for target, q, hand, dt in ticks:
        now += dt
        out = f.apply(
            v(*target), np.array(q) / np.linalg.norm(q), None if hand is None else v(*hand), now
        )
        allowed = min(dt, 1.0 / RATE_HZ)
        assert np.all(np.isfinite(out.p)) and np.all(np.isfinite(out.q))
        assert np.all(out.p >= lo - 1e-12) and np.all(out.p <= hi + 1e-12)
        assert np.linalg.norm(out.p - prev_p) <= 1.0 * allowed + 1e-9
        assert quat_error_angle(out.q, prev_q) <= 1.5 * allowed + 1e-6
        if hand is not None:
            before = np.linalg.norm(prev_p[:2] - np.array(hand[:2]))
            after = np.linalg.norm(out.p[:2] - np.array(hand[:2]))
            if before >= 1.5:
                assert after >= 1.5 - 1e-9
            else:
                assert after >= before - 1e-9
        prev_p, prev_q = out.p, out.q


CONTROL_HZ = 120.0  # Motive at 120 Hz: a control tick on every frame


def mode_tick_times(seconds: float) -> list[float]:
    """When 50 Hz mode ticks run: in the first 120 Hz control tick at or after each deadline."""
    control = 1.0 / CONTROL_HZ
    times = []
    for k in range(1, int(seconds * RATE_HZ)):
        deadline = k / RATE_HZ
        times.append(math.ceil(deadline / control - 1e-9) * control)
    return times


@pytest.mark.parametrize("late_s", [0.0, 1.0 / CONTROL_HZ])
def test_mode_ticks_on_control_ticks_keep_the_speed_limit_with_the_late_allowance(
    late_s: float,
) -> None:
    """A target running off at twice the speed limit, asked at 50 Hz mode ticks that run on 120
    Hz control ticks (11.7-28.3 ms apart): with the allowance of one control period the target
    moves at the speed limit on average, each step within the limit x min(dt, period +
    late_s); without it the early ticks after late ones cost speed."""
    f = SafetyFilter(SAFETY, RATE_HZ, late_s)
    f.start(v(0.0, 0.0, 1.0), UNIT_Q, None, 0.0)
    times = mode_tick_times(2.0)
    prev_t, prev_p = 0.0, v(0.0, 0.0, 1.0)
    for t in times:
        out = f.apply(v(2.0 * SAFETY.max_speed_m_s * t, 0.0, 1.0), UNIT_Q, None, t)
        allowed = SAFETY.max_speed_m_s * min(t - prev_t, 1.0 / RATE_HZ + late_s)
        assert np.linalg.norm(out.p - prev_p) <= allowed + 1e-9
        prev_t, prev_p = t, out.p
    speed = float(prev_p[0]) / times[-1]
    if late_s:
        assert speed == pytest.approx(SAFETY.max_speed_m_s, rel=0.01)
    else:
        assert speed < 0.95 * SAFETY.max_speed_m_s


@settings(max_examples=200, deadline=None)
@given(robot=point, hand=st.one_of(st.none(), point))
def test_seed_is_in_the_box_and_out_of_the_keepout(
    robot: tuple[float, float, float], hand: tuple[float, float, float] | None
) -> None:
    """Wherever the robot is found: the seed is in the box, outside the disc, the robot's pose
    clamped to the box if that is outside the disc, at its clamped height always."""
    f = SafetyFilter(SAFETY, RATE_HZ)
    f.start(v(*robot), UNIT_Q, None if hand is None else v(*hand), 0.0)
    seed = f.last[0]
    lo, hi = np.array(SAFETY.geofence_min_m), np.array(SAFETY.geofence_max_m)
    clamped = np.clip(v(*robot), lo, hi)
    assert np.all(seed >= lo - 1e-12) and np.all(seed <= hi + 1e-12)
    assert seed[2] == clamped[2]
    if hand is None or np.linalg.norm(clamped[:2] - v(*hand)[:2]) >= 1.5:
        np.testing.assert_allclose(seed, clamped, atol=1e-12)
    else:
        assert np.linalg.norm(seed[:2] - v(*hand)[:2]) >= 1.5 - 1e-9


@settings(max_examples=100, deadline=None)
@given(
    start=point,
    hand=point,
    targets=st.lists(point, min_size=1, max_size=40),
)
def test_still_hand_keepout_always_holds(
    start: tuple[float, float, float], hand: tuple[float, float, float], targets: list
) -> None:
    """With the hand still, once the target is out of the disc it stays out, whatever is asked."""
    f = started(v(*start))
    h = v(*hand)
    outside = False
    for k, target in enumerate(targets, start=1):
        out = f.apply(v(*target), UNIT_Q, h, 0.02 * k)
        distance = np.linalg.norm(out.p[:2] - h[:2])
        if outside:
            assert distance >= 1.5 - 1e-9
        outside = outside or distance >= 1.5 - 1e-9
