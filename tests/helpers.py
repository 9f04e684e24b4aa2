"""Small helpers the test modules share (defined once here)."""

import importlib.util
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from teleopd.control.mpc import PREPARED_WITHIN_S

ROOT = Path(__file__).resolve().parent.parent


def v(*xs: float) -> np.ndarray:
    """A float vector."""
    return np.array(xs, dtype=float)


def quiet(line: str) -> None:
    """An echo that prints nothing: no progress lines in test output."""


def load_script(name: str) -> ModuleType:
    """scripts/NAME.py as a module (the scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(f"{name}_script", ROOT / "scripts" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def ticks_on_their_prepared_time(records: Iterable[Mapping[str, Any]]) -> tuple[int, int]:
    """Of a flight log's control ticks that came after a preparation and fly a target pose:
    how many ran within PREPARED_WITHIN_S of the time it was made for (only those can use it;
    a mode that sets no target attitude flies the estimate's, which a preparation cannot
    know), and how many there were."""
    on_time = after_one = 0
    prepared_for: float | None = None
    posed = False  # the last mode tick set a target position and attitude
    for record in records:
        if record["kind"] == "tick":
            posed = record["target_p"] is not None and record["target_q"] is not None
        elif record["kind"] == "prepare":
            prepared_for = record["at"]
        elif record["kind"] == "control" and prepared_for is not None and posed:
            after_one += 1
            on_time += abs(record["now"] - prepared_for) <= PREPARED_WITHIN_S
    return on_time, after_one


CAMPAIGN_JSON_KEYS = {
    "runs",
    "docked",
    "dock_rate",
    "dock_rate_lower95",
    "runaways",
    "geofence_exits",
    "rmse_op_p_m_p50",
    "rmse_op_p_m_p95",
    "rmse_op_att_deg_p50",
    "rmse_op_att_deg_p95",
    "wall_s",
    "realtime_factor",
}
"""What issue 16 says the last line of `teleopd campaign --json` has at least."""
