"""The core: mode machine, engagement, fault reactions, and properties over random sessions.

Ticks at 50 Hz (t = k / 50); every tick first gets that tick's samples. Defaults: hold_s 3.0,
glove timeout 0.5 s; hand and shoulder timeout 0.2 s, robot 0.1 s, level hover after 0.5 s, a
failsafe of at most 0.3 s ridden through if the robot is found within 0.15 m of the held target;
target limits 0.02 m and 0.03 rad per tick; keep-out 1.5 m; robot_outside_geofence beyond
0.3 m outside the box; tracking_diverged after 1 s more than 1 m off the target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from protocol.telemetry import (
    BAD_GLOVE,
    BAD_POSE,
    FC_HEARTBEAT_LOST,
    GEOFENCE,
    GLOVE_STALE,
    HAND_STALE,
    KEEPOUT,
    LEVEL_HOVER,
    NO_ROBOT_POSE,
    ROBOT_OUTSIDE_GEOFENCE,
    ROBOT_STALE,
    SHOULDER_STALE,
    TRACKING_DIVERGED,
)
from teleopd.config import (
    Config,
    ConfigError,
    EngageConfig,
    ModesConfig,
    OperationConfig,
    SafetyConfig,
    parse_config,
)
from teleopd.core import (
    DISENGAGING,
    Alignment,
    Core,
    EngageRefused,
    FaultCleared,
    FaultRaised,
    ModeChanged,
    PoseSample,
    TickResult,
)
from teleopd.geometry import (
    euler_to_quat,
    quat_conj,
    quat_error_angle,
    quat_from_axis_angle,
    quat_mul,
    quat_to_euler,
)
from tests.helpers import v

PAPER_MAPPING = OperationConfig(filter="none")
"""The paper's Operation (no hand filter): targets are exact functions of the inputs here;
tests/test_hand_filter.py covers the filter, in Operation and in the core."""
CONFIG = Config(modes=ModesConfig(operation=PAPER_MAPPING))
DT = 0.02
UNIT_Q = np.array([1.0, 0.0, 0.0, 0.0])
LETTER = {"C": 2.0, "E": 0.1}
RELAXED = [0.8] * 5  # every finger undetermined
GESTURE_OF_MODE = {"operation": "operation", "locking": "locking", "spherical": "spherical",
                   "cartesian": "cartesian", "idle": "exit"}  # fmt: skip
LO, HI = np.array(CONFIG.safety.geofence_min_m), np.array(CONFIG.safety.geofence_max_m)


def yaw(deg: float) -> np.ndarray:
    """Level attitude with a yaw in degrees."""
    return quat_from_axis_angle((0.0, 0.0, 1.0), math.radians(deg))


def flex(gesture: str | None) -> list[float]:
    """Flexion values showing a gesture's configured pattern (None: relaxed)."""
    if gesture is None:
        return RELAXED
    return [LETTER[c] for c in getattr(CONFIG.glove.patterns, gesture)]


@dataclass
class Rig:
    """Feeds a Core at 50 Hz: what is sent each tick is whatever the fields say then.

    Layout: robot hovering at (0, 0, 1), level; the operator's shoulder at (-2.3, 0, 1.4) and hand
    at (-2.0, 0, 1.3), level, 2 m from the robot (outside the 1.5 m keep-out).
    """

    config: Config = CONFIG
    robot_p: np.ndarray = field(default_factory=lambda: v(0.0, 0.0, 1.0))
    robot_q: np.ndarray = field(default_factory=lambda: UNIT_Q.copy())
    hand_p: np.ndarray = field(default_factory=lambda: v(-2.0, 0.0, 1.3))
    hand_q: np.ndarray = field(default_factory=lambda: UNIT_Q.copy())
    shoulder_p: np.ndarray = field(default_factory=lambda: v(-2.3, 0.0, 1.4))
    gesture: str | None = None
    send: set[str] = field(default_factory=lambda: {"robot", "hand", "shoulder", "glove"})
    untracked: set[str] = field(default_factory=set)
    link_faults: tuple[str, ...] = ()
    k: int = 0
    results: list[TickResult] = field(default_factory=list)

    def __post_init__(self) -> None:
        """Make the core."""
        self.core = Core(self.config)

    @property
    def t(self) -> float:
        """Time of the next tick."""
        return self.k * DT

    def run(self, seconds: float) -> TickResult:
        """Tick for this long (rounded to whole ticks); the last result."""
        for _ in range(round(seconds / DT)):
            self.tick()
        return self.results[-1]

    def run_until(self, t: float) -> TickResult:
        """Tick up to and including time t."""
        for _ in range(round(t / DT) + 1 - self.k):
            self.tick()
        return self.results[-1]

    def tick(self) -> TickResult:
        """Send this tick's samples and tick once."""
        t = self.t
        poses = {"robot": (self.robot_p, self.robot_q), "hand": (self.hand_p, self.hand_q),
                 "shoulder": (self.shoulder_p, UNIT_Q)}  # fmt: skip
        bodies = {
            name: PoseSample(p.copy(), q.copy(), name not in self.untracked, t)
            for name, (p, q) in poses.items()
            if name in self.send
        }
        self.core.on_mocap(t, bodies)  # type: ignore[arg-type]
        if "glove" in self.send:
            self.core.on_glove(t, flex(self.gesture))
        result = self.core.tick(t, self.link_faults)
        self.results.append(result)
        self.k += 1
        return result

    def changes(self) -> list[tuple[float, str, str, str]]:
        """Every mode change so far: (t, from, to, reason)."""
        return [
            (round(e.t, 9), e.from_mode, e.to_mode, e.reason)
            for r in self.results
            for e in r.events
            if isinstance(e, ModeChanged)
        ]

    def refusals(self) -> list[tuple[float, str, str]]:
        """Every refused switch so far: (t, mode, reason)."""
        return [
            (round(e.t, 9), e.mode, e.reason)
            for r in self.results
            for e in r.events
            if isinstance(e, EngageRefused)
        ]

    def engage(self) -> None:
        """Show the Operation gesture from now for 3 s, then relax: Operation is entered."""
        self.show("operation")
        assert self.core.mode == "operation"

    def show(self, gesture: str) -> None:
        """Hold a gesture for 3 s (one tick more), then relax."""
        self.gesture = gesture
        self.run(3.0 + DT)
        self.gesture = None


# --- start, idle, engagement -----------------------------------------------------------------


def test_no_robot_pose_no_target() -> None:
    """Before any robot pose there is no target, and the fault says so."""
    rig = Rig(send={"hand", "shoulder", "glove"})
    result = rig.tick()
    assert (result.mode, result.target_p, result.target_q) == ("idle", None, None)
    assert NO_ROBOT_POSE in result.faults
    assert FaultRaised(0.0, NO_ROBOT_POSE, "") in result.events


def test_idle_holds_first_robot_pose_and_ignores_the_hand() -> None:
    """Idle: the target stays at the robot's first pose while robot and hand move."""
    rig = Rig()
    first = rig.tick()
    np.testing.assert_array_equal(first.target_p, [0.0, 0.0, 1.0])
    for k in range(100):
        rig.robot_p = v(0.004 * k, 0.0, 1.0)
        rig.hand_p = v(-2.0, 0.01 * k, 1.3 + 0.002 * k)
        rig.hand_q = yaw(0.5 * k)
        result = rig.tick()
        np.testing.assert_array_equal(result.target_p, [0.0, 0.0, 1.0])
        np.testing.assert_array_equal(result.target_q, UNIT_Q)
    assert result.mode == "idle" and result.faults == ()


