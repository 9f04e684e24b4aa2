"""Phase-locks the control tick to the mocap stream, so each setpoint uses a frame just read.

The control tick runs on every k-th robot frame, k the largest whole number that keeps the
control rate at or above ``mpc.min_rate_hz`` (2 % tolerance on the measured rate): against 100
Hz that is every frame at 100, 120 and 180 Hz, every second at 200 and 240 Hz, every third at 300
and 360 Hz, so the control rate stays between the minimum and twice it whatever Motive streams,
and the tick never waits for a frame. Each tick's deadline is a timeout ``timeout_s`` after its
frame's expected arrival. A frame that arrives within the window before the deadline runs its
tick at once; a frame later than the timeout, or lost, leaves the tick to the timer with the
newest frame it has. At each tick this module measures how long before the deadline the newest
frame came and returns a small shift of the deadlines (at most ``max_step_s`` per tick, so the
tick interval changes by at most that) that brings that lead to ``timeout_s``.

The frame rate comes from Motive's own frame stamps when the frames carry them: the camera's
period, untouched by when the frames were read, so the lock starts after a few frames. The
arrivals measure it too, more slowly, and overrule stamps that disagree with them (a server
whose stamps are not seconds: at once if by more than a factor of two, else once the ring of
arrivals is full); frames without stamps use the arrivals alone.

Below the minimum rate (or before a rate is measured) there is no lock: the tick runs on its
own deadlines at ``min_rate_hz``. ``teleopd.schedule`` uses this to say when each tick runs.
Sans-I/O: times are arguments.
"""

from __future__ import annotations

import math

import numpy as np

ESTIMATE_EVERY = 32
"""The frame period is re-estimated every this many robot frames, each time from the frames
this many numbers apart (the first estimate once twice as many have come)."""
FRAMES_KEPT = 256
"""Robot frames (arrival, frame number) the period is measured over: the median, over every
pair ESTIMATE_EVERY frames apart, of their arrivals' difference over their numbers'. A frame
read late behind other work moves a pair by its delay over 32 periods, and the median leaves
out the pairs a burst moved (the frames queued while the daemon started, read at once, made
the newest-minus-oldest span read 597 Hz for 200); the mean of the 32 newest intervals, the
earlier estimate, moved by over 10 % under load (docs/performance.md#phase_lock), and
the numbers keep a dropped frame from counting as a longer period."""
RATE_TOLERANCE = 0.02
"""A measured frame rate this fraction under a multiple of the minimum control rate still
counts as that multiple (Motive's 200 Hz measured as 198 Hz locks every second frame)."""
STAMPED_FIRST_ESTIMATE = 8
"""With frame stamps, the first rate estimate once this many robot frames have come: the median
of their seven periods outvotes a glitch in up to three."""
STAMP_AGREEMENT = 0.1
"""Stamps whose rate is off a full ring of arrivals' by more than this fraction are not trusted
(beyond any drift of Motive's clock or read-out under load: a unit or clock error)."""
STAMP_UNIT_ERROR = 2.0
"""Stamps whose period is off the arrivals' by more than this factor are a unit error (seconds
read as milliseconds, or frozen stamps), overruled before the ring is full. Short of it, only a
full ring's arrivals overrule them: over fewer frames, one read burst moves the median (a
250 ms stall in the first half second read a 120 Hz stream as 85 or 203 Hz)."""
LOOP_GAIN = 0.25
"""Fraction of the measured phase error corrected per tick (averages arrival noise over ~4)."""


