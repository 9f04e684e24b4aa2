"""`teleopd campaign`: many seeded runs of one scenario, the docking rate and what broke it.

Run K flies the world drawn with seed K (``teleopd.sim.randomization``), so each is replayed
alone by the `teleopd sim [--lockstep] --seed K` line the report gives. Runs fly one per worker
process (default one per core); the report, every run's summary and the figures go to the run
folder.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any, Final

from teleopd.campaign.flight import (
    Flight,
    FlightRequest,
    fly_lockstep,
    fly_realtime,
    fly_safely,
)
from teleopd.campaign.progress import progress_line
from teleopd.campaign.stats import MODE_KEYS, docked, report
from teleopd.config import ConfigError, load_config, load_world
from teleopd.scenario import Scenario, load_scenario
from teleopd.sim.runner import add_flight_arguments, scenario_path

HELP: Final = "fly many seeded randomized runs of a scenario; docking rate and what broke it"
DESCRIPTION: Final = (
    "Fly N runs of a scenario, run K in the world drawn with seed S+K-1 from the world file's "
    "[randomization] ranges, one run per worker process. Reports the docking rate with its 95 % "
    "Wilson interval, runaways, geofence exits, failsafes, per-mode RMSE (p50, p95, max; the "
    "largest axis), the worst runs with the line that replays each, the wall time and the "
    "real-time factor; figures and every run's summary go to the run folder. With --json the "
    "last line is the report as one JSON object."
)
Progress = Callable[[int, list[dict[str, Any]]], None]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `teleopd campaign`."""
    add_flight_arguments(parser)
    parser.add_argument("--runs", type=_positive, default=10, metavar="N", help="runs (default 10)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="first seed (default 0)")
    parser.add_argument(
        "--duration", type=float, metavar="S", help="fly each run S seconds (default: the scenario)"
    )
    parser.add_argument(
        "--workers",
        type=_positive,
        default=os.cpu_count() or 1,
        metavar="N",
        help="runs flown at once, one process each (default: one per core)",
    )
    parser.add_argument(
        "--out", type=Path, default=Path("runs"), metavar="DIR", help="where the run folder goes"
    )
    parser.add_argument("--json", action="store_true", help="end with the report as one JSON line")
    parser.add_argument(
        "--flight-logs",
        action="store_true",
        help="keep every run's flight log in its run folder (about 15 MB a paper session; by "
        "default none is kept: a lockstep run's replay line flies it again to the bit, log "
        "and all; --realtime runs keep theirs as the config says)",
    )
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="fly each run in the real-time world with `teleopd run` as its own process on free "
        "loopback ports, not in lockstep (the paper session then takes 3 min a run)",
    )


def _positive(text: str) -> int:
    """A whole number of at least 1."""
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"want a whole number of at least 1, got {text!r}")
    return int(text)


def requests_for(args: argparse.Namespace, folder: Path) -> list[FlightRequest]:
    """One flight request per run: seeds args.seed, args.seed + 1, ..."""
    return [
        FlightRequest(
            args.scenario,
            args.config,
            args.world,
            seed,
            folder / f"run-{seed}",
            args.duration,
            flight_logs=args.flight_logs or args.realtime,
        )
        for seed in range(args.seed, args.seed + args.runs)
    ]


def fly_all(
    requests: Sequence[FlightRequest], flight: Flight, workers: int, progress: Progress
) -> list[dict[str, Any]]:
    """Every request flown (in workers processes, or in this one for 1), sorted by seed;
    progress(done, results so far) after each run."""
    results: list[dict[str, Any]] = []
    if workers == 1:
        for request in requests:
            results.append(_timed(flight, request))
            progress(len(results), results)
    else:
        context = multiprocessing.get_context("spawn")  # no inherited threads or event loops
        with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
            futures = {pool.submit(_timed, flight, request): request for request in requests}
            for future in as_completed(futures):
                try:
                    results.append(future.result())
                except Exception as error:  # the worker itself died (a crash in MuJoCo, say)
                    seed = futures[future].seed
                    results.append({"seed": seed, "error": f"worker: {type(error).__name__}"})
                progress(len(results), results)
    return sorted(results, key=lambda run: int(run["seed"]))


def chosen_flight(realtime: bool) -> tuple[Flight, str]:
    """The flight each run flies, and its name for the report."""
    return (fly_realtime, "real time") if realtime else (fly_lockstep, "lockstep")


def _timed(flight: Flight, request: FlightRequest) -> dict[str, Any]:
    """fly_safely with the run's own wall time added."""
    start = time.monotonic()
    summary = fly_safely(flight, request)
    summary["wall_s"] = time.monotonic() - start
    return summary


