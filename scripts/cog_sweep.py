"""CoG sweep: the daemon flies the paper's session with the centre of gravity off centre.

Ten plants, each flown through configs/scenarios/paper_experiment.toml in the lockstep world
(`teleopd sim --lockstep`: the world and the daemon on one virtual clock), or with --realtime in
real time (about three minutes each) by `teleopd run` as its own process against the simulated
world on free loopback ports: the CoG 2 cm off the body origin in eight horizontal directions
(every 45° from +x), and 1 cm up and 1 cm down. The world starts each in the flight controller's
position hold (`[plant] start`). Prints one table row per plant: the mode sequence (as expected
or not), whether the fork docked, its closest approach to the valve, and the Operation RMSE.

    .venv/bin/python scripts/cog_sweep.py --out runs/cog-sweep [--only 0 8] [--mocap-pivot X Y Z]
        [--pivot-known] [--realtime]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
from pathlib import Path
from typing import Any

from teleopd.config import PlantConfig
from teleopd.sim import lockstep
from teleopd.sim.loopback import loopback_config, scenario
from teleopd.sim.runner import simulate

HORIZONTAL_M = 0.02
VERTICAL_M = 0.01
OFFSETS_M: list[tuple[float, float, float]] = [
    (
        round(HORIZONTAL_M * math.cos(math.radians(a)), 6) + 0.0,  # + 0.0: no -0.0 in the table
        round(HORIZONTAL_M * math.sin(math.radians(a)), 6) + 0.0,
        0.0,
    )
    for a in range(0, 360, 45)
] + [(0.0, 0.0, VERTICAL_M), (0.0, 0.0, -VERTICAL_M)]
"""The ten CoG offsets (body frame, m): 2 cm every 45° from +x, then 1 cm up and 1 cm down."""


def fly(
    cog_offset_m: tuple[float, float, float],
    folder: Path,
    mocap_pivot_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    realtime: bool = False,
    pivot_known: bool = False,
) -> dict[str, Any]:
    """One flight of the paper's session on a plant with this CoG (and mocap pivot, which the
    daemon is told if pivot_known), in lockstep or in real time."""
    folder.mkdir(parents=True, exist_ok=True)
    paper = scenario("paper_experiment")
    plant = PlantConfig(cog_offset_m=cog_offset_m, mocap_pivot_m=mocap_pivot_m)
    config = loopback_config()
    if pivot_known:
        robot = config.robot.model_copy(update={"mocap_pivot_m": mocap_pivot_m})
        config = config.model_copy(update={"robot": robot})
    if not realtime:
        return dict(lockstep.fly(config, paper, folder, paper.duration_s, plant=plant))
    return asyncio.run(
        simulate(
            config,
            paper,
            folder,
            paper.duration_s,
            echo=lambda line: None,
            world_telemetry=("127.0.0.1", 0),
            plant=plant,
        )
    )


def operation_rmse(summary: dict[str, Any]) -> dict[str, Any] | None:
    """The summary's Operation RMSE row (None if Operation was never tracked)."""
    rows = [row for row in summary["rmse"] if row["mode"] == "operation"]
    return rows[0] if rows else None


def row(cog_offset_m: tuple[float, float, float], summary: dict[str, Any]) -> str:
    """One line of the table."""
    offset = " ".join(f"{x * 100:+5.1f}" for x in cog_offset_m)
    modes = "as expected" if summary["modes_as_expected"] else "->".join(summary["modes"])
    dock = summary["docking"]
    docked = "yes" if dock and dock["docked"] else "NO"
    closest = f"{dock['closest_m'] * 1000:6.1f}" if dock else "     -"
    rmse = operation_rmse(summary)
    if rmse is None:
        tracking = "-"
    else:
        p = " ".join(f"{x * 1000:5.1f}" for x in rmse["position_m"])
        a = " ".join(f"{x:4.2f}" for x in rmse["attitude_deg"])
        tracking = f"{p} mm  {a} deg"
    return f"| {offset} | {modes} | {docked} | {closest} | {tracking} |"


HEADER = (
    "| CoG x y z (cm) | modes | docked | closest (mm) | Operation RMSE x y z, roll pitch yaw |\n"
    "|---|---|---|---|---|"
)


def main(argv: list[str] | None = None) -> int:
    """Fly the chosen offsets one after another; print the table; exit 1 if any did not dock."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/cog-sweep"), metavar="DIR")
    parser.add_argument(
        "--only", type=int, nargs="+", metavar="I", help="fly only these rows (0-9) of the ten"
    )
    parser.add_argument(
        "--mocap-pivot",
        type=float,
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("X", "Y", "Z"),
        help="the mocap pivot's offset from the body origin, body frame, m (default: none)",
    )
    parser.add_argument(
        "--pivot-known",
        action="store_true",
        help="tell the daemon the pivot ([robot] mocap_pivot_m; default: it flies the pivot)",
    )
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="fly in real time with `teleopd run` as its own process (default: lockstep)",
    )
    args = parser.parse_args(argv)
    picks = args.only if args.only is not None else range(len(OFFSETS_M))
    pivot = tuple(args.mocap_pivot)
    print(HEADER, flush=True)
    failed = 0
    for index in picks:
        offset = OFFSETS_M[index]
        summary = fly(offset, args.out / f"cog-{index}", pivot, args.realtime, args.pivot_known)
        (args.out / f"cog-{index}" / "offset.json").write_text(json.dumps(offset) + "\n")
        print(row(offset, summary), flush=True)
        failed += not summary["completed"]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