class PhaseLock:
    """Which robot frames the control tick runs on, and how to keep it just after them."""

    def __init__(self, min_rate_hz: float, timeout_s: float, max_step_s: float) -> None:
        """Lock ticks at min_rate_hz or faster to frames, their deadlines timeout_s after each."""
        self.min_rate_hz = min_rate_hz
        self.timeout_s = timeout_s
        self.max_step_s = max_step_s
        self._arrivals = np.zeros(FRAMES_KEPT)
        self._numbers = np.zeros(FRAMES_KEPT, dtype=np.int64)
        self._stamps = np.zeros(FRAMES_KEPT)  # NaN for a frame without one
        self._count = 0  # frames in the ring since it was last emptied
        self._last_number = 0
        self._last_arrival: float | None = None
        self.frame_period_s: float | None = None
        """The measured frame period while locked, None while not (no estimate yet, or frames
        slower than min_rate_hz)."""
        self.frames_per_tick = 0
        """Robot frames per control tick while locked (0: not locked)."""
        self.mocap_rate_hz: float | None = None
        """The measured frame rate (over up to FRAMES_KEPT frames; None before the first
        estimate)."""
        self._reported_hz: float | None = None
        self.shifted_s = 0.0
        """Sum of all shifts returned (how far the phase moved since the start)."""

    @property
    def control_period_s(self) -> float:
        """The control tick's period: frames_per_tick frames when locked, else 1 / min_rate_hz."""
        frame = self.frame_period_s
        return 1.0 / self.min_rate_hz if frame is None else self.frames_per_tick * frame

    def on_frame(self, arrival: float, number: int, stamp_s: float | None = None) -> bool:
        """A robot frame (Motive's frame number, and its timestamp in Motive's seconds if it
        has one) arrived at arrival (the link's receive time); True if it gave the first rate
        estimate, changed the lock, or moved the rate by more than RATE_TOLERANCE since the
        last True: worth a log line."""
        changed = False
        last = self._last_arrival
        gap = number - self._last_number
        if last is None or arrival < last or not 0 < gap < FRAMES_KEPT:
            self._count = 0  # the first frame, a renumbered stream, or a long gap: start over
        slot = self._count % FRAMES_KEPT
        self._arrivals[slot] = arrival
        self._numbers[slot] = number
        self._stamps[slot] = math.nan if stamp_s is None else stamp_s
        self._count += 1
        count = self._count
        due = count > 2 * ESTIMATE_EVERY and (count - 1) % ESTIMATE_EVERY == 0
        if due or (count == STAMPED_FIRST_ESTIMATE and stamp_s is not None):
            changed = self._update_period(slot)
        self._last_arrival = arrival
        self._last_number = number
        return changed

    def _update_period(self, newest: int) -> bool:
        """Re-estimate the frame rate and the frames per tick from the ring (newest at slot
        newest); True if worth a log line."""
        before = self.frames_per_tick
        kept = min(self._count, FRAMES_KEPT)
        order = (newest + 1 - kept + np.arange(kept)) % FRAMES_KEPT  # oldest first
        numbers = self._numbers[order]
        interval = _stamped_interval(self._stamps[order], numbers)
        if kept > 2 * ESTIMATE_EVERY:
            arrived = _arrival_interval(self._arrivals[order], numbers)
            if interval is None or not _agree(interval, arrived, kept == FRAMES_KEPT):
                interval = arrived
        if interval is None or interval <= 0.0:
            return False  # all read at one instant: no rate to tell
        rate = self.mocap_rate_hz = 1.0 / interval
        self.frames_per_tick = math.floor(rate * (1.0 + RATE_TOLERANCE) / self.min_rate_hz)
        self.frame_period_s = interval if self.frames_per_tick >= 1 else None
        reported = self._reported_hz
        if (
            reported is not None
            and self.frames_per_tick == before
            and abs(rate - reported) <= RATE_TOLERANCE * reported
        ):
            return False
        self._reported_hz = rate
        return True

    def fires(self, arrival: float, deadline: float) -> bool:
        """True if a frame arriving at arrival should run the tick due at deadline at once:
        locked, and arrived at most twice the timeout (and under half a frame) before it."""
        frame = self.frame_period_s
        if frame is None:
            return False
        return 0.0 <= deadline - arrival <= min(2.0 * self.timeout_s, 0.5 * frame)

    def scheduled(self, deadline: float) -> float:
        """When the tick due at deadline is meant to run: with the frame (timeout_s before the
        deadline) when locked, else at the deadline. Jitter is measured from this."""
        return deadline if self.frame_period_s is None else deadline - self.timeout_s

    def shift(self, deadline: float) -> float:
        """The shift of every later deadline (s, negative: earlier) after the tick at deadline."""
        frame = self.frame_period_s
        arrival = self._last_arrival
        if frame is None or arrival is None or deadline - arrival > self.control_period_s:
            return 0.0  # not lockable, or no recent frame: keep the phase as it is
        error = math.remainder(deadline - arrival - self.timeout_s, frame)  # in [-F/2, F/2]
        step = -max(-self.max_step_s, min(self.max_step_s, LOOP_GAIN * error))
        self.shifted_s += step
        return step


def _stamped_interval(stamps: np.ndarray, numbers: np.ndarray) -> float | None:
    """The frame period by Motive's stamps: the median over consecutive frames of the stamps'
    difference over the numbers'; None if a frame has no stamp or they do not increase."""
    periods = np.diff(stamps) / np.diff(numbers)
    if not np.all(np.isfinite(periods)):
        return None
    interval = float(np.median(periods))
    return interval if interval > 0.0 else None


def _arrival_interval(arrivals: np.ndarray, numbers: np.ndarray) -> float:
    """The frame period by the arrivals: the median, over every pair ESTIMATE_EVERY frames
    apart, of their arrivals' difference over their numbers' (FRAMES_KEPT says why)."""
    apart = ESTIMATE_EVERY
    spans = arrivals[apart:] - arrivals[:-apart]
    return float(np.median(spans / (numbers[apart:] - numbers[:-apart])))


def _agree(stamped: float, arrived: float, full_ring: bool) -> bool:
    """The stamps' period stands against the arrivals': within STAMP_AGREEMENT of a full ring's,
    within a factor STAMP_UNIT_ERROR of a partial ring's."""
    if full_ring:
        return abs(stamped - arrived) <= STAMP_AGREEMENT * abs(arrived)
    return arrived / STAMP_UNIT_ERROR <= stamped <= arrived * STAMP_UNIT_ERROR
