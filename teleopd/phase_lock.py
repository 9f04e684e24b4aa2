"""Phase-locks the control tick to the mocap stream, so each setpoint uses a frame just read.

On its own the control tick runs on absolute deadlines at ``mpc.rate_hz``, and a robot frame
that arrives just after a deadline waits most of a tick for the next one. When Motive's frame
rate is an integer multiple of the control rate (100, 200, 300 Hz against 100 Hz control),
the tick can follow the frames instead: its schedule becomes one robot frame per tick, locked
to Motive's camera clock, and the timer deadline becomes a timeout ``timeout_s`` after each
expected frame. A frame that arrives within the window before the deadline runs its tick at
once (the daemon calls ``Ticker.fire_early``); a frame later than the timeout, or lost, leaves
the tick to the timer with the newest frame it has. At each tick this module measures how
long before the deadline the newest frame came and returns a small shift of the deadlines
(at most ``max_step_s`` per tick, so the tick interval changes by at most that) that brings
that lead to ``timeout_s``.

When the frame rate is not such a multiple (120 or 240 Hz against 100 Hz), no phase puts
every tick just after a frame (the waits cycle through the frame period whatever the phase),
so the lock stays off and the tick free-runs on its deadlines. Sans-I/O: times are arguments.
"""

from __future__ import annotations

import math

import numpy as np

INTERVALS_KEPT = 32
"""Frame intervals kept for the frame-period estimate."""
TYPICAL_WITHIN = 0.5
"""Intervals within this fraction of the median are averaged for the frame period; a drop (a
double interval) or a burst after a stall (near-zero ones) is left out. The median alone
flapped: a frame read late behind other work makes one interval long and the next short (at
200 Hz in the simulated world they cluster at 4.6 and 5.4 ms), and the median of 32 left
COMMENSURATE_TOLERANCE in 5 of 183 windows of a 30 s run, unlocking the tick each time; this
mean, in none of them."""
COMMENSURATE_TOLERANCE = 0.02
"""Control period / frame period within this of an integer counts as a multiple (2 %)."""
LOOP_GAIN = 0.25
"""Fraction of the measured phase error corrected per tick (averages arrival noise over ~4)."""


class PhaseLock:
    """Where each control tick should run relative to the robot frames, and how to get there."""

    def __init__(self, control_period_s: float, timeout_s: float, max_step_s: float) -> None:
        """Lock ticks of control_period_s to frames, their deadlines timeout_s after each."""
        self.control_period_s = control_period_s
        self.timeout_s = timeout_s
        self.max_step_s = max_step_s
        self._intervals = np.zeros(INTERVALS_KEPT)
        self._count = 0
        self._last_arrival: float | None = None
        self.frame_period_s: float | None = None
        """The locked frame period (control period / integer), None while not lockable."""
        self.mocap_rate_hz: float | None = None
        """The measured frame rate (over INTERVALS_KEPT frames, see TYPICAL_WITHIN; None before
        those)."""
        self.shifted_s = 0.0
        """Sum of all shifts returned (how far the phase moved since the start)."""

    def on_frame(self, arrival: float) -> bool:
        """A robot frame arrived at arrival (the link's receive time); True if it gave the first
        rate estimate or changed whether (or to what) the tick is locked: worth a log line."""
        changed = False
        if self._last_arrival is not None and arrival > self._last_arrival:
            self._intervals[self._count % INTERVALS_KEPT] = arrival - self._last_arrival
            self._count += 1
            if self._count % INTERVALS_KEPT == 0:
                changed = self._update_period()
        self._last_arrival = arrival
        return changed

    def _update_period(self) -> bool:
        """Re-estimate the frame period; lock only to an integer fraction of the control period.
        True if this is the first estimate or the lock changed."""
        first, before = self.mocap_rate_hz is None, self.frame_period_s
        intervals = self._intervals
        median = float(np.median(intervals))
        typical = intervals[np.abs(intervals - median) <= TYPICAL_WITHIN * median]
        interval = float(typical.mean())
        self.mocap_rate_hz = 1.0 / interval
        ratio = self.control_period_s / interval
        frames_per_tick = round(ratio)
        if frames_per_tick >= 1 and abs(ratio - frames_per_tick) <= COMMENSURATE_TOLERANCE * ratio:
            self.frame_period_s = self.control_period_s / frames_per_tick
        else:
            self.frame_period_s = None
        return first or self.frame_period_s != before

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
