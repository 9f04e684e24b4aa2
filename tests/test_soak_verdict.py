"""scripts/soak.py's verdict: the missed-tick budget is the goal's, over at least 10 minutes,
charged with the deadlines the daemon missed by itself (not in a host stall)."""

from __future__ import annotations

from typing import Any

from tests.helpers import load_script

SOAK = load_script("soak")


PERIOD_S = 1.0 / 120.0


def _report(missed: int, ticks: int, host: int = 0) -> dict[str, Any]:
    """A clean run's report with these tick counts (host: missed in host stalls)."""
    return {
        "daemon_died_with": None,
        "exit_code": 0,
        "modes_as_expected": True,
        "missed_ticks": missed,
        "missed_ticks_host": host,
        "control_ticks": ticks,
        "rss_mb": {"start": 99.0, "end": 99.5},
    }


def test_a_short_run_has_the_ten_minute_budget() -> None:
    """2 minutes (12,000 ticks): a 150 ms stall's 15 misses pass, 61 fail (60 allowed)."""
    assert SOAK.verdict(_report(15, 12_000), 10.0) == []
    assert SOAK.verdict(_report(60, 12_000), 10.0) == []
    assert SOAK.verdict(_report(61, 12_000), 10.0) == [
        "missed ticks 61 of 12000, 0 of them the host's (budget 60)"
    ]


def test_a_long_run_has_a_tenth_of_a_percent() -> None:
    """30 minutes (180,000 ticks): 180 allowed."""
    assert SOAK.verdict(_report(180, 180_000), 10.0) == []
    assert SOAK.verdict(_report(181, 180_000), 10.0) != []


def test_no_stats_fails() -> None:
    """A daemon that wrote no stats has no missed-tick count: that is a failure."""
    assert SOAK.verdict(_report(0, 0) | {"missed_ticks": None}, 10.0) != []


def test_every_deadline_a_stall_overlaps_is_the_hosts() -> None:
    """A stall from 1.000 to 1.050 s explains the deadlines from one period before it to its
    end; one that ended before a deadline, or began a period after it, does not."""
    deadlines = [0.95, 0.992, 1.0, 1.02, 1.049, 1.051, 1.2]
    stalls = [[0.5, 0.51], [1.0, 1.05], [1.3, 1.31]]
    # 0.95: [0.95, 0.958) ends before the stall; 0.992: [0.992, 1.0003) reaches into it;
    # 1.051: after its end; 1.2: [1.2, 1.208) ends before the next one.
    assert SOAK.host_share(deadlines, stalls, PERIOD_S) == 4
    assert SOAK.host_share(deadlines, [], PERIOD_S) == 0
    assert SOAK.host_share([], stalls, PERIOD_S) == 0


def test_the_budget_is_charged_with_the_daemons_own_misses() -> None:
    """271 missed, 211 of them in host stalls: 60, within the 2-minute run's 60; 212 missed by
    the daemon itself is over it whatever the host did."""
    assert SOAK.verdict(_report(271, 12_000, host=211), 10.0) == []
    assert SOAK.verdict(_report(271, 12_000, host=210), 10.0) == [
        "missed ticks 271 of 12000, 210 of them the host's (budget 60)"
    ]
