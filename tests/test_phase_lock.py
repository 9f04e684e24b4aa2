"""The control tick's phase lock to the mocap frames (sans-I/O: arrival times are made up)."""

from __future__ import annotations

import numpy as np
import pytest

from teleopd.phase_lock import ESTIMATE_EVERY, STAMPED_FIRST_ESTIMATE, PhaseLock

MIN_RATE_HZ = 100.0
CONTROL_S = 1.0 / MIN_RATE_HZ
TIMEOUT_S = 0.001
STEP_S = 0.0001


def _fly(
    frame_hz: float, ticks: int, phase_s: float, noise_s: float = 0.0, seed: int = 0
) -> tuple[PhaseLock, list[float]]:
    """Frames at frame_hz starting at phase_s; ticks on 10 ms deadlines, shifted as told.
    Returns the lock and, per tick, how long before its deadline the newest frame came."""
    rng = np.random.default_rng(seed)
    lock = PhaseLock(MIN_RATE_HZ, TIMEOUT_S, STEP_S)
    frame = 1.0 / frame_hz
    arrivals = phase_s + frame * np.arange(int(ticks * CONTROL_S * frame_hz) + 2)
    arrivals += rng.uniform(0.0, noise_s, arrivals.size)
    deadline, k, leads = CONTROL_S, 0, []
    for _ in range(ticks):
        while k < arrivals.size and arrivals[k] <= deadline:
            lock.on_frame(float(arrivals[k]), k)
            k += 1
        leads.append(deadline - float(arrivals[k - 1]))
        deadline += CONTROL_S + lock.shift(deadline)
    return lock, leads


@pytest.mark.parametrize("frame_hz", [100.0, 200.0, 300.0])
def test_a_multiple_of_the_control_rate_locks_the_deadline_timeout_after_a_frame(
    frame_hz: float,
) -> None:
    lock, leads = _fly(frame_hz, 400, phase_s=0.0037)
    assert lock.frame_period_s == pytest.approx(1.0 / frame_hz)
    assert np.allclose(leads[-50:], TIMEOUT_S, atol=2e-5)


def test_each_shift_is_bounded_so_the_tick_interval_barely_changes() -> None:
    lock = PhaseLock(MIN_RATE_HZ, TIMEOUT_S, STEP_S)
    for k in range(2 * ESTIMATE_EVERY + 1):
        lock.on_frame(k / 200.0, k)
    last = 2 * ESTIMATE_EVERY / 200.0
    assert lock.shift(last + 0.0022) == pytest.approx(-STEP_S)  # 1.2 ms late: earlier, capped
    assert lock.shift(last + 0.0044) == pytest.approx(STEP_S)  # nearer the next frame: later
    assert lock.shift(last + 0.0012) == pytest.approx(-0.25 * 0.0002)  # small: a quarter of it
    _, leads = _fly(200.0, 400, phase_s=0.0037)
    assert np.all(np.abs(np.diff(leads)) <= STEP_S + 1e-12)


@pytest.mark.parametrize(
    ("frame_hz", "frames_per_tick"),
    [(100.0, 1), (120.0, 1), (144.0, 1), (180.0, 1), (198.0, 2), (240.0, 2), (360.0, 3)],
)
def test_the_tick_runs_on_the_kth_frame_k_the_largest_that_keeps_the_minimum_rate(
    frame_hz: float, frames_per_tick: int
) -> None:
    lock = PhaseLock(MIN_RATE_HZ, TIMEOUT_S, STEP_S)
    for k in range(2 * ESTIMATE_EVERY + 1):
        lock.on_frame(k / frame_hz, k)
    assert lock.frames_per_tick == frames_per_tick
    assert lock.frame_period_s == pytest.approx(1.0 / frame_hz)
    assert lock.control_period_s == pytest.approx(frames_per_tick / frame_hz)


@pytest.mark.parametrize("frame_hz", [60.0, 97.0])
def test_frames_slower_than_the_minimum_rate_do_not_lock_and_never_shift(frame_hz: float) -> None:
    lock, _ = _fly(frame_hz, 300, phase_s=0.002)
    assert lock.frame_period_s is None and lock.frames_per_tick == 0
    assert lock.control_period_s == CONTROL_S
    assert lock.shifted_s == 0.0
    assert lock.mocap_rate_hz == pytest.approx(frame_hz, rel=1e-3)
    assert not lock.fires(0.0, 0.0005)
    assert lock.scheduled(1.0) == 1.0


