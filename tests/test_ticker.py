"""The ticker: absolute deadlines, no drift, missed ticks counted (timerfd and the fallback)."""

from __future__ import annotations

import asyncio
import itertools
import time

import pytest

from teleopd.links import ticker as ticker_module
from teleopd.links.ticker import Ticker


async def _collect(period_s: float, count: int, block_s: float = 0.0) -> list[tuple[float, int]]:
    """Run a ticker for count ticks; the third tick blocks the loop for block_s."""
    deadlines: list[tuple[float, int]] = []
    done = asyncio.get_running_loop().create_future()

    def on_tick(now: float, deadline: float, missed: int) -> None:
        assert now >= deadline - 1e-4
        deadlines.append((deadline, missed))
        if len(deadlines) == 3 and block_s:
            time.sleep(block_s)  # simulates a stalled loop, not synchronisation
        if len(deadlines) == count and not done.done():
            done.set_result(None)

    start = time.monotonic() + period_s
    tick = Ticker(period_s, on_tick, start=start)
    try:
        await asyncio.wait_for(done, timeout=10.0)
    finally:
        tick.close()
    return [(d - start, m) for d, m in deadlines]


@pytest.fixture(params=["timerfd", "sleep"])
def timer(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Each test runs on the timerfd and on the portable asyncio.sleep fallback."""
    if request.param == "sleep":
        monkeypatch.setattr(ticker_module, "_LIBC", None)
    elif ticker_module._LIBC is None:
        pytest.skip("no timerfd on this system")
    return str(request.param)


@pytest.mark.usefixtures("timer")
def test_deadlines_are_start_plus_k_periods() -> None:
    ticks = asyncio.run(_collect(0.005, 20))
    for k, (offset, missed) in enumerate(ticks):
        assert offset == pytest.approx(k * 0.005, abs=1e-9)
        assert missed == 0


@pytest.mark.usefixtures("timer")
def test_a_stall_skips_ticks_and_counts_them() -> None:
    ticks = asyncio.run(_collect(0.005, 6, block_s=0.0275))
    # Tick 2 (deadline 10 ms) blocks until 37.5 ms: deadlines 15..35 ms pass unserved.
    offsets = [round(offset / 0.005) for offset, _ in ticks]
    missed = [m for _, m in ticks]
    assert offsets[:3] == [0, 1, 2]
    assert offsets[3] == offsets[2] + 1 + missed[3]
    assert missed[3] >= 4
    assert all(b > a for a, b in itertools.pairwise(offsets))


async def _shifted_and_early(period_s: float) -> tuple[list[float], float]:
    """Tick 1 shifts later deadlines by +2 ms; tick 3 fires tick 4 at once. Deadlines seen."""
    deadlines: list[float] = []
    done = asyncio.get_running_loop().create_future()
    start = time.monotonic() + period_s
    fired_early_at = 0.0

    def on_tick(now: float, deadline: float, missed: int) -> None:
        nonlocal fired_early_at
        deadlines.append(deadline)
        if len(deadlines) == 1:
            tick.shift(0.002)
        elif len(deadlines) == 3:
            fired_early_at = time.monotonic()
            tick.fire_early()  # re-enters on_tick for the next deadline, ahead of it
        elif len(deadlines) == 6 and not done.done():
            done.set_result(None)

    tick = Ticker(period_s, on_tick, start=start)
    try:
        await asyncio.wait_for(done, timeout=10.0)
    finally:
        tick.close()
    return [d - start for d in deadlines], fired_early_at - start


@pytest.mark.usefixtures("timer")
def test_shift_moves_later_deadlines_and_fire_early_serves_the_next_one_once() -> None:
    offsets, early_at = asyncio.run(_shifted_and_early(0.01))
    expected = [0.0] + [k * 0.01 + 0.002 for k in range(1, 6)]
    assert offsets == pytest.approx(expected, abs=1e-9)  # each deadline served exactly once
    assert early_at < offsets[3]  # tick 4 ran before its deadline
