"""Gestures: finger states from flexion, pattern matching, and the hold timer."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from teleopd.config import ConfigError, GesturePatternsConfig, GloveConfig, parse_config
from teleopd.gestures import (
    GestureClassifier,
    GestureHeld,
    GestureRecognised,
    GestureTracker,
    HoldProgress,
    HoldStatus,
)

GLOVE = GloveConfig()  # contract 1.2 (thumb 1.5), extend 0.4, hold 3.0 s, timeout 0.5 s
LETTER = {"C": 2.0, "E": 0.1, "U": 0.8}
DT = 0.02  # glove samples at 50 Hz


def flex(pattern: str) -> list[float]:
    """Flexion values showing a pattern of C, E and U letters (thumb to little finger)."""
    return [LETTER[letter] for letter in pattern]


@pytest.mark.parametrize(
    ("flexion", "states"),
    [
        ([2.0, 2.0, 2.0, 2.0, 2.0], "CCCCC"),
        ([0.1, 0.1, 0.1, 0.1, 0.1], "EEEEE"),
        ([1.4, 1.21, 1.2, 0.4, 0.39], "UCUUE"),  # thumb needs > 1.5; = threshold is U
        ([1.51, 1.3, 0.8, -1.0, 5.0], "CCUEC"),
    ],
)
def test_finger_states(flexion: list[float], states: str) -> None:
    """Contracted above its threshold, extended below 0.4, undetermined in between or on one."""
    assert GestureClassifier(GLOVE).states(flexion) == states


@pytest.mark.parametrize(
    ("pattern", "gesture"),
    [
        ("CECCC", "operation"),
        ("CEECC", "cartesian"),
        ("CEEEC", "spherical"),
        ("CEEEE", "locking"),
        ("CCCCC", "exit"),
        ("EEEEE", None),
        ("CECCU", None),  # one undetermined finger matches nothing
        ("UEEEE", None),
    ],
)
def test_patterns(pattern: str, gesture: str | None) -> None:
    """A gesture is recognised only when all five fingers match its pattern."""
    assert GestureClassifier(GLOVE).classify(flex(pattern)) == gesture


def test_custom_patterns() -> None:
    """Patterns come from config."""
    glove = GloveConfig(patterns=GesturePatternsConfig(operation="EEEEE", exit="CECCC"))
    classifier = GestureClassifier(glove)
    assert classifier.classify(flex("EEEEE")) == "operation"
    assert classifier.classify(flex("CECCC")) == "exit"
    assert classifier.classify(flex("CCCCC")) is None


def test_two_modes_with_one_pattern_are_rejected() -> None:
    """The config refuses two gestures with the same pattern, naming both."""
    with pytest.raises(ValidationError, match="locking"):
        GesturePatternsConfig(operation="CEEEE")
    with pytest.raises(ConfigError, match=r"operation and exit"):
        parse_config({"glove": {"patterns": {"exit": "CECCC"}}})


def test_wrong_number_of_values() -> None:
    """Five values, one per finger."""
    with pytest.raises(ValueError, match="5 flexion values"):
        GestureClassifier(GLOVE).states([0.1] * 4)


def run(tracker: GestureTracker, script: list[tuple[float, float, str | None]]) -> list[HoldStatus]:
    """Feed (start, end, pattern) spans sampled at 50 Hz (pattern None: no sample), polling each."""
    statuses = []
    for start, end, pattern in script:
        for k in range(round((end - start) / DT)):
            t = start + k * DT
            if pattern is not None:
                tracker.observe(t, flex(pattern))
            statuses.append(tracker.poll(t))
    return statuses


def held_times(statuses: list[HoldStatus]) -> list[tuple[float, str]]:
    """(time, gesture) of every switch request."""
    return [(e.t, e.gesture) for s in statuses for e in s.events if isinstance(e, GestureHeld)]


def test_switch_request_after_hold_s_exactly_once() -> None:
    """Operation shown from t = 0: the request fires at t = 3.0 (sample 150), once."""
    statuses = run(GestureTracker(GLOVE), [(0.0, 6.0, "CECCC")])
    assert held_times(statuses) == [(pytest.approx(3.0), "operation")]
    at_2_98 = statuses[149]  # t = 2.98: held 2.98 s, 0.02 s to go
    assert not at_2_98.complete
    assert at_2_98.remaining_s == pytest.approx(0.02)
    assert statuses[150].complete and statuses[-1].complete


def test_hold_progress() -> None:
    """At t = 1.5 the hold is half done; events at 1 s and 2 s, recognised at the start."""
    statuses = run(GestureTracker(GLOVE), [(0.0, 3.2, "CECCC")])
    half = statuses[75]
    assert (half.gesture, half.held_s, half.remaining_s, half.progress) == (
        "operation",
        pytest.approx(1.5),
        pytest.approx(1.5),
        pytest.approx(0.5),
    )
    events = [e for s in statuses for e in s.events]
    assert events[0] == GestureRecognised(0.0, "operation")
    progress = [e for e in events if isinstance(e, HoldProgress)]
    assert [(round(e.t, 9), round(e.remaining_s, 9)) for e in progress] == [(1.0, 2.0), (2.0, 1.0)]


def test_change_of_gesture_restarts() -> None:
    """Operation for 2 s then spherical from t = 2.0: spherical fires at 5.0, operation never."""
    statuses = run(GestureTracker(GLOVE), [(0.0, 2.0, "CECCC"), (2.0, 6.0, "CEEEC")])
    assert held_times(statuses) == [(pytest.approx(5.0), "spherical")]


def test_undetermined_finger_restarts() -> None:
    """One undetermined sample at 2.0 breaks the hold: it restarts at 2.02 and fires at 5.02."""
    script = [(0.0, 2.0, "CECCC"), (2.0, 2.02, "CECCU"), (2.02, 6.0, "CECCC")]
    assert held_times(run(GestureTracker(GLOVE), script)) == [(pytest.approx(5.02), "operation")]


def test_glove_gap_longer_than_timeout_restarts() -> None:
    """Samples stop at 1.48 and resume at 2.1 (gap 0.62 s > 0.5 s): fires at 2.1 + 3.0."""
    tracker = GestureTracker(GLOVE)
    statuses = run(tracker, [(0.0, 1.5, "CECCC"), (1.5, 2.1, None), (2.1, 6.0, "CECCC")])
    assert held_times(statuses) == [(pytest.approx(5.1), "operation")]
    in_gap = statuses[round(2.0 / DT)]  # t = 2.0: 0.52 s since the last sample
    assert in_gap.stale and in_gap.gesture is None


def test_short_glove_gap_keeps_the_hold() -> None:
    """A gap of 0.42 s (<= 0.5 s) does not restart: still fires at 3.0."""
    script = [(0.0, 1.5, "CECCC"), (1.5, 1.9, None), (1.9, 4.0, "CECCC")]
    assert held_times(run(GestureTracker(GLOVE), script)) == [(pytest.approx(3.0), "operation")]


def test_silent_glove_never_completes_a_hold() -> None:
    """The hold counts between samples: with the last at 2.9 it never reaches 3.0."""
    statuses = run(GestureTracker(GLOVE), [(0.0, 2.92, "CECCC"), (2.92, 3.4, None)])
    assert held_times(statuses) == []
    assert statuses[-1].held_s == pytest.approx(2.9)


def test_reset_restarts_the_hold() -> None:
    """After reset at t = 1.0 a gesture still shown must be held for 3 s more."""
    tracker = GestureTracker(GLOVE)
    statuses = run(tracker, [(0.0, 1.0, "CECCC")])
    tracker.reset(1.0)
    statuses += run(tracker, [(1.0, 5.0, "CECCC")])
    assert held_times(statuses) == [(pytest.approx(4.0), "operation")]


def test_no_gesture_no_request() -> None:
    """A relaxed hand (all undetermined) never asks for anything."""
    statuses = run(GestureTracker(GLOVE), [(0.0, 5.0, "UUUUU")])
    assert held_times(statuses) == []
    assert all(s.gesture is None and s.remaining_s == 3.0 for s in statuses)


def test_nothing_held_status_follows_the_hold_id_and_staleness() -> None:
    """With nothing held, poll's (reused) status always carries the current hold id and
    staleness: before any sample, after one, after a reset, and once the glove is silent."""
    tracker = GestureTracker(GLOVE)

    def nothing(hold_id: int, stale: bool) -> HoldStatus:
        return HoldStatus(None, 0.0, GLOVE.hold_s, 0.0, False, hold_id, stale, ())

    assert tracker.poll(0.0) == nothing(0, True)
    tracker.observe(0.0, flex("UUUUU"))  # the first sample starts a hold (of nothing)
    assert tracker.poll(0.0) == tracker.poll(0.02) == nothing(1, False)
    tracker.reset(0.04)
    assert tracker.poll(0.04) == nothing(2, False)
    assert tracker.poll(0.6) == nothing(2, True)
    tracker.observe(0.6, flex("UUUUU"))  # after the gap: a new hold
    assert tracker.poll(0.6) == nothing(3, False)