def test_engage_after_hold_with_alignment() -> None:
    """Aligned from t = 0 (ready at 2.0), Operation gesture from t = 0: engaged at t = 3.0."""
    rig = Rig(gesture="operation")
    assert rig.run_until(2.98).mode == "idle"
    result = rig.tick()
    assert result.mode == "operation" and result.hold_remaining_s == 0.0
    assert rig.changes() == [(3.0, "idle", "operation", "gesture")]


def test_hold_progress_in_tick_results() -> None:
    """At t = 1.5 the Operation gesture is half held."""
    rig = Rig(gesture="operation")
    result = rig.run_until(1.5)
    assert (result.gesture, result.hold_progress, result.hold_remaining_s) == (
        "operation",
        pytest.approx(0.5),
        pytest.approx(1.5),
    )


def test_engage_refused_until_aligned() -> None:
    """Hand yawed 60 deg (> 45): refused once at 3.0; aligned from 4.0, engaged at 4.0 + 2.0."""
    rig = Rig(gesture="operation", hand_q=yaw(60.0))
    rig.run_until(3.98)
    assert rig.core.mode == "idle"
    assert rig.refusals() == [(3.0, "operation", "not_aligned")]
    rig.hand_q = yaw(0.0)
    rig.run_until(5.98)
    assert rig.core.mode == "idle"
    rig.tick()
    assert rig.changes() == [(6.0, "idle", "operation", "gesture")]


@pytest.mark.parametrize(
    ("roll", "pitch", "yaw_deg", "engaged"),
    [
        (9.0, 0.0, 0.0, True),
        (11.0, 0.0, 0.0, False),
        (0.0, -9.0, 0.0, True),
        (0.0, -11.0, 0.0, False),
        (0.0, 0.0, 44.0, True),
        (0.0, 0.0, -46.0, False),
    ],
)
def test_alignment_limits(roll: float, pitch: float, yaw_deg: float, engaged: bool) -> None:
    """|roll|, |pitch| < 10 deg and |yaw| < 45 deg of the hand relative to the robot (yawed 90)."""
    robot_q = yaw(90.0)
    relative = euler_to_quat(*np.radians([roll, pitch, yaw_deg]))
    rig = Rig(gesture="operation", robot_q=robot_q, hand_q=quat_mul(robot_q, relative))
    assert (rig.run_until(3.0).mode == "operation") is engaged


angle = st.floats(-180.0, 180.0)


@settings(max_examples=300, deadline=None)
@example(robot=(0.0, 0.0, 90.0), relative=(0.0, 90.0, 30.0))  # gimbal lock
@example(robot=(0.0, 0.0, 90.0), relative=(10.0, 0.0, 0.0))  # on the roll limit
@given(
    robot=st.tuples(angle, st.floats(-89.0, 89.0), angle),
    relative=st.tuples(st.floats(-15.0, 15.0), st.floats(-15.0, 15.0), st.floats(-50.0, 50.0)),
)
def test_alignment_on_floats_decides_as_the_array_formula(robot: tuple, relative: tuple) -> None:
    """Alignment works on floats; its verdict and description are those of the array formula
    |euler(q_B* ∘ q_H)| < limits, also around the limits and at gimbal lock."""
    engage = CONFIG.modes.engage
    robot_q = euler_to_quat(*np.radians(robot))
    hand_q = quat_mul(robot_q, euler_to_quat(*np.radians(relative)))
    error = np.abs(quat_to_euler(quat_mul(quat_conj(robot_q), hand_q)))
    limits = np.radians([engage.max_roll_deg, engage.max_pitch_deg, engage.max_yaw_deg])
    alignment = Alignment(engage)
    for t in (0.0, engage.aligned_for_s):
        alignment.update(t, hand_q, robot_q)
    assert alignment.ready(engage.aligned_for_s) is bool(np.all(error < limits))
    roll, pitch, yaw_deg = np.degrees(error)
    described = alignment.describe(engage.aligned_for_s)
    assert described.startswith(f"roll {roll:.1f}, pitch {pitch:.1f}, yaw {yaw_deg:.1f} deg;")


def test_only_operation_engages() -> None:
    """Another mode's gesture in idle does not engage, and says so once."""
    rig = Rig(gesture="spherical")
    rig.run(5.0)
    assert rig.core.mode == "idle"
    assert rig.refusals() == [(3.0, "spherical", "not_engaged")]


def test_engage_needs_a_fresh_hand() -> None:
    """The hand untracked at the end of the hold: refused as hand_stale; engaged once fresh."""
    rig = Rig(gesture="operation")
    rig.run_until(2.9)
    rig.untracked = {"hand"}
    rig.run_until(3.5)
    assert rig.core.mode == "idle"
    assert rig.refusals() == [(3.0, "operation", "hand_stale")]
    rig.untracked = set()
    rig.run_until(5.48)  # alignment restarts with the fresh hand at 3.52: ready at 5.52
    assert rig.core.mode == "idle"
    rig.run_until(5.52)
    assert rig.changes() == [(5.52, "idle", "operation", "gesture")]


# --- switching between modes -----------------------------------------------------------------


def test_mode_sequence_by_gestures() -> None:
    """Each gesture shown 3.5 s (0.5 s relaxed between) switches 3.0 s after it starts.

    The hand rests at the shoulder + (0.3, 0, -0.1): inside Spherical's band (0.316 m) and
    Cartesian's stop zone (0.1 m), so nothing moves. Showing the current mode's gesture
    (locking again at 8.0) does nothing.
    """
    rig = Rig()
    script = ["operation", "locking", "locking", "cartesian", "spherical", "operation", "exit"]
    for gesture in script:
        rig.gesture = gesture
        rig.run(3.5)
        rig.gesture = None
        rig.run(0.5)
    assert rig.changes() == [
        (3.0, "idle", "operation", "gesture"),
        (7.0, "operation", "locking", "gesture"),
        (15.0, "locking", "cartesian", "gesture"),
        (19.0, "cartesian", "spherical", "gesture"),
        (23.0, "spherical", "operation", "gesture"),
        (27.0, "operation", "idle", "gesture"),
    ]


def test_exit_holds_the_current_robot_pose() -> None:
    """Exit: idle holds the robot's pose at the moment of the switch."""
    rig = Rig()
    rig.engage()
    rig.robot_p = v(0.3, 0.1, 1.1)
    rig.robot_q = yaw(10.0)
    rig.gesture = "exit"
    rig.run(3.0 + DT)
    rig.robot_p = v(0.5, 0.5, 0.5)  # later robot motion is not followed
    result = rig.run(2.0)
    assert result.mode == "idle"
    np.testing.assert_allclose(result.target_p, [0.3, 0.1, 1.1], atol=1e-12)
    assert quat_error_angle(result.target_q, yaw(10.0)) < 1e-9


