"""When the daemon runs each control tick, and what that tick does besides its setpoint.

Sans-I/O in the shape of aioquic's ``QuicConnection``: the daemon feeds robot-frame arrivals
(``on_frame``) and timer expiries (``handle_timer``) with the time they happened, arms one
timer for ``get_timer()``, and runs the :class:`ControlTick` either call returns. Nothing here
reads a clock.

- Phase-locked (``teleopd.phase_lock``), the tick runs on every k-th robot frame as it is read,
  and the timer is a timeout ``mpc.phase_lock_timeout_s`` after the frame it waits for, so a
  late or lost frame still gets its tick, with the newest frame there is. Each tick's small
  phase shift moves every later deadline (and the mode tick's).
- Otherwise (``mpc.phase_lock`` off, frames slower than ``mpc.min_rate_hz``, or no rate
  measured yet) the tick runs on absolute deadlines at ``mpc.min_rate_hz``.
- A timer served more than a period late counts the deadlines it passed as missed and runs one
  tick for the newest: never a burst of late ticks.
- The mode tick (``modes.rate_hz``) keeps its own absolute deadlines and runs inside the first
  control tick at or after each, after the setpoint has gone out: its average rate is exact,
  and each one is at most one control period late (the control period is at most 1 /
  ``modes.rate_hz``, see ``Config``).
- Each tick says when the next one is expected (``prepare_at``), which the daemon builds the
  next MPC problem for (``Pilot.prepare_control``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from teleopd.config import MpcConfig
from teleopd.phase_lock import PhaseLock

MODE_DUE_SLACK_S = 1e-6
"""A control deadline this close before the mode tick's counts as reaching it (float sums)."""


@dataclass(frozen=True, slots=True)
class ControlTick:
    """One control tick to run now, as the schedule sees it."""

    scheduled: float
    """When it was meant to run: its frame's expected arrival, or its deadline (for jitter)."""
    missed: int
    """Deadlines passed without a tick just before this one (the loop was held up)."""
    mode_tick: bool
    """The mode tick is due: run it after the setpoint."""
    prepare_at: float
    """When the next control tick is expected: build its MPC problem for then."""
    shift_s: float
    """How far this tick moved every later deadline (phase lock; negative: earlier)."""


class ControlSchedule:
    """The control tick's deadlines, its phase lock to the robot frames, and the mode tick's."""

    def __init__(self, mpc: MpcConfig, mode_rate_hz: float, start: float) -> None:
        """The first control and mode deadlines are at start."""
        self.lock = (
            PhaseLock(mpc.min_rate_hz, mpc.phase_lock_timeout_s, mpc.phase_lock_max_step_s)
            if mpc.phase_lock
            else None
        )
        self._free_period_s = 1.0 / mpc.min_rate_hz
        self._mode_period_s = 1.0 / mode_rate_hz
        self._deadline = start
        self._mode_due = start
        self.missed = 0
        """Deadlines the loop could not serve, over the whole run."""
        self.relocked = False
        """The last frame changed the lock or its measured rate (worth a log line)."""

    @property
    def period_s(self) -> float:
        """The control tick's period now."""
        return self._free_period_s if self.lock is None else self.lock.control_period_s

    def get_timer(self) -> float:
        """The time the daemon's timer must fire at (the next control deadline)."""
        return self._deadline

    def on_frame(
        self, arrival: float, number: int, stamp_s: float | None = None
    ) -> ControlTick | None:
        """A robot frame (Motive's frame number and timestamp) arrived at arrival; the tick to
        run now if it is the one a tick waits for."""
        lock = self.lock
        if lock is None:
            return None
        self.relocked = lock.on_frame(arrival, number, stamp_s)
        if not lock.fires(arrival, self._deadline):
            return None
        return self._tick(self._deadline, 0)

    def handle_timer(self, now: float) -> ControlTick | None:
        """The timer fired at now; the tick to run (None if no deadline has come yet)."""
        late = now - self._deadline
        if late < 0.0:
            return None
        period = self.period_s
        missed = math.floor(late / period)
        self.missed += missed
        return self._tick(self._deadline + missed * period, missed)

    def _tick(self, deadline: float, missed: int) -> ControlTick:
        """Run the tick due at deadline: the mode tick if due, the phase shift, the next
        deadline."""
        late = deadline - self._mode_due + MODE_DUE_SLACK_S
        mode_tick = late >= 0.0
        if mode_tick:
            self._mode_due += self._mode_period_s * (1 + math.floor(late / self._mode_period_s))
        lock = self.lock
        shift = 0.0 if lock is None else lock.shift(deadline)
        self._mode_due += shift
        self._deadline = deadline + self.period_s + shift
        return ControlTick(
            self._scheduled(deadline), missed, mode_tick, self._scheduled(self._deadline), shift
        )

    def _scheduled(self, deadline: float) -> float:
        """When the tick due at deadline is meant to run."""
        return deadline if self.lock is None else self.lock.scheduled(deadline)
