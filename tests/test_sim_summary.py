"""The simulated run's summary: mode sequence and failsafes (on made-up telemetry)."""

from __future__ import annotations

from protocol.telemetry import Status
from teleopd.sim.summary import mode_sequence, ridden_through


def _statuses(*modes: str) -> list[Status]:
    """One status per mode, 20 ms apart."""
    return [
        Status(
            t=0.02 * i,
            mode=mode,  # type: ignore[arg-type]
            target_p=None,
            target_q=None,
            robot_p=None,
            robot_q=None,
            gesture=None,
            hold_progress=None,
            hold_remaining_s=None,
            faults=(),
            mpc_ms=None,
            rejections={},
        )
        for i, mode in enumerate(modes)
    ]


def test_a_failsafe_ridden_through_is_not_a_change_of_mode() -> None:
    statuses = _statuses(
        "idle", "operation", "failsafe", "failsafe", "operation", "cartesian", "failsafe",
        "cartesian", "idle",
    )  # fmt: skip
    assert mode_sequence(statuses) == ["operation", "cartesian", "idle"]
    assert ridden_through(statuses) == 2


def test_a_failsafe_that_ended_the_mode_stays_in_the_sequence() -> None:
    statuses = _statuses("idle", "operation", "failsafe", "idle", "operation")
    assert mode_sequence(statuses) == ["operation", "failsafe", "idle", "operation"]
    assert ridden_through(statuses) == 0