@pytest.mark.parametrize(("every_entry", "mode"), [(True, "locking"), (False, "operation")])
def test_reentering_operation_needs_alignment(every_entry: bool, mode: str) -> None:
    """From Locking with the hand yawed 60 deg: refused by default, allowed if configured."""
    engage = EngageConfig(align_every_entry=every_entry)
    rig = Rig(config=Config(modes=ModesConfig(engage=engage, operation=PAPER_MAPPING)))
    rig.engage()
    rig.gesture = "locking"
    rig.run(3.5)
    rig.hand_q = yaw(60.0)
    rig.gesture = "operation"
    rig.run(3.5)
    assert rig.core.mode == mode
    assert (rig.refusals() == []) is (not every_entry)


# --- faults: each reaction within one tick ---------------------------------------------------


def spherical_rig() -> Rig:
    """A rig in Spherical mode with the arm extended forward (0.45 m: r grows 0.01 per tick)."""
    rig = Rig()
    rig.engage()
    rig.show("spherical")
    rig.hand_p = rig.shoulder_p + v(0.45, 0.0, 0.0)  # towards the robot, on its ray
    rig.run(0.5)
    assert rig.core.mode == "spherical"
    return rig


@pytest.mark.parametrize("how", ["timeout", "untracked"])
def test_stale_hand_freezes_the_target(how: str) -> None:
    """Hand lost at t_h: the target moves until the hand is stale, then freezes; resumes after.

    Timeout 0.2 s: the hand is still fresh at t_h + 0.2 and stale at t_h + 0.22 (next tick).
    Untracked: stale at the very next tick.
    """
    rig = spherical_rig()
    moving = [rig.tick().target_p for _ in range(2)]
    assert np.linalg.norm(moving[1] - moving[0]) > 0.005
    t_h = rig.t - DT
    if how == "timeout":
        rig.send = {"robot", "shoulder", "glove"}
        rig.run_until(t_h + 0.2)
    else:
        rig.untracked = {"hand"}
    before = rig.results[-1]
    assert HAND_STALE not in before.faults
    frozen = rig.tick()
    assert HAND_STALE in frozen.faults and FaultRaised(frozen.t, HAND_STALE, "") in frozen.events
    np.testing.assert_array_equal(frozen.target_p, before.target_p)
    still = rig.run(1.0)
    np.testing.assert_array_equal(still.target_p, before.target_p)
    assert still.mode == "spherical"
    rig.send, rig.untracked = {"robot", "hand", "shoulder", "glove"}, set()
    resumed = rig.tick()
    assert HAND_STALE not in resumed.faults
    assert np.linalg.norm(resumed.target_p - before.target_p) > 0.005


def test_stale_shoulder_freezes_spherical() -> None:
    """Shoulder lost in Spherical: frozen at the first stale tick."""
    rig = spherical_rig()
    rig.tick()
    rig.untracked = {"shoulder"}
    before = rig.results[-1]
    frozen = rig.tick()
    assert SHOULDER_STALE in frozen.faults
    np.testing.assert_array_equal(frozen.target_p, before.target_p)


def test_stale_shoulder_does_not_stop_operation() -> None:
    """Operation reads only the hand: it keeps following it without the shoulder."""
    rig = Rig()
    rig.engage()
    rig.send = {"robot", "hand", "glove"}
    rig.run(1.0)
    rig.hand_p = rig.hand_p + v(0.0, 0.01, 0.0)
    result = rig.tick()
    assert SHOULDER_STALE in result.faults
    np.testing.assert_allclose(result.target_p, [0.0, 0.01, 1.0], atol=1e-12)


def test_stale_robot_failsafe_ladder_and_recovery() -> None:
    """Robot lost: failsafe holding the target, level hover after 0.5 s, idle when back."""
    rig = Rig()
    rig.engage()
    rig.robot_q = euler_to_quat(0.0, 0.2, 0.5)  # pitched 0.2 rad, yaw 0.5 rad
    rig.hand_q = rig.robot_q.copy()
    held = rig.run(1.0)
    t_r = rig.t - DT  # last robot sample
    rig.send = {"hand", "shoulder", "glove"}
    rig.run_until(t_r + 0.1)
    assert rig.core.mode == "operation"  # age 0.1 s: still fresh
    rig.hand_p = rig.hand_p + v(0.5, 0.0, 0.0)  # the hand moves: not followed any more
    lost = rig.tick()  # age 0.12 s
    assert lost.mode == "failsafe" and ROBOT_STALE in lost.faults
    assert rig.changes()[-1] == (round(lost.t, 9), "operation", "failsafe", "robot_stale")
    np.testing.assert_array_equal(lost.target_p, held.target_p)
    np.testing.assert_array_equal(rig.run_until(t_r + 0.5).target_p, held.target_p)
    level = rig.tick()  # age 0.52 s
    assert LEVEL_HOVER in level.faults
    # heading for the level attitude with yaw 0.5 at 0.03 rad per tick
    goal = yaw(math.degrees(0.5))
    assert quat_error_angle(level.target_q, goal) < quat_error_angle(held.target_q, goal)
    assert quat_error_angle(rig.run(2.0).target_q, goal) < 1e-9
    rig.robot_p, rig.robot_q = v(0.3, 0.2, 1.0), yaw(20.0)
    rig.send = {"robot", "hand", "shoulder", "glove"}
    back = rig.tick()
    assert back.mode == "idle" and ROBOT_STALE not in back.faults
    assert rig.changes()[-1] == (round(back.t, 9), "failsafe", "idle", "robot_recovered")
    assert any(isinstance(e, FaultCleared) and e.fault == LEVEL_HOVER for e in back.events)
    for result in (back, rig.run(2.0)):  # where the robot is, at once and from then on
        np.testing.assert_array_equal(result.target_p, [0.3, 0.2, 1.0])
        assert quat_error_angle(result.target_q, yaw(20.0)) < 1e-9


@pytest.mark.parametrize(
    ("found", "target", "faults"),
    [
        ((5.0, 0.5, 1.0), (3.5, 0.5, 1.0), (ROBOT_OUTSIDE_GEOFENCE, GEOFENCE)),
        ((0.3, 0.2, 2.2), (0.3, 0.2, 2.0), (GEOFENCE,)),  # 0.2 m out: within the margin
        ((-1.2, 0.0, 1.0), (-0.5, 0.0, 1.0), (KEEPOUT,)),  # 0.8 m from the hand: to the rim
        ((-2.0, 0.0, 3.0), (-0.5, 0.0, 2.0), (ROBOT_OUTSIDE_GEOFENCE, KEEPOUT, GEOFENCE)),
    ],
    ids=["outside_x", "above_within_margin", "in_keepout", "above_the_hand"],
)
def test_robot_found_outside_the_geofence_or_in_the_keepout(
    found: tuple[float, ...], target: tuple[float, ...], faults: tuple[str, ...]
) -> None:
    """Found again outside the box or inside the keep-out (hand at (-2, 0, 1.3)): the target is
    the nearest point of the box outside the disc at once, and the fault says which limit."""
    rig = Rig()
    rig.run(1.0)
    rig.send = {"hand", "shoulder", "glove"}
    rig.run(1.0)
    assert rig.core.mode == "failsafe"
    rig.robot_p = v(*found)
    rig.send = {"robot", "hand", "shoulder", "glove"}
    back = rig.tick()
    assert back.mode == "idle"
    np.testing.assert_allclose(back.target_p, target, atol=1e-12)
    assert back.faults == faults