def print_report(out: dict[str, Any], scenario: str, folder: Path) -> None:
    """The campaign's report for a reader."""
    print(f"\n=== teleopd campaign: {scenario}, {out['runs']} runs ===")
    print(
        f"docked       {out['docked']}/{out['runs']} = {out['dock_rate']:.1%} "
        f"(95 % Wilson {out['dock_rate_lower95']:.1%} .. {out['dock_rate_upper95']:.1%})"
    )
    print(
        f"runaways     {out['runaways']}   geofence exits {out['geofence_exits']}   "
        f"failsafes {out['failsafes']} in {out['runs_with_failsafe']} runs   "
        f"did not fly {out['did_not_fly']}"
    )
    if out["docking_error_m_p50"] is None:
        print("docking err  not measured: no run reached a valve (the scenario may have none)")
    else:
        print(
            "docking err  p50 {:.1f}  p95 {:.1f}  max {:.1f} mm".format(
                *(out[f"docking_error_m_{s}"] * 1000 for s in ("p50", "p95", "max"))
            )
        )
    if out["dock_held_s_p50"] is not None:
        print(
            f"fork held    in the hub for p50 {out['dock_held_s_p50']:.2f} s, "
            f"least {out['dock_held_s_min']:.2f} s (the longest stretch within tolerance)"
        )
    for mode, key in MODE_KEYS.items():
        if out[f"rmse_{key}_p_m_p50"] is None:
            continue
        p = "  ".join(f"{out[f'rmse_{key}_p_m_{s}'] * 1000:6.1f}" for s in ("p50", "p95", "max"))
        a = "  ".join(f"{out[f'rmse_{key}_att_deg_{s}']:5.2f}" for s in ("p50", "p95", "max"))
        print(f"RMSE {mode:<10} position p50 p95 max [mm] {p}   attitude [deg] {a}")
    print("worst runs")
    for run in out["worst"]:
        print(f"  seed {run['seed']:<6} {run['verdict']}\n               {run['replay']}")
    print(
        f"time         {out['wall_s']:.0f} s wall for {out['flown_s']:.0f} s flown: "
        f"{out['realtime_factor']:.2f}x real time"
    )
    print(f"folder       {folder}/ (campaign.json, runs.jsonl, figures/, run-K/)")


def _scenario(args: argparse.Namespace) -> Scenario:
    """The scenario, config and world loaded once here, so that a bad file stops the campaign
    before any run (ConfigError naming file and key)."""
    load_config(args.config)
    load_world(args.world)
    return load_scenario(scenario_path(args.scenario))


def run(args: argparse.Namespace) -> int:
    """The `teleopd campaign` command."""
    try:
        scenario = _scenario(args)
    except ConfigError as error:
        print(f"teleopd campaign: {error}", file=sys.stderr)
        return 2
    folder = args.out / time.strftime(f"campaign-{scenario.spec.name}-%Y%m%d-%H%M%S")
    folder.mkdir(parents=True, exist_ok=True)
    flight, how = chosen_flight(args.realtime)
    requests = requests_for(args, folder)
    workers = min(args.workers, len(requests))
    print(
        f"teleopd campaign: {len(requests)} runs of {scenario.spec.name}, seeds {args.seed}.."
        f"{args.seed + args.runs - 1}, {workers} at once, flight: {how}",
        file=sys.stderr,
    )
    start = time.monotonic()

    def progress(done: int, results: list[dict[str, Any]]) -> None:
        line = progress_line(
            done, len(requests), sum(map(docked, results)), time.monotonic() - start
        )
        end = "\n" if done == len(requests) or not sys.stderr.isatty() else ""
        print(f"\r{line}", end=end, file=sys.stderr, flush=True)

    progress(0, [])
    runs = fly_all(requests, flight, workers, progress)
    wall_s = time.monotonic() - start
    replay = {r.seed: r.replay_command(lockstep=not args.realtime) for r in requests}
    out = report(runs, wall_s, replay)
    out["scenario"] = scenario.spec.name
    out["flight"] = how
    with (folder / "runs.jsonl").open("w") as lines:
        for summary in runs:
            lines.write(json.dumps(summary) + "\n")
    (folder / "campaign.json").write_text(json.dumps(out, indent=2) + "\n")
    valve = scenario.spec.world.valve
    figures = _figures(runs, folder / "figures", None if valve is None else valve.tolerance_m)
    print_report(out, scenario.spec.name, folder)
    print(figures)
    if args.json:
        print(json.dumps(out, sort_keys=True, allow_nan=False))
    return 0 if out["did_not_fly"] == 0 else 1


def _figures(runs: list[dict[str, Any]], folder: Path, tolerance_m: float | None) -> str:
    """Draw the figures; the report's line about them."""
    try:
        from teleopd.campaign.figures import campaign_figures

        paths = campaign_figures(runs, folder, tolerance_m)
    except ImportError:
        return "figures      none: matplotlib is missing (pip install -e '.[plot]')"
    return f"figures      {folder}/ ({', '.join(p.name for p in paths)})"
