"""Commands in flight: with a command latency L, the actuators act at time s on the newest
command sent at or before s - L.

The MPC predicts its measured state over L under the commands already sent, so the command it
solves for is planned from the state it will act on (the idea of a Smith predictor; the paper
names prediction as the cure for its latency). Its disturbance observer and the daemon's servo
model take their commands from the same history, so the rotors and servos are modelled as they
move and not L early. With L = 0 every command acts from the moment it is sent, as before.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from teleopd.control.airframe import Array
from teleopd.control.model import INPUT_DIM, SERVO_CMD, THRUST, RobotModel


class InFlight:
    """The commands (equal-length arrays) sent in the last latency_s and the one acting before
    them: enough to say which command acts at any time from the oldest query on."""

    def __init__(self, latency_s: float, initial: Array) -> None:
        """A history in which `initial` has always acted."""
        self.latency_s = latency_s
        self._sent: deque[tuple[float, Array]] = deque()
        self._acting = np.array(initial, dtype=float)  # acting before the first kept one

    def reset(self, initial: Array) -> None:
        """Forget every command: `initial` acts from now on."""
        self._sent.clear()
        self._acting[:] = initial

    def sent(self, t: float, command: Array) -> None:
        """Record command sent at t (a copy is kept); a time earlier than the last one's drops
        the commands sent after t (a clock that stepped back)."""
        while self._sent and self._sent[-1][0] > t:
            self._sent.pop()
        self._sent.append((t, np.array(command, dtype=float)))

    def acting(self, s: float) -> Array:
        """The command acting at time s (the array kept, not a copy)."""
        acting = self._acting
        for t, command in self._sent:
            if t + self.latency_s > s:
                break
            acting = command
        return acting

    def segments(self, start: float, end: float) -> list[tuple[float, Array]]:
        """The pieces (duration, command) of [start, end] in order, each command acting over
        its piece; none if end <= start."""
        pieces: list[tuple[float, Array]] = []
        if end <= start:
            return pieces
        at, acting = start, self.acting(start)
        for t, command in self._sent:
            begins = t + self.latency_s
            if begins <= start:
                continue
            if begins >= end:
                break
            pieces.append((begins - at, acting))
            at, acting = begins, command
        pieces.append((end - at, acting))
        return pieces

    def lag(
        self,
        value: Array,
        start: float,
        end: float,
        time_constant_s: float,
        entries: slice = slice(None),
    ) -> Array:
        """A first-order lag's output at end (a new array), from value at start, driven by
        these entries of the commands acting in between."""
        out: Array = value.copy()
        for duration, command in self.segments(start, end):
            out = lagged(out, command[entries], duration, time_constant_s)
        return out

    def forget(self, before: float) -> None:
        """Drop what no query from `before` on needs: the commands that stopped acting by then."""
        sent = self._sent
        while len(sent) > 1 and sent[1][0] + self.latency_s <= before:
            sent.popleft()
        if sent and sent[0][0] + self.latency_s <= before:
            self._acting = sent.popleft()[1]


def lagged(value: Array, command: Array, duration_s: float, time_constant_s: float) -> Array:
    """A first-order lag's output after duration_s from value under a held command."""
    settle = math.exp(-duration_s / time_constant_s)
    out: Array = command + (value - command) * settle
    return out


def predict(
    model: RobotModel, x: Array, thrust: Array, dist: Array, flight: InFlight, start: float
) -> tuple[Array, Array]:
    """The state (17) and the rotors' thrust (4) at start + latency, from x and thrust at
    start, under the commands in flight and the disturbance accelerations dist (6).

    One RK4 step per command's piece (a tick's period at most), the rotors' thrust held at its
    value in the piece's middle; the rotors' thrust itself follows its lag exactly.
    """
    u = np.empty(INPUT_DIM)
    tau = model.airframe.rotor_tau
    for duration, command in flight.segments(start, start + flight.latency_s):
        u[THRUST] = lagged(thrust, command[THRUST], 0.5 * duration, tau)
        u[SERVO_CMD] = command[SERVO_CMD]
        x = model.step(x, u, duration, dist)
        thrust = lagged(thrust, command[THRUST], duration, tau)
    return x, thrust