def test_failsafe_ignores_gestures_and_recovery_restarts_holds() -> None:
    """A gesture held through failsafe does not count: after recovery it needs 3 s afresh.

    Recovery at t_b resets the hold; the next glove sample (t_b + 0.02) starts a new one, which
    completes at t_b + 3.02.
    """
    rig = Rig()
    rig.engage()
    rig.send = {"hand", "shoulder", "glove"}
    rig.gesture = "exit"
    rig.run(4.0)
    assert rig.core.mode == "failsafe"
    rig.send = {"robot", "hand", "shoulder", "glove"}
    rig.gesture = "operation"
    back = rig.tick()
    assert back.mode == "idle"
    assert_hold_restarted_at(rig, back, "operation")


# --- a brief robot dropout is ridden through (resume_within_s 0.3, resume_max_drift_m 0.15) ---


def assert_hold_restarted_at(rig: Rig, back: TickResult, wanted: str) -> None:
    """The gesture shown throughout completes its hold 3.02 s after back, not before: the hold
    restarted there."""
    rig.run_until(back.t + 3.0)
    assert rig.core.mode == back.mode
    rig.tick()
    assert rig.changes()[-1] == (round(back.t + 3.02, 9), back.mode, wanted, "gesture")


def drop_robot(rig: Rig, ticks: int, how: str = "untracked") -> TickResult:
    """The robot's samples untracked (stale at once) or not sent (stale once 0.1 s old) for this
    many ticks, then sent as before; the last result of the dropout."""
    if how == "untracked":
        rig.untracked = {"robot"}
    else:
        rig.send = {"hand", "shoulder", "glove"}
    result = rig.run(ticks * DT)
    rig.untracked, rig.send = set(), {"robot", "hand", "shoulder", "glove"}
    return result


@pytest.mark.parametrize("how", ["untracked", "dropped"])
def test_brief_robot_dropout_resumes_operation_without_a_jump(how: str) -> None:
    """Robot gone 0.16 s in Operation, found 0.1 m off in x, the hand moved 0.1 m in y meanwhile:
    the failsafe returns to Operation, the target going on from the held one at the speed limit
    (no re-seed at the robot's pose) to where Operation from its t0 puts it."""
    rig = Rig()
    rig.engage()
    held = rig.run(0.5)
    np.testing.assert_allclose(held.target_p, [0.0, 0.0, 1.0], atol=1e-12)
    lost = drop_robot(rig, 8, how)
    assert lost.mode == "failsafe"
    np.testing.assert_array_equal(lost.target_p, held.target_p)
    rig.robot_p = v(0.1, 0.0, 1.0)
    rig.hand_p = rig.hand_p + v(0.0, 0.1, 0.0)
    back = rig.tick()
    assert back.mode == "operation" and ROBOT_STALE not in back.faults
    entered = rig.changes()[-2]
    assert entered[1:] == ("operation", "failsafe", "robot_stale")
    assert rig.changes()[-1] == (round(back.t, 9), "failsafe", "operation", "robot_resumed")
    np.testing.assert_allclose(back.target_p, [0.0, 0.02, 1.0], atol=1e-12)  # one 0.02 m step
    np.testing.assert_allclose(rig.run(0.5).target_p, [0.0, 0.1, 1.0], atol=1e-12)
    assert rig.core.mode == "operation"


def test_brief_robot_dropout_resumes_spherical_with_its_r() -> None:
    """Spherical with r growing 0.01 per tick along x: after a 0.16 s dropout, with the robot
    found 0.1 m nearer the shoulder than the held target, r goes on from where it was (re-entry
    would restart it at the robot's distance, 0.1 m shorter)."""
    rig = spherical_rig()
    held = rig.tick()
    rig.robot_p = held.target_p - v(0.1, 0.0, 0.0)
    lost = drop_robot(rig, 8)
    np.testing.assert_array_equal(lost.target_p, held.target_p)
    back = rig.tick()
    assert back.mode == "spherical"
    assert rig.changes()[-1] == (round(back.t, 9), "failsafe", "spherical", "robot_resumed")
    np.testing.assert_allclose(back.target_p, held.target_p + v(0.01, 0.0, 0.0), atol=1e-9)
    np.testing.assert_allclose(rig.tick().target_p, held.target_p + v(0.02, 0.0, 0.0), atol=1e-9)


def test_brief_robot_dropout_resumes_locking_on_its_locked_pose() -> None:
    """Locking after a dropout holds the pose it locked, not the robot's pose when found again."""
    rig = Rig()
    rig.engage()
    rig.show("locking")
    locked = rig.run(0.5)
    assert locked.mode == "locking"
    rig.robot_p = v(0.1, 0.05, 1.0)
    drop_robot(rig, 8)
    back = rig.tick()
    assert back.mode == "locking" and rig.changes()[-1][3] == "robot_resumed"
    for result in (back, rig.run(1.0)):
        np.testing.assert_array_equal(result.target_p, locked.target_p)


@pytest.mark.parametrize(("ticks", "mode"), [(15, "operation"), (16, "idle")])
def test_a_failsafe_longer_than_resume_within_s_goes_idle_at_the_robots_pose(
    ticks: int, mode: str
) -> None:
    """Untracked for 15 ticks (failsafe 0.30 s, the limit): resumed; 16 ticks (0.32 s): idle,
    the target re-seeded where the robot is found (0.1 m off), as after any long dropout."""
    rig = Rig()
    rig.engage()
    drop_robot(rig, ticks)
    rig.robot_p = v(0.1, 0.0, 1.0)
    back = rig.tick()
    assert back.mode == mode
    if mode == "idle":
        assert rig.changes()[-1] == (round(back.t, 9), "failsafe", "idle", "robot_recovered")
        np.testing.assert_array_equal(back.target_p, rig.robot_p)
    else:
        np.testing.assert_allclose(back.target_p, [0.0, 0.0, 1.0], atol=1e-12)


@pytest.mark.parametrize(("off_m", "mode"), [(0.14, "operation"), (0.16, "idle")])
def test_a_robot_found_farther_than_resume_max_drift_m_goes_idle(off_m: float, mode: str) -> None:
    """Found 0.14 m from the held target: resumed; 0.16 m (over 0.15): idle at its pose."""
    rig = Rig()
    rig.engage()
    drop_robot(rig, 5)
    rig.robot_p = v(0.0, off_m, 1.0)
    back = rig.tick()
    assert back.mode == mode
    expected = [0.0, 0.0, 1.0] if mode == "operation" else rig.robot_p
    np.testing.assert_allclose(back.target_p, expected, atol=1e-12)


def test_a_dropout_entered_from_idle_stays_idle() -> None:
    """Idle has nothing to resume: a brief dropout ends in idle at the robot's pose."""
    rig = Rig()
    rig.run(1.0)
    drop_robot(rig, 5)
    rig.robot_p = v(0.1, 0.0, 1.0)
    back = rig.tick()
    assert back.mode == "idle"
    assert rig.changes() == [
        (round(back.t - 5 * DT, 9), "idle", "failsafe", "robot_stale"),
        (round(back.t, 9), "failsafe", "idle", "robot_recovered"),
    ]
    np.testing.assert_array_equal(back.target_p, rig.robot_p)


