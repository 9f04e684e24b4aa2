"""`teleopd bench loop`: the daemon and the simulated world on loopback for a fixed time.

The daemon runs as its own process, as on the robot; it measures itself (latency from a NatNet
datagram's arrival to the setpoint that used it leaving, the control tick's wake-up jitter,
missed ticks, CPU of one core, resident memory) and writes the figures on exit.
"""

from __future__ import annotations

import asyncio
import json
import tempfile
from pathlib import Path

from teleopd.config import load_config, load_world
from teleopd.scenario import load_scenario
from teleopd.sim.runner import DEFAULT_CONFIG, DEFAULT_WORLD, quiet, scenario_path, simulate


def run(
    seconds: float = 30.0, mocap_rate_hz: float = 240.0, scenario: str = "paper_experiment"
) -> dict[str, float | str]:
    """Fly the scenario's first seconds with the daemon in the loop (the shipped config and
    world); the daemon's own figures."""
    config = load_config(DEFAULT_CONFIG)
    plant = load_world(DEFAULT_WORLD).plant
    with tempfile.TemporaryDirectory(prefix="teleopd-bench-") as tmp:
        folder = Path(tmp)
        summary = asyncio.run(
            simulate(
                config,
                load_scenario(scenario_path(scenario)),
                folder,
                seconds,
                mocap_rate_hz=mocap_rate_hz,
                echo=quiet,
                yield_cpu=True,
                plant=plant,
            )
        )
        stats: dict[str, float | str] = json.loads((folder / "daemon-stats.json").read_text())
    del stats["missed_deadlines_s"]  # the times are for the soak; missed_ticks counts them
    stats["mocap_rate_hz"] = mocap_rate_hz
    stats["scenario"] = scenario
    stats["modes"] = " -> ".join(summary["modes"])  # type: ignore[arg-type]
    return stats
