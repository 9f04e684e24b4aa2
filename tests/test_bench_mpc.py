"""`teleopd bench mpc`: the scenario, the figures, and a quick run of every controller."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from teleopd.bench import mpc as bench
from teleopd.config import MpcConfig
from teleopd.geometry import IDENTITY_Q, quat_error_angle

pytest.importorskip("casadi")


def test_hand_motion_starts_where_operation_mode_maps_it_and_moves_like_a_hand() -> None:
    hand = bench.HandMotion(seed=3)
    offset, q = hand.at(0.0)
    assert np.allclose(offset, 0.0) and np.allclose(q, IDENTITY_Q)
    times = np.arange(0.0, 20.0, 0.02)
    path = np.array([hand.at(t)[0] for t in times])
    speed = np.linalg.norm(np.diff(path, axis=0), axis=1) / 0.02
    assert 0.01 < np.median(speed) < 0.1  # a few cm/s
    assert np.abs(path).max() < 0.5
    turns = [math.degrees(quat_error_angle(hand.at(t)[1], IDENTITY_Q)) for t in times]
    assert 1.0 < max(turns) < 60.0


def test_targets_follow_the_segments() -> None:
    scenario = bench.FULL
    target = scenario.targets()
    assert np.allclose(target(1.0)[0], bench.START_P)
    assert np.allclose(target(5.0)[0], bench.STEP_P)
    (_, pitch), *_ = scenario.holds()
    assert np.allclose(target(pitch + 1.0)[1], bench.PITCH_90)
    assert np.allclose(target(pitch + 0.75 * scenario.pitch_s)[1], IDENTITY_Q)
    start, _ = scenario.operation
    # Operation targets change at the mode rate, not at every control tick.
    assert np.array_equal(target(start + 0.001)[0], target(start + 0.019)[0])


@pytest.mark.flight  # flies the plant under the MPC, the NMPC reference and the PD
def test_a_quick_run_gives_every_figure_finite_and_sane() -> None:
    figures = bench.run(quick=True)
    for key in ("p50_ms", "p99_ms", "max_ms", "steps", "nmpc_ratio", "disturbed_steady_error_m"):
        assert key in figures
    for prefix in ("", "nmpc_", "pd_", "disturbed_"):
        for axis in ("x", "y", "z"):
            assert f"{prefix}rmse_p_{axis}_m" in figures
        for axis in ("roll", "pitch", "yaw"):
            assert f"{prefix}rmse_att_{axis}_deg" in figures
    assert all(math.isfinite(value) for value in figures.values())
    assert figures["steps"] == bench.QUICK.duration_s * bench.CONTROL_HZ
    assert 0.0 < figures["p50_ms"] <= figures["p99_ms"] <= figures["max_ms"]
    assert figures["nmpc_ratio"] > 1.0
    for prefix in ("", "nmpc_", "pd_", "disturbed_"):
        assert figures[f"{prefix}rmse_p_m"] < 0.2
        assert figures[f"{prefix}rmse_att_deg"] < 10.0
    assert figures["disturbed_steady_error_m"] < 0.05
    for key in ("brisk_rmse_p_m", "brisk_rmse_att_deg", "brisk_turn_settle_s"):
        assert key in figures
    for prefix in ("", "disturbed_"):
        assert 0.0 < figures[f"{prefix}brisk_rmse_p_m"] < 0.2
        assert 0.0 < figures[f"{prefix}brisk_rmse_att_deg"] < 20.0
    for key in ("turn_settle_s", "disturbed_turn_settle_s", "late_turn_settle_s"):
        assert 0.0 < figures[key] <= 0.5 * bench.QUICK.pitch_s


def test_the_brisk_hand_peaks_at_its_speed_and_rate_and_pitches_60_and_90_degrees() -> None:
    hand = bench.BriskHand(bench.BRISK_MOVES)
    dt = 0.001
    times = np.arange(0.0, hand.duration_s + 0.5, dt)
    poses = [hand.at(t) for t in times]
    path = np.array([p for p, _ in poses])
    speed = np.linalg.norm(np.diff(path, axis=0), axis=1) / dt
    rate = [
        math.degrees(quat_error_angle(a, b)) / dt for (_, a), (_, b) in itertools.pairwise(poses)
    ]
    assert max(speed) == pytest.approx(bench.BRISK_SPEED_M_S, rel=1e-3)
    assert max(rate) == pytest.approx(bench.BRISK_RATE_DEG_S, rel=1e-3)
    pitch = [math.degrees(quat_error_angle(q, IDENTITY_Q)) for _, q in poses]
    assert max(pitch) == pytest.approx(90.0, abs=1e-6)
    pitch_60 = bench.euler_to_quat(0.0, math.radians(60.0), 0.0)
    assert min(quat_error_angle(q, pitch_60) for _, q in poses) < 1e-9
    assert np.allclose(path[-1], 0.0) and quat_error_angle(poses[-1][1], IDENTITY_Q) < 1e-9


def _flight(t: np.ndarray, p_error: np.ndarray, pitch_error_deg: np.ndarray) -> bench.Flight:
    """A Flight at rest on its target but for these position and pitch errors."""
    n = len(t)
    target_q = np.tile(IDENTITY_Q, (n, 1))
    q = np.array([bench.euler_to_quat(0.0, math.radians(e), 0.0) for e in pitch_error_deg])
    target_p = np.tile(bench.STEP_P, (n, 1))
    return bench.Flight(t, target_p, target_q, target_p + p_error, q, np.zeros(n))


def test_turn_settle_is_the_time_until_the_error_stays_within_two_degrees() -> None:
    t = np.arange(1, 401) / bench.CONTROL_HZ  # 0.01 .. 4.0 s
    error = np.where(t < 1.5, 10.0, 0.5)  # above 2° until 1.5 s ...
    error[(t >= 1.0) & (t < 1.1)] = 1.0  # ... but for a dip: not settled yet
    flight = _flight(t, np.zeros((len(t), 3)), error)
    assert bench.turn_settle(flight, [(1.0, 3.0)]) == pytest.approx(0.5)
    assert bench.turn_settle(flight, [(1.0, 3.0), (2.0, 4.0)]) == pytest.approx(0.5)
    assert bench.turn_settle(flight, [(2.0, 4.0)]) == 0.0  # settled throughout
    assert bench.turn_settle(flight, [(0.0, 1.2)]) == pytest.approx(1.2)  # never: the hold


def test_the_brisk_figures_are_the_largest_per_axis_rmse() -> None:
    scenario = bench.QUICK_BRISK
    t = np.arange(1, round(scenario.duration_s * bench.CONTROL_HZ) + 1) / bench.CONTROL_HZ
    p_error = np.zeros((len(t), 3))
    p_error[:, 1] = np.where(np.arange(len(t)) % 2, 0.03, -0.03)  # y: RMSE 30 mm
    p_error[:, 0] = 0.01  # x: 10 mm
    flight = _flight(t, p_error, np.full(len(t), 1.5))  # pitch 1.5°, roll and yaw 0
    figures = bench.brisk(flight, scenario, "disturbed_")
    assert figures["disturbed_brisk_rmse_p_m"] == pytest.approx(0.03)
    assert figures["disturbed_brisk_rmse_att_deg"] == pytest.approx(1.5)


@pytest.mark.flight  # flies the MuJoCo plant under the MPC
def test_a_ninety_degree_pitch_with_the_cog_off_centre_settles_within_the_goal() -> None:
    """The disturbed plant's CoG, 2 cm off centre: each 90° turn settles within 2° in 1.5 s
    (issue 15's goal) with the observer's torque kept as an offset ([mpc] disturbance_torque
    "off_centre"; measured 1.36-1.39 s), not with one body torque ("body", 1.54-1.71 s: the
    level hover's torque is wrong once pitched, and relearnt)."""
    cog = bench.NOMINAL.model_copy(update={"cog_offset_m": bench.DISTURBED.cog_offset_m})
    settle = {}
    for torque in ("off_centre", "body"):
        mpc_config = MpcConfig(time_budget_ms=1e9, disturbance_torque=torque)
        flight = bench.fly_mpc(mpc_config, bench.FULL, cog)
        settle[torque] = bench.turn_settle(flight, bench.FULL.turns())
    assert settle["off_centre"] <= 1.5 < settle["body"], settle