@pytest.mark.parametrize("when", ["at_recovery", "during_the_failsafe"])
def test_a_disengaging_fault_at_or_during_a_brief_failsafe_goes_idle(when: str) -> None:
    """fc_heartbeat_lost raised on the tick the robot is found again, or standing for one tick
    of the failsafe and gone by then: idle at the robot's pose, not the mode left."""
    rig = Rig()
    rig.engage()
    rig.untracked = {"robot"}
    rig.run(2 * DT)
    if when == "during_the_failsafe":
        rig.link_faults = (FC_HEARTBEAT_LOST,)
    rig.tick()
    rig.link_faults = ()
    rig.run(2 * DT)
    rig.untracked = set()
    rig.robot_p = v(0.1, 0.0, 1.0)
    if when == "at_recovery":
        rig.link_faults = (FC_HEARTBEAT_LOST,)
    back = rig.tick()
    assert back.mode == "idle"
    assert rig.changes()[-1] == (round(back.t, 9), "failsafe", "idle", "robot_recovered")
    np.testing.assert_array_equal(back.target_p, rig.robot_p)


@pytest.mark.parametrize("how", ["one_tick", "same_instant"])
@pytest.mark.parametrize(("resume_within_s", "mode"), [(0.3, "operation"), (0.0, "idle")])
def test_resume_within_s_zero_disables_the_ride_through(
    resume_within_s: float, mode: str, how: str
) -> None:
    """resume_within_s = 0: a one-tick dropout in Operation ends in idle, and so does a failsafe
    that lasted no time at all (a fresh sample and a second tick at the same instant)."""
    rig = Rig(
        config=CONFIG.model_copy(update={"safety": SafetyConfig(resume_within_s=resume_within_s)})
    )
    rig.engage()
    rig.untracked = {"robot"}
    lost = rig.tick()
    assert lost.mode == "failsafe"
    t = lost.t if how == "same_instant" else rig.t
    rig.core.on_mocap(t, {"robot": PoseSample(rig.robot_p.copy(), UNIT_Q, True, t)})
    assert rig.core.tick(t).mode == mode


def test_a_failsafe_that_reached_the_level_hover_goes_idle() -> None:
    """robot_timeout_s 0.3, level hover after 0.35 s: the robot not sent from 1 tick past the
    engagement is stale at 0.32 s, level at 0.36 s and back at 0.38 s, so the failsafe lasted
    0.06 s (within resume_within_s) but it flew the level hover: idle."""
    safety = SafetyConfig(robot_timeout_s=0.3, level_hover_after_s=0.35, resume_within_s=0.3)
    rig = Rig(config=CONFIG.model_copy(update={"safety": safety}))
    rig.engage()
    drop_robot(rig, 18, "dropped")
    assert LEVEL_HOVER in rig.results[-1].faults
    back = rig.tick()
    assert back.mode == "idle" and rig.changes()[-1][3] == "robot_recovered"


def test_a_resume_restarts_the_gesture_hold() -> None:
    """The Locking gesture shown from 1 s before a dropout: the hold restarts at the resume (t_b)
    and completes at t_b + 3.02, not 3 s after it was first shown."""
    rig = Rig()
    rig.engage()
    rig.gesture = "locking"
    rig.run(1.0)
    drop_robot(rig, 5)
    back = rig.tick()
    assert back.mode == "operation"
    assert_hold_restarted_at(rig, back, "locking")


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"resume_within_s": 0.5}, "resume_within_s must be shorter than level_hover_after_s"),
        ({"level_hover_after_s": 0.2}, "resume_within_s must be shorter than level_hover_after_s"),
        ({"resume_within_s": -0.1}, "safety.resume_within_s"),
        ({"resume_max_drift_m": 0.0}, "safety.resume_max_drift_m"),
    ],
)
def test_ride_through_config_is_validated(values: dict[str, float], message: str) -> None:
    """resume_within_s must be >= 0 and shorter than level_hover_after_s; the drift positive."""
    with pytest.raises(ConfigError, match=message):
        parse_config({"safety": values}, "<test>")


def test_stale_glove_keeps_mode_and_blocks_switching() -> None:
    """Spherical shown 2 s, glove silent 0.6 s, shown again: switch 3 s after it resumes."""
    rig = Rig()
    rig.engage()
    start = rig.t
    rig.gesture = "spherical"
    rig.run(2.0)
    rig.send = {"robot", "hand", "shoulder"}
    last_glove = rig.t - DT
    rig.run_until(last_glove + 0.5)
    assert GLOVE_STALE not in rig.results[-1].faults
    stale = rig.tick()  # 0.52 s without glove data
    assert GLOVE_STALE in stale.faults and stale.mode == "operation" and stale.gesture is None
    rig.run_until(start + 2.6)
    rig.send = {"robot", "hand", "shoulder", "glove"}
    resumed = rig.t
    rig.run_until(resumed + 3.0 - DT)
    assert rig.core.mode == "operation"
    rig.tick()
    assert rig.changes()[-1] == (round(resumed + 3.0, 9), "operation", "spherical", "gesture")


def test_bad_poses_are_rejected_counted_and_never_used() -> None:
    """A moved hand with a non-unit quaternion, a NaN robot: counted, faulted, not used."""
    rig = Rig()
    rig.engage()
    before = rig.tick()
    t = rig.t
    rig.core.on_mocap(t, {"hand": PoseSample(v(-1.0, 0.0, 1.3), v(0.5, 0.0, 0.0, 0.0), True, t)})
    rig.core.on_mocap(t, {"robot": PoseSample(v(math.nan, 0.0, 1.0), UNIT_Q, True, t)})
    bad = rig.core.tick(t)
    assert BAD_POSE in bad.faults
    raised = [e for e in bad.events if isinstance(e, FaultRaised) and e.fault == BAD_POSE]
    assert raised == [FaultRaised(t, BAD_POSE, "robot: non_finite_position")]
    np.testing.assert_array_equal(bad.target_p, before.target_p)
    np.testing.assert_array_equal(bad.robot_p, [0.0, 0.0, 1.0])
    assert rig.core.rejected == {"non_unit_quaternion": 1, "non_finite_position": 1}
    rig.k += 1
    clean = rig.tick()
    assert BAD_POSE not in clean.faults and FaultCleared(clean.t, BAD_POSE) in clean.events


def test_bad_glove_samples_are_rejected() -> None:
    """Wrong length and NaN flexion are counted and faulted; the hold goes on without them."""
    rig = Rig(gesture="operation")
    rig.run_until(1.5)
    rig.core.on_glove(1.5, [0.1] * 4)
    rig.core.on_glove(1.5, [math.nan] * 5)
    assert rig.core.rejected == {"bad_length": 1, "non_finite_flexion": 1}
    result = rig.tick()
    assert BAD_GLOVE in result.faults
    assert rig.run_until(3.0).mode == "operation"


# --- disengaging faults: fc_heartbeat_lost, robot_outside_geofence, tracking_diverged --------


