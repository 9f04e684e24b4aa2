"""Host stalls: when this machine failed to wake a real-time sleeper on time (a small cyclictest).

A process under SCHED_FIFO that sleeps to absolute deadlines every --period-ms is held up only
by the kernel or the hypervisor (another virtual machine taking the CPU: steal time), never by
this machine's ordinary processes, which it preempts. Each wake-up later than --stall-ms is a
stall. It says on stderr when it starts probing; at the end (--seconds, or SIGTERM) it prints
one JSON object: whether it ran real-time, the stalls as [scheduled, woke] pairs on
time.monotonic() (CLOCK_MONOTONIC, the daemon's clock), and the steal time /proc/stat counted
meanwhile. ``scripts/soak.py`` runs it beside the daemon to tell the deadlines the host took
from the ones the daemon missed by itself.

    .venv/bin/python scripts/host_stalls.py --seconds 60    # as root, for SCHED_FIFO
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

FIFO_PRIORITY = 50
"""Above every ordinary process, below the kernel's own real-time threads (99)."""


def steal_s(stat: str) -> float:
    """CPU steal time in seconds, summed over CPUs, from the text of /proc/stat."""
    fields = stat.splitlines()[0].split()  # "cpu user nice system idle iowait irq softirq steal"
    return int(fields[8]) / os.sysconf("SC_CLK_TCK")


def _realtime() -> bool:
    """Run this process under SCHED_FIFO if allowed; whether it does."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
    except (PermissionError, AttributeError, OSError):
        return False
    return True


def probe(seconds: float, period_s: float, stall_s: float) -> dict[str, Any]:
    """Sleep to start + k * period_s for seconds (or until SIGTERM); the report."""
    realtime = _realtime()
    stat = Path("/proc/stat")
    steal_start = steal_s(stat.read_text())
    stopping: list[int] = []
    signal.signal(signal.SIGTERM, lambda signum, frame: stopping.append(signum))
    stalls: list[list[float]] = []
    wakeups = 0
    print(
        f"host_stalls: waking every {period_s * 1e3:g} ms, a stall is over {stall_s * 1e3:g} ms, "
        f"real-time {'yes' if realtime else 'no (not allowed: stalls include this host load)'}",
        file=sys.stderr,
        flush=True,
    )
    start = time.monotonic()
    deadline = start + period_s
    while deadline < start + seconds and not stopping:
        time.sleep(max(0.0, deadline - time.monotonic()))
        woke = time.monotonic()
        wakeups += 1
        if woke - deadline > stall_s:
            stalls.append([round(deadline, 6), round(woke, 6)])
        deadline += period_s * (1 + int((woke - deadline) // period_s))  # skip, never burst
    elapsed = time.monotonic() - start
    stolen = steal_s(stat.read_text()) - steal_start
    return {
        "realtime": realtime,
        "period_ms": period_s * 1e3,
        "stall_ms": stall_s * 1e3,
        "seconds": round(elapsed, 3),
        "wakeups": wakeups,
        "stalls": stalls,
        "longest_stall_ms": round(max((w - s for s, w in stalls), default=0.0) * 1e3, 2),
        "steal_percent": round(100.0 * stolen / (elapsed * (os.cpu_count() or 1)), 2),
    }


def main() -> int:
    """Probe; print the report as one JSON line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="how long to probe (s)")
    parser.add_argument("--period-ms", type=float, default=1.0, help="the sleeper's period (ms)")
    parser.add_argument(
        "--stall-ms",
        type=float,
        default=5.0,
        help="a wake-up this late is a stall (ms; default 5, under the daemon's 8.3 ms period)",
    )
    args = parser.parse_args()
    report = probe(args.seconds, args.period_ms * 1e-3, args.stall_ms * 1e-3)
    print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