def test_a_log_line_for_the_first_rate_a_lock_change_or_a_new_rate_only() -> None:
    lock = PhaseLock(MIN_RATE_HZ, TIMEOUT_S, STEP_S)
    t, number, news = 0.0, 0, []
    for rate_hz, frames in ((120.0, 96), (120.5, 64), (240.0, 1024), (180.0, 1024)):
        for _ in range(frames):
            t += 1.0 / rate_hz
            number += 1
            if lock.on_frame(t, number):
                news.append((round(lock.mocap_rate_hz or 0.0), lock.frames_per_tick))
    assert news[0] == (120, 1)  # the first estimate
    assert (240, 2) in news and (180, 1) in news  # a new k, a new rate with the same k
    assert all(rate != 120 for rate, _ in news[1:])  # 120 -> 120.5 Hz is no news


def test_noisy_arrivals_still_lock_near_the_timeout() -> None:
    lock, leads = _fly(200.0, 600, phase_s=0.001, noise_s=0.0004)
    assert lock.frames_per_tick == 2
    # The period is measured: 0.4 ms of arrival noise over 32 intervals moves it by 12 us.
    assert lock.frame_period_s == pytest.approx(0.005, abs=0.0004 / ESTIMATE_EVERY)
    # Arrivals are uniform in [0, 0.4] ms late: the lead averages the timeout.
    assert abs(float(np.mean(leads[-200:])) - TIMEOUT_S) < 1e-4


def test_only_the_frame_a_tick_waits_for_fires_it() -> None:
    lock, _ = _fly(200.0, 200, phase_s=0.0)
    deadline = 10.0
    assert lock.fires(deadline - 0.0004, deadline)  # the frame, a little late
    assert lock.fires(deadline - 0.0019, deadline)  # early, within twice the timeout
    assert not lock.fires(deadline - 0.0026, deadline)  # the frame before (half a frame back)
    assert not lock.fires(deadline + 0.0001, deadline)  # after the deadline: the timer ran
    assert lock.scheduled(deadline) == pytest.approx(deadline - TIMEOUT_S)


def test_dropped_frames_keep_the_period_and_a_stopped_stream_holds_the_phase() -> None:
    lock = PhaseLock(MIN_RATE_HZ, TIMEOUT_S, STEP_S)
    kept = [k for k in range(400) if k % 5 != 3]  # 20 % lost
    for k in kept:
        lock.on_frame(k / 200.0, k)
    assert lock.frame_period_s == pytest.approx(0.005)
    assert lock.shift(kept[-1] / 200.0 + 0.5) == 0.0  # nothing for 0.5 s: no phase to follow


# Robot-frame arrival intervals (us) read by the daemon in the simulated world at 200 Hz, two
# windows of a 30 s run in which the plain median of the intervals left the 2 % tolerance
# (207.9 and 205.2 Hz) and unlocked the tick: frames alternate read late and on time.
_RECORDED_200_HZ = """
    5322 4656 5347 4654 5346 4679 5323 4627 5354 4685 5491 4483 5380 4635 5342 4676 5346 4631
    5351 4667 5330 4656 6129 4164 4709 5038 5323 4614 5390 4627 5357 4600
    585 278 272 146 140 4023 4972 5168 5852 4037 5312 4719 5286 4699 5549 4423 5557 4468 5279
    4739 5304 4661 5335 4700 5264 4721 5219 4834 5109 4911 5140 4785
"""
RECORDED_200_HZ_US = [int(us) for us in _RECORDED_200_HZ.split()]


@pytest.mark.parametrize("window", [0, 1])
def test_frames_read_late_behind_other_work_keep_the_lock(window: int) -> None:
    """Each recorded window after a steady second at 200 Hz, its frames numbered so that none
    came before its time (the second window starts inside the burst after a stall: its first
    frames came up to 25 ms late)."""
    recorded = np.cumsum(RECORDED_200_HZ_US[32 * window : 32 * (window + 1)]) * 1e-6
    numbers = np.arange(recorded.size)
    start = float(np.min(recorded - numbers / 200.0))  # when the window's first frame was due
    lock = PhaseLock(MIN_RATE_HZ, TIMEOUT_S, STEP_S)
    for number in range(-200, 0):
        lock.on_frame(start + number / 200.0, number + 200)
    for number, arrival in zip(numbers, recorded, strict=True):
        lock.on_frame(float(arrival), int(number) + 200)
        assert lock.frames_per_tick == 2
        assert lock.mocap_rate_hz == pytest.approx(200.0, rel=0.02)


def test_renumbered_frames_start_the_estimate_over_and_a_burst_at_one_instant_gives_none() -> None:
    lock = PhaseLock(MIN_RATE_HZ, TIMEOUT_S, STEP_S)
    for k in range(2 * ESTIMATE_EVERY + 1):
        lock.on_frame(k / 120.0, 1000 + k)
    assert lock.mocap_rate_hz == pytest.approx(120.0)
    t0 = 1.0
    for k in range(2 * ESTIMATE_EVERY + 1):  # Motive restarted: numbers from 1, frames at 240 Hz
        lock.on_frame(t0 + k / 240.0, 1 + k)
    assert lock.mocap_rate_hz == pytest.approx(240.0) and lock.frames_per_tick == 2
    burst = PhaseLock(MIN_RATE_HZ, TIMEOUT_S, STEP_S)
    for k in range(2 * ESTIMATE_EVERY + 1):
        assert not burst.on_frame(5.0, k)
    assert burst.mocap_rate_hz is None and burst.frame_period_s is None