def test_fc_heartbeat_lost_leaves_the_mode_for_idle_at_the_robots_pose() -> None:
    """The link fault in Operation: idle at that tick, the target moving at the speed limit to
    where the robot is; the core does not report the link's fault itself (the Pilot does)."""
    rig = Rig()
    rig.engage()
    rig.hand_p = rig.hand_p + v(0.0, 0.3, 0.0)
    moved = rig.run(1.0)
    np.testing.assert_allclose(moved.target_p, [0.0, 0.3, 1.0], atol=1e-12)
    rig.link_faults = (FC_HEARTBEAT_LOST,)
    lost = rig.tick()
    assert lost.mode == "idle" and lost.faults == ()
    assert rig.changes()[-1] == (round(lost.t, 9), "operation", "idle", FC_HEARTBEAT_LOST)
    np.testing.assert_allclose(lost.target_p, [0.0, 0.28, 1.0], atol=1e-12)
    rig.hand_p = rig.hand_p + v(0.0, 0.5, 0.0)  # not followed any more
    np.testing.assert_allclose(rig.run(1.0).target_p, [0.0, 0.0, 1.0], atol=1e-12)


def test_fc_heartbeat_lost_refuses_every_gesture_and_a_fresh_hold_is_needed() -> None:
    """Operation gesture shown from 0 with the flight controller unheard: refused at 3.0 as
    fc_heartbeat_lost; heard again at 4.0 with the gesture still shown, the hold starts again
    with the next sample (4.02) and Operation engages at 7.02."""
    rig = Rig(gesture="operation", link_faults=(FC_HEARTBEAT_LOST,))
    rig.run_until(3.98)
    assert rig.refusals() == [(3.0, "operation", FC_HEARTBEAT_LOST)]
    rig.link_faults = ()
    rig.run_until(7.0)
    assert rig.core.mode == "idle"
    rig.tick()
    assert rig.changes() == [(7.02, "idle", "operation", "gesture")]


@pytest.mark.parametrize("fault", ["autopilot_unchecked", "autopilot_px4_no_actuator_control"])
def test_a_start_up_check_fault_refuses_engaging_and_leaves_a_mode(fault: str) -> None:
    """The autopilot check's link faults (autopilot_...) block as fc_heartbeat_lost does: the
    Operation hold completing at 3.0 is refused with the fault as reason; once the check
    passes a fresh hold engages; raised again in Operation, idle at that tick."""
    rig = Rig(gesture="operation", link_faults=(fault,))
    rig.run_until(3.98)
    assert rig.refusals() == [(3.0, "operation", fault)]
    assert rig.core.mode == "idle"
    rig.link_faults = ()
    rig.run_until(7.02)
    assert rig.changes() == [(7.02, "idle", "operation", "gesture")]
    rig.link_faults = (fault,)
    again = rig.tick()
    assert again.mode == "idle"
    assert rig.changes()[-1] == (round(again.t, 9), "operation", "idle", fault)


def test_fc_heartbeat_lost_is_the_reason_over_an_autopilot_fault() -> None:
    """Both stand (the check forgets the autopilot while the link is lost): the link's fault
    is the one named, since it is what the operator can act on first."""
    rig = Rig(gesture="operation", link_faults=("autopilot_unchecked", FC_HEARTBEAT_LOST))
    rig.run_until(3.0)
    assert rig.refusals() == [(3.0, "operation", FC_HEARTBEAT_LOST)]


def test_robot_outside_the_geofence_leaves_the_mode() -> None:
    """Measured 0.29 m outside the box: nothing; 0.31 m: robot_outside_geofence and idle at
    once, the target staying in the box and moving at the speed limit."""
    rig = Rig()
    rig.engage()
    rig.robot_p = v(0.0, 3.29, 1.0)
    inside = rig.tick()
    assert inside.mode == "operation" and inside.faults == ()
    rig.robot_p = v(0.0, 3.31, 1.0)
    out = rig.tick()
    assert out.mode == "idle" and ROBOT_OUTSIDE_GEOFENCE in out.faults
    assert rig.changes()[-1] == (round(out.t, 9), "operation", "idle", ROBOT_OUTSIDE_GEOFENCE)
    np.testing.assert_allclose(out.target_p, [0.0, 0.02, 1.0], atol=1e-12)
    assert GEOFENCE in out.faults  # idle holds the robot's pose, clamped into the box


def test_tracking_diverged_in_operation_holds_where_the_robot_is() -> None:
    """The robot stays put while its target goes 1.5 m away: once it has been more than 1 m
    off for 1 s, idle with the target where the robot is (a re-seed), and the fault clears
    after 1 s of holding there."""
    rig = Rig()
    rig.engage()
    rig.hand_p = rig.hand_p + v(0.0, 1.5, 0.0)
    rig.run(4.0)
    far = next(r for r in rig.results if np.linalg.norm(r.target_p - rig.robot_p) > 1.0)
    tripped_at = far.t + DT + 1.0  # the watch compares the robot with the last tick's target
    tripped = next(r for r in rig.results if TRACKING_DIVERGED in r.faults)
    assert tripped.t == pytest.approx(tripped_at)
    assert rig.changes()[-1] == (round(tripped.t, 9), "operation", "idle", TRACKING_DIVERGED)
    np.testing.assert_array_equal(tripped.target_p, rig.robot_p)
    cleared = next(r for r in rig.results if FaultCleared(r.t, TRACKING_DIVERGED) in r.events)
    assert cleared.t == pytest.approx(tripped.t + DT + 1.0)
    np.testing.assert_array_equal(rig.results[-1].target_p, rig.robot_p)
    assert rig.core.mode == "idle"


def test_tracking_diverged_in_idle_reseeds_and_blocks_engaging() -> None:
    """Idle, the robot carried 1.5 m away at 1.0 while the Operation gesture is shown from 0:
    diverged at 2.0 (the target jumps to the robot, no mode change), so the hold completing at
    3.0 is refused; cleared at 3.02, after which the gesture must be held afresh (6.04)."""
    rig = Rig(gesture="operation")
    rig.run_until(0.98)
    rig.robot_p = v(1.5, 0.0, 1.0)
    before = rig.run_until(1.98)
    np.testing.assert_array_equal(before.target_p, [0.0, 0.0, 1.0])
    tripped = rig.tick()
    assert TRACKING_DIVERGED in tripped.faults and rig.changes() == []
    np.testing.assert_array_equal(tripped.target_p, [1.5, 0.0, 1.0])
    rig.run_until(3.0)
    assert rig.refusals() == [(3.0, "operation", TRACKING_DIVERGED)]
    assert FaultCleared(3.02, TRACKING_DIVERGED) in rig.tick().events
    rig.run_until(6.02)
    assert rig.core.mode == "idle"
    rig.tick()
    assert rig.changes() == [(6.04, "idle", "operation", "gesture")]


# --- properties over random sessions ---------------------------------------------------------

