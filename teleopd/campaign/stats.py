"""What a campaign's runs add up to: docking rate with its Wilson interval, counts, distributions.

Pure functions over the runs' summaries (the dicts `teleopd sim` writes to summary.json, each
with the campaign's ``wall_s`` and, for a run that could not fly, ``error``), so a test can check
them on made-up runs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from protocol.telemetry import FLYING_MODES, ModeName
from teleopd.last_resort import LAST_RESORT_FAULTS

Z_95 = 1.959963984540054
"""The standard normal's 97.5 % quantile: a two-sided 95 % interval."""
RUNAWAY_FAULTS = LAST_RESORT_FAULTS
"""A run that raised one of these ran away: the last resort (teleopd.last_resort) acted."""
MODE_KEYS = {
    ModeName.OPERATION: "op",
    ModeName.LOCKING: "lock",
    ModeName.SPHERICAL: "sph",
    ModeName.CARTESIAN: "cart",
}
"""Short mode names in the report's keys (rmse_op_p_m_p50, ...)."""
WORST_SHOWN = 5
"""How many of the worst runs the report lists."""

Run = Mapping[str, Any]


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson's score interval (no continuity correction) for a proportion; (0, 1) for no trials."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    z2n = z * z / trials
    centre = (p + z2n / 2.0) / (1.0 + z2n)
    half = z / (1.0 + z2n) * math.sqrt(p * (1.0 - p) / trials + z2n / (4.0 * trials))
    return max(0.0, centre - half), min(1.0, centre + half)


def distribution(values: Sequence[float]) -> dict[str, float | None]:
    """p50, p95 (linear interpolation between order statistics) and max; None without values."""
    if not values:
        return {"p50": None, "p95": None, "max": None}
    array = np.asarray(values, dtype=float)
    return {
        "p50": float(np.percentile(array, 50)),
        "p95": float(np.percentile(array, 95)),
        "max": float(array.max()),
    }


def docked(run: Run) -> bool:
    """Whether the run flew the session as scripted (its modes as expected) and its fork reached
    the valve within tolerance: a fork that drifts into the hub while a mode change was refused
    has not docked the session."""
    dock = run.get("docking")
    return (
        "error" not in run
        and bool(run.get("modes_as_expected", True))
        and isinstance(dock, Mapping)
        and bool(dock["docked"])
    )


def docking_error_m(run: Run) -> float:
    """The tool point's closest approach to the valve hub (inf for a run without one)."""
    dock = run.get("docking")
    return float(dock["closest_m"]) if isinstance(dock, Mapping) else math.inf


def dock_held_s(run: Run) -> float | None:
    """The longest time the run's fork stayed within the valve's tolerances (None: no valve)."""
    dock = run.get("docking")
    return float(dock["held_s"]) if isinstance(dock, Mapping) and "held_s" in dock else None


def ran_away(run: Run) -> bool:
    """Whether the last resort acted in the run (its first rung or a later one)."""
    return any(fault in RUNAWAY_FAULTS for fault in run.get("faults", ()))


def mode_rmse(run: Run, mode: str) -> tuple[float, float] | None:
    """A mode's RMSE in the run as (largest axis position m, largest axis attitude deg)."""
    for row in run.get("rmse", ()):
        if row["mode"] == mode:
            return max(row["position_m"]), max(row["attitude_deg"])
    return None


def _badness(run: Run) -> tuple[bool, bool, bool, bool, float]:
    """Sort key, worst first when reversed: no flight, runaway, geofence, not docked, error."""
    return (
        "error" in run,
        ran_away(run),
        bool(run.get("left_geofence")),
        not docked(run),
        docking_error_m(run),
    )


def verdict(run: Run) -> str:
    """A few words on how a run ended."""
    if "error" in run:
        return f"did not fly: {run['error']}"
    words = []
    if run.get("setpoints_received") == 0:
        words.append("no setpoint reached the world (the daemon never flew)")
    if ran_away(run):
        words.append("runaway")
    if run.get("left_geofence"):
        words.append("left the geofence")
    if not run.get("modes_as_expected", True):
        words.append("modes not as expected")
    if run.get("docking") is None:
        words.append("no valve")
    else:
        words.append("docked" if docked(run) else "not docked")
    error = docking_error_m(run)
    if math.isfinite(error):
        words.append(f"closest {error * 1000:.1f} mm")
    return ", ".join(words)


def report(runs: Sequence[Run], wall_s: float, replay: Mapping[int, str]) -> dict[str, Any]:
    """The campaign's figures; replay maps a run's seed to the command line that flies it again."""
    n, k = len(runs), sum(docked(run) for run in runs)
    low, high = wilson_interval(k, n)
    flown_s = sum(float(run.get("seconds", 0.0)) for run in runs if "error" not in run)
    out: dict[str, Any] = {
        "runs": n,
        "docked": k,
        "dock_rate": k / n if n else 0.0,
        "dock_rate_lower95": low,
        "dock_rate_upper95": high,
        "runaways": sum(ran_away(run) for run in runs),
        "geofence_exits": sum(bool(run.get("left_geofence")) for run in runs),
        "failsafes": sum(int(run.get("failsafes", 0)) for run in runs),
        "runs_with_failsafe": sum(int(run.get("failsafes", 0)) > 0 for run in runs),
        "did_not_fly": sum("error" in run for run in runs),
    }
    errors = [docking_error_m(run) for run in runs if math.isfinite(docking_error_m(run))]
    for stat, value in distribution(errors).items():
        out[f"docking_error_m_{stat}"] = value
    held = [h for h in map(dock_held_s, runs) if h is not None]  # a run that did not fly has none
    out["dock_held_s_p50"] = float(np.median(held)) if held else None
    out["dock_held_s_min"] = min(held) if held else None
    for mode in FLYING_MODES:
        rows = [r for r in (mode_rmse(run, mode) for run in runs) if r is not None]
        key = MODE_KEYS[mode]
        for index, unit in enumerate(("p_m", "att_deg")):
            for stat, value in distribution([row[index] for row in rows]).items():
                out[f"rmse_{key}_{unit}_{stat}"] = value
    out["wall_s"] = wall_s
    out["flown_s"] = flown_s
    out["realtime_factor"] = flown_s / wall_s if wall_s > 0 else 0.0
    worst = sorted(runs, key=_badness, reverse=True)[:WORST_SHOWN]
    out["worst"] = [
        {"seed": run["seed"], "verdict": verdict(run), "replay": replay[run["seed"]]}
        for run in worst
    ]
    return out