def test_frames_queued_while_the_daemon_started_do_not_skew_the_first_estimate() -> None:
    """The first 12 frames of a 240 Hz stream are read at once, 50 ms late (measured: the
    newest-minus-oldest span read such a start as 597 Hz for 200 Hz)."""
    lock = PhaseLock(MIN_RATE_HZ, TIMEOUT_S, STEP_S)
    estimates = []
    for k in range(4 * ESTIMATE_EVERY):
        arrival = max(k / 240.0, 0.05 + 1e-6 * k)
        if lock.on_frame(arrival, k) or lock.mocap_rate_hz is not None:
            estimates.append((lock.mocap_rate_hz, lock.frames_per_tick))
    assert estimates and all(k == 2 for _, k in estimates)
    assert all(rate == pytest.approx(240.0, rel=0.02) for rate, _ in estimates)


def test_motive_stamps_lock_after_a_few_frames_however_they_were_read() -> None:
    """The first frames of a 120 Hz stream read at once, 50 ms late: the stamps still give the
    camera's period by the eighth frame, where arrivals alone wait for 65."""
    stamped = PhaseLock(MIN_RATE_HZ, TIMEOUT_S, STEP_S)
    unstamped = PhaseLock(MIN_RATE_HZ, TIMEOUT_S, STEP_S)
    for k in range(STAMPED_FIRST_ESTIMATE):
        arrival = max(k / 120.0, 0.05 + 1e-6 * k)
        stamped.on_frame(arrival, 500 + k, 12.0 + k / 120.0)
        unstamped.on_frame(arrival, 500 + k)
    assert stamped.mocap_rate_hz == pytest.approx(120.0) and stamped.frames_per_tick == 1
    assert unstamped.mocap_rate_hz is None


def test_a_lost_frame_leaves_the_stamped_period_whole() -> None:
    lock = PhaseLock(MIN_RATE_HZ, TIMEOUT_S, STEP_S)
    numbers = [1, 2, 3, 5, 6, 7, 8, 9]  # frame 4 lost
    for number in numbers:
        lock.on_frame(number / 360.0, number, number / 360.0)
    assert lock.mocap_rate_hz == pytest.approx(360.0) and lock.frames_per_tick == 3


@pytest.mark.parametrize("stamp_scale", [0.0, 1000.0])
def test_stamps_that_are_not_seconds_give_way_to_the_arrivals(stamp_scale: float) -> None:
    """Stamps that stand still give no period; stamps in milliseconds read 0.24 Hz and are
    overruled once the arrivals have measured 240 Hz."""
    lock = PhaseLock(MIN_RATE_HZ, TIMEOUT_S, STEP_S)
    for k in range(2 * ESTIMATE_EVERY + 1):
        lock.on_frame(k / 240.0, k, stamp_scale * k / 240.0)
    assert lock.mocap_rate_hz == pytest.approx(240.0) and lock.frames_per_tick == 2


def test_stamps_within_the_arrivals_agreement_are_what_the_rate_is_read_from() -> None:
    """Arrivals read 2 % slow by a loaded loop: the stamps' exact 200 Hz is kept."""
    lock = PhaseLock(MIN_RATE_HZ, TIMEOUT_S, STEP_S)
    for k in range(2 * ESTIMATE_EVERY + 1):
        lock.on_frame(k / 196.0, k, k / 200.0)
    assert lock.mocap_rate_hz == pytest.approx(200.0)


@pytest.mark.parametrize("stalled_after", [10, 40, 70, 200])
def test_a_read_stall_in_the_first_second_leaves_the_stamped_rate(stalled_after: int) -> None:
    """A 120 Hz stamped stream whose reader stalls for 250 ms after stalled_after frames, then
    reads the 30 queued frames at once: every estimate stays 120 Hz (over the partial ring of
    the first two seconds, the arrivals' median read it as 85 or 203 Hz and overruled the
    stamps)."""
    lock = PhaseLock(MIN_RATE_HZ, TIMEOUT_S, STEP_S)
    period, queued = 1.0 / 120.0, 30
    rates = []
    for k in range(1, 600):
        arrival = k * period + 0.0005
        if stalled_after < k <= stalled_after + queued:  # read at the stall's end, one by one
            arrival = (stalled_after + queued) * period + 0.001 + 2e-5 * (k - stalled_after)
        lock.on_frame(arrival, k, k * period)
        rates.append(lock.mocap_rate_hz)
    assert all(rate == pytest.approx(120.0, rel=0.02) for rate in rates[STAMPED_FIRST_ESTIMATE:])