FAULTS_TO_INJECT = [
    "robot_drop",  # no robot samples
    "robot_untracked",
    "robot_blips",  # untracked for the first "blip" ticks of every 25: brief failsafes
    "robot_pushed",  # the robot is dragged at "push" m/s, faster than it follows its target
    "hand_drop",
    "hand_untracked",
    "hand_bad",  # NaN positions
    "shoulder_drop",
    "glove_drop",
    "glove_bad",  # NaN flexion
    "fc_lost",  # the link fault fc_heartbeat_lost
]
segments = st.fixed_dictionaries(
    {
        "ticks": st.one_of(st.integers(1, 60), st.integers(150, 190)),
        "gesture": st.sampled_from(
            [None, "operation", "cartesian", "spherical", "locking", "exit"]
        ),
        "hand_v": st.tuples(*[st.floats(-1.5, 1.5)] * 3),
        "yaw_rate": st.floats(-1.0, 1.0),
        "reach": st.floats(0.0, 0.6),  # shoulder-to-hand, along x
        "fault": st.sampled_from([None] * len(FAULTS_TO_INJECT) + FAULTS_TO_INJECT),
        "aligned": st.sampled_from([True, True, False]),  # hand attitude = robot attitude
        "push": st.tuples(*[st.floats(-10.0, 10.0)] * 3),
        "blip": st.integers(1, 20),  # 0.02 to 0.4 s, across resume_within_s (0.3 s)
    }
)
ENGAGE = {"ticks": 155, "gesture": "operation", "hand_v": (0.0, 0.0, 0.0), "yaw_rate": 0.0,
          "reach": 0.3, "fault": None, "aligned": True, "push": (0.0, 0.0, 0.0),
          "blip": 1}  # fmt: skip
MARGIN_M = CONFIG.safety.geofence_margin_m


@dataclass
class GloveWatch:
    """The test's own account of the gesture being held (independent of the core)."""

    shown: str | None = None
    since: float = 0.0
    last: float | None = None

    def sent(self, t: float, gesture: str | None) -> None:
        """A good glove sample went out at t."""
        if self.last is None or t - self.last > CONFIG.glove.timeout_s or gesture != self.shown:
            self.shown, self.since = gesture, t
        self.last = t

    def held(self) -> float:
        """How long the current gesture has been shown without a break."""
        return 0.0 if self.last is None else self.last - self.since


@dataclass
class World:
    """The random session's operator and robot, as the test sees them."""

    robot_p: np.ndarray
    robot_q: np.ndarray = field(default_factory=lambda: UNIT_Q.copy())
    hand_p: np.ndarray = field(default_factory=lambda: v(0.0, 0.0, 0.0))
    hand_yaw: float = 0.0
    last_hand: np.ndarray | None = None  # the last good hand position sent
    last_robot_t: float | None = None  # the last good robot sample's time
    robot_lost: bool = False  # the last robot sample sent was untracked
    sent_robot_p: np.ndarray | None = None  # the robot position sent this tick, if tracked
    link_faults: tuple[str, ...] = ()  # this tick's
    unblocked_t: float = -math.inf  # when a disengaging fault or a failsafe last ended
    target_p: np.ndarray | None = None  # the last target
    left: str = "idle"  # the mode the current (or last) failsafe left
    failsafe_t: float = 0.0  # when it was entered
    held_p: np.ndarray | None = None  # the target it held (the last one before it)
    clean: bool = True  # no level hover and no disengaging fault at any of its ticks so far
    watch: GloveWatch = field(default_factory=GloveWatch)

    def send(self, core: Core, t: float, seg: dict) -> None:
        """Move the hand and send this tick's samples, with the segment's fault injected."""
        fault = seg["fault"]
        self.hand_p = np.clip(self.hand_p + DT * v(*seg["hand_v"]), [-6, -6, 0], [6, 6, 2.5])
        self.hand_yaw += DT * seg["yaw_rate"]
        if fault == "robot_pushed":
            self.robot_p = np.clip(self.robot_p + DT * v(*seg["push"]), [-8, -8, -1], [8, 8, 4])
        hand_q = self.robot_q if seg["aligned"] else yaw(math.degrees(self.hand_yaw))
        bodies = {}
        self.sent_robot_p = None
        if fault != "robot_drop":
            blip = fault == "robot_blips" and round(t / DT) % 25 < seg["blip"]
            tracked = fault != "robot_untracked" and not blip
            bodies["robot"] = PoseSample(self.robot_p.copy(), self.robot_q.copy(), tracked, t)
            self.last_robot_t = t if tracked else self.last_robot_t
            self.sent_robot_p = self.robot_p.copy() if tracked else None
            self.robot_lost = not tracked
        if fault == "hand_bad":
            bodies["hand"] = PoseSample(v(math.nan, 0.0, 0.0), hand_q, True, t)
        elif fault != "hand_drop":
            tracked = fault != "hand_untracked"
            bodies["hand"] = PoseSample(self.hand_p.copy(), hand_q.copy(), tracked, t)
            self.last_hand = self.hand_p.copy() if tracked else self.last_hand
        if fault != "shoulder_drop":
            shoulder = self.hand_p - v(seg["reach"], 0.0, -0.1)
            bodies["shoulder"] = PoseSample(shoulder, UNIT_Q.copy(), True, t)
        core.on_mocap(t, bodies)  # type: ignore[arg-type]
        if fault == "glove_bad":
            core.on_glove(t, [math.nan] * 5)
        elif fault != "glove_drop":
            core.on_glove(t, flex(seg["gesture"]))
            self.watch.sent(t, seg["gesture"])
        self.link_faults = (FC_HEARTBEAT_LOST,) if fault == "fc_lost" else ()

    def follow(self, result: TickResult) -> None:
        """The robot follows its target (eq. (1), t_p = 0.3 s; attitude at once)."""
        if result.target_p is not None and result.target_q is not None:
            self.target_p = result.target_p.copy()
            self.robot_p = self.robot_p + DT / 0.3 * (result.target_p - self.robot_p)
            self.robot_q = result.target_q.copy()


def blocking(world: World, result: TickResult) -> set[str]:
    """The disengaging faults standing at this tick (the core's and the link's)."""
    return set(DISENGAGING) & {*result.faults, *world.link_faults}


def outside_by(p: np.ndarray) -> float:
    """How far a point is outside the geofence box (0 inside)."""
    return float(np.linalg.norm(p - np.clip(p, LO, HI)))


def brief(world: World, result: TickResult) -> bool | None:
    """Whether the failsafe ending at this tick may return to the mode it left: that was not
    idle, it lasted at most 0.3 s, flew no level hover, no disengaging fault stood at any of
    its ticks or at this one, and the robot is found within 0.15 m of the target held (None:
    within rounding of that distance, either way)."""
    assert world.sent_robot_p is not None and world.held_p is not None
    drift = float(np.linalg.norm(world.sent_robot_p - world.held_p))
    if abs(drift - 0.15) < 1e-9:
        return None
    return (
        world.left != "idle"
        and result.t - world.failsafe_t <= 0.3 + 1e-9
        and world.clean
        and not blocking(world, result)
        and drift < 0.15
    )


def check_mode_changes(world: World, result: TickResult, mode: str) -> str:
    """Mode changes only by a full hold (not blocked, held afresh since the last block), a stale
    robot, its recovery (back to the mode left exactly when the failsafe was brief, else idle),
    or a disengaging fault (to idle); the new mode."""
    t = result.t
    for event in result.events:
        if not isinstance(event, ModeChanged):
            continue
        assert event.from_mode == mode != event.to_mode
        if event.reason == "gesture":
            assert world.watch.shown == GESTURE_OF_MODE[event.to_mode]
            assert world.watch.held() >= CONFIG.glove.hold_s - 1e-9
            assert t - world.unblocked_t >= CONFIG.glove.hold_s - 1e-9
            assert not blocking(world, result)
        elif event.reason == "robot_stale":
            old = world.last_robot_t is None or t - world.last_robot_t > 0.1 + 1e-9
            assert event.to_mode == "failsafe" and (old or world.robot_lost)
            world.left, world.failsafe_t, world.held_p = mode, t, world.target_p
            world.clean = True
        elif event.reason in DISENGAGING:
            assert event.to_mode == "idle" and event.reason in blocking(world, result)
            if event.reason == ROBOT_OUTSIDE_GEOFENCE:
                assert world.sent_robot_p is not None
                assert outside_by(world.sent_robot_p) > MARGIN_M
        elif event.reason == "robot_resumed":
            assert event.from_mode == "failsafe" and event.to_mode == world.left
            assert brief(world, result) is not False
        else:
            assert (event.reason, event.from_mode, event.to_mode) == (
                "robot_recovered", "failsafe", "idle")  # fmt: skip
            assert brief(world, result) is not True
        mode = event.to_mode
    assert result.mode == mode
    if mode == "failsafe":
        world.clean &= LEVEL_HOVER not in result.faults and not blocking(world, result)
    if blocking(world, result):
        assert mode in ("idle", "failsafe")
    return mode


def recovered(result: TickResult) -> bool:
    """The robot pose came back this tick and the core went to idle (a resume is not this)."""
    return any(isinstance(e, ModeChanged) and e.reason == "robot_recovered" for e in result.events)


def left_failsafe(result: TickResult) -> bool:
    """The robot pose came back this tick: to idle or to the mode the failsafe left."""
    return any(isinstance(e, ModeChanged) and e.from_mode == "failsafe" for e in result.events)


def reseeded(result: TickResult) -> bool:
    """The core re-seeded the safety filter at the robot's pose this tick."""
    diverged = FaultRaised(result.t, TRACKING_DIVERGED, "")
    return recovered(result) or diverged in result.events


def check_reseed(world: World, result: TickResult) -> None:
    """A re-seed: the target is where the robot is, moved into the box and out of the keep-out."""
    p, q = result.target_p, result.target_q
    assert p is not None and q is not None and world.sent_robot_p is not None
    # Compared as quaternions (either sign): acos in quat_error_angle cannot resolve less than
    # 3e-8 rad, which a one-ulp difference from the core's normalisation already reaches.
    robot_q = world.robot_q / np.linalg.norm(world.robot_q)
    assert min(np.abs(q - robot_q).max(), np.abs(q + robot_q).max()) < 1e-12
    clamped = np.clip(world.sent_robot_p, LO, HI)
    hand = world.last_hand
    if hand is None or np.linalg.norm(clamped[:2] - hand[:2]) >= 1.5:
        np.testing.assert_allclose(p, clamped, atol=1e-12)
    else:
        assert np.linalg.norm(p[:2] - hand[:2]) >= 1.5 - 1e-9
        assert p[2] == clamped[2]


def check_target(world: World, result: TickResult, prev: TickResult | None) -> None:
    """Finite and in the box; rate-limited and never entering the keep-out, except that a
    re-seed puts it where the robot is (out of the keep-out)."""
    p, q = result.target_p, result.target_q
    assert p is not None and q is not None
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(q))
    assert np.all(p >= LO - 1e-12) and np.all(p <= HI + 1e-12)
    if prev is None or prev.target_p is None or prev.target_q is None:
        return
    if reseeded(result):
        check_reseed(world, result)
        return
    assert np.linalg.norm(p - prev.target_p) <= 0.02 + 1e-9
    assert quat_error_angle(q, prev.target_q) <= 0.03 + 1e-6
    if world.last_hand is not None:
        before = np.linalg.norm(prev.target_p[:2] - world.last_hand[:2])
        after = np.linalg.norm(p[:2] - world.last_hand[:2])
        assert after >= (1.5 - 1e-9 if before >= 1.5 else before - 1e-9)


def blips(ticks: int) -> dict:
    """A segment of Operation's hand at rest with the robot untracked for the first ticks of
    every 25 (8: every failsafe ridden through; 16: 0.32 s, so after a first, shorter, one they
    end in idle)."""
    return {**ENGAGE, "gesture": None, "ticks": 100, "fault": "robot_blips", "blip": ticks}


@pytest.mark.fuzz
@settings(max_examples=150, deadline=None)
@example(robot0=(0.0, 0.0, 1.0), engage_first=True, session=[blips(8)])
@example(robot0=(0.0, 0.0, 1.0), engage_first=True, session=[blips(16)])
@given(
    robot0=st.tuples(st.floats(-3.0, 3.0), st.floats(-2.5, 2.5), st.floats(0.2, 1.8)),
    engage_first=st.booleans(),
    session=st.lists(segments, min_size=1, max_size=5),
)
def test_random_sessions(robot0: tuple, engage_first: bool, session: list) -> None:
    """Random hand, shoulder, robot and glove streams, with dropouts (also brief, repeated
    robot blips), bad samples, a robot dragged off (out of the geofence, away from its target)
    and a silent flight controller.

    Every tick: the target is finite, inside the geofence, moves at most 0.02 m and 0.03 rad,
    and never enters the keep-out (if the hand walks onto it, it only backs away), except on a
    re-seed (recovery from failsafe to idle, tracking_diverged raised), where it is the robot's
    pose moved into the box and out of the keep-out; a failsafe ridden through is rate-limited
    like any tick. A mode changes by gesture only after that gesture was shown for hold_s
    without a break and without a disengaging fault, to failsafe only with a stale robot pose,
    out of failsafe back to the mode it left exactly when the failsafe was brief (see brief),
    else to idle, and to idle on a disengaging fault, under which no mode but idle (or
    failsafe) is ever flown.
    """
    core = Core(CONFIG)
    world = World(robot_p=v(*robot0))
    world.hand_p = world.robot_p + v(-2.0, 0.0, 0.3)
    prev: TickResult | None = None
    mode = "idle"
    blocked = False
    k = 0
    for seg in [ENGAGE] * engage_first + session:
        for _ in range(seg["ticks"]):
            t = k * DT
            k += 1
            world.send(core, t, seg)
            result = core.tick(t, world.link_faults)
            mode = check_mode_changes(world, result, mode)
            if result.target_p is None:
                assert world.last_robot_t is None
                continue
            now_blocked = bool(blocking(world, result))
            if (blocked and not now_blocked) or left_failsafe(result):
                world.unblocked_t = t
            blocked = now_blocked
            check_target(world, result, prev)
            prev = result
            world.follow(result)


@pytest.mark.fuzz
@settings(max_examples=100, deadline=None)
@given(moves=st.lists(st.tuples(*[st.floats(-0.5, 0.5)] * 3), min_size=1, max_size=50))
def test_operation_reproduces_hand_displacement_through_the_core(moves: list) -> None:
    """k = 1, away from the limits (hand speed < 1 m/s, inside the box, 2 m from the robot):
    the target is p_B(t0) + (p_H - p_H(t0)) on every tick, exactly."""
    rig = Rig()
    rig.engage()
    hand0 = rig.hand_p.copy()
    for move in moves:
        rig.hand_p = rig.hand_p + DT * v(*move)
        result = rig.tick()
        np.testing.assert_allclose(
            result.target_p, v(0.0, 0.0, 1.0) + rig.hand_p - hand0, atol=1e-12
        )
