"""`teleopd campaign`: its statistics, its report and figures, flown with a stub flight."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

from teleopd import campaign
from teleopd.campaign.flight import FlightRequest, fly_lockstep, fly_realtime
from teleopd.campaign.progress import clock, progress_line
from teleopd.campaign.stats import distribution, report, verdict, wilson_interval
from teleopd.cli import build_parser
from teleopd.config import WorldConfig, load_world
from teleopd.sim.randomization import draw_world
from teleopd.sim.runner import DEFAULT_CONFIG, DEFAULT_WORLD
from tests.helpers import CAMPAIGN_JSON_KEYS

# Newcombe (1998), "Two-sided confidence intervals for the single proportion: comparison of
# seven methods", Statistics in Medicine 17:857-872, Table II, method 3 (Wilson score, no
# continuity correction), to the four decimals printed there.
NEWCOMBE = [
    (81, 263, 0.2553, 0.3662),
    (15, 148, 0.0624, 0.1605),
    (0, 20, 0.0, 0.1611),
    (1, 29, 0.0061, 0.1718),
]


@pytest.mark.parametrize(("k", "n", "low", "high"), NEWCOMBE)
def test_wilson_interval_matches_newcombe(k: int, n: int, low: float, high: float) -> None:
    got = wilson_interval(k, n)
    assert got == pytest.approx((low, high), abs=5e-5)


def test_wilson_interval_edges() -> None:
    assert wilson_interval(0, 0) == (0.0, 1.0)
    low, high = wilson_interval(100, 100)
    assert high == 1.0 and 0.96 < low < 0.97  # 100/100 still leaves room below 1
    assert wilson_interval(95, 100)[0] < 0.95 < wilson_interval(95, 100)[1]


def test_distribution_percentiles() -> None:
    # 1..100: the median is halfway between 50 and 51; p95 sits at rank 0.95 * 99 = 94.05.
    stats = distribution([float(x) for x in range(100, 0, -1)])
    assert stats == {"p50": 50.5, "p95": pytest.approx(95.05), "max": 100.0}
    assert distribution([]) == {"p50": None, "p95": None, "max": None}


def _summary(seed: int, **changes: Any) -> dict[str, Any]:
    """A made-up run summary of the shape `teleopd sim` writes."""
    draw = draw_world(WorldConfig(), seed)
    summary: dict[str, Any] = {
        "seed": seed,
        "seconds": 10.0,
        "mocap_rate_hz": draw.mocap_rate_hz,
        "plant": draw.plant.model_dump(mode="json"),
        "docking": {
            "docked": True,
            "closest_m": 0.001 * (seed + 1),
            "angle_at_closest_deg": 3.0,
            "held_s": 0.1 * (seed + 1),
        },
        "rmse": [
            {
                "mode": "operation",
                "samples": 100,
                "position_m": [0.01 * (seed + 1), 0.002, 0.003],
                "attitude_deg": [1.0, 2.0 * (seed + 1), 0.5],
            }
        ],
        "faults": [],
        "failsafes": 0,
        "left_geofence": False,
    }
    summary.update(changes)
    return summary


def test_report_counts_rates_and_worst_runs() -> None:
    runs = [_summary(seed) for seed in range(8)]
    runs[2] = _summary(2, docking={"docked": False, "closest_m": 0.5, "angle_at_closest_deg": 9})
    runs[5] = _summary(
        5, faults=["robot_outside_geofence", "last_resort_hover"], left_geofence=True, failsafes=2
    )
    runs[6] = {"seed": 6, "error": "RuntimeError: boom"}
    replay = {seed: f"replay {seed}" for seed in range(8)}
    out = report(runs, wall_s=20.0, replay=replay)
    assert (out["runs"], out["docked"]) == (8, 6)  # 2 did not dock, 6 did not fly
    assert out["dock_rate"] == 6 / 8
    assert out["dock_rate_lower95"] == wilson_interval(6, 8)[0]
    assert (out["runaways"], out["geofence_exits"], out["did_not_fly"]) == (1, 1, 1)
    assert (out["failsafes"], out["runs_with_failsafe"]) == (2, 1)
    # Position: the largest axis of each run (0.01 (seed + 1)), over the 7 runs that flew.
    flown = [0.01 * (seed + 1) for seed in (0, 1, 2, 3, 4, 5, 7)]
    assert out["rmse_op_p_m_p50"] == pytest.approx(0.04)
    assert out["rmse_op_p_m_max"] == pytest.approx(max(flown))
    # Attitude: largest axis 2 (seed + 1) deg, sorted 2, 4, ..., 12, 16: p95 at rank 5.7.
    assert out["rmse_op_att_deg_p95"] == pytest.approx(12.0 + 0.7 * (16.0 - 12.0))
    assert out["rmse_cart_p_m_p50"] is None  # no run flew Cartesian
    # The fork held 0.1 (seed + 1) s in the runs that flew; seed 2's summary has no hold time.
    assert out["dock_held_s_p50"] == pytest.approx(0.45) and out["dock_held_s_min"] == 0.1
    assert out["flown_s"] == 70.0 and out["realtime_factor"] == 3.5
    worst = [row["seed"] for row in out["worst"]]
    assert worst[:3] == [6, 5, 2]  # did not fly, runaway, not docked
    assert out["worst"][0]["replay"] == "replay 6"
    assert "did not fly" in out["worst"][0]["verdict"]


def test_verdicts_say_how_a_run_ended() -> None:
    assert verdict(_summary(0)) == "docked, closest 1.0 mm"
    no_valve = verdict(_summary(0, docking=None, setpoints_received=0, left_geofence=True))
    assert no_valve == (
        "no setpoint reached the world (the daemon never flew), left the geofence, no valve"
    )
    runaway = verdict(_summary(1, faults=["tracking_diverged", "last_resort_hover"]))
    assert verdict(_summary(1, faults=["tracking_diverged"])) == "docked, closest 2.0 mm"
    assert runaway == "runaway, docked, closest 2.0 mm"


def test_a_fork_in_the_hub_of_a_session_flown_otherwise_is_not_docked() -> None:
    """Seed 7 of a stiff [mpc] row: Operation refused after Locking (the robot pitched 11 deg
    off), the fork drifted within 9.8 mm of the hub in Locking. The session was not flown."""
    drifted = _summary(3, modes_as_expected=False)
    assert verdict(drifted) == "modes not as expected, not docked, closest 4.0 mm"
    out = report([_summary(0), drifted], wall_s=1.0, replay={0: "", 3: ""})
    assert (out["runs"], out["docked"]) == (2, 1)


def test_replay_line_names_only_what_differs_from_the_defaults(tmp_path: Path) -> None:
    default = FlightRequest("paper_experiment", DEFAULT_CONFIG, DEFAULT_WORLD, 4, tmp_path)
    assert default.replay_command(lockstep=True) == (
        "teleopd sim --lockstep --scenario paper_experiment --seed 4"
    )
    assert default.replay_command(lockstep=False) == (
        "teleopd sim --scenario paper_experiment --seed 4"
    )
    custom = FlightRequest("x", tmp_path / "c.toml", DEFAULT_WORLD, 9, tmp_path, 30.0)
    assert custom.replay_command(lockstep=True) == (
        f"teleopd sim --lockstep --scenario x --config {tmp_path / 'c.toml'} --seed 9 --duration 30"
    )


def test_progress_line_estimates_the_time_left() -> None:
    assert clock(3725) == "1:02:05" and clock(65.4) == "1:05"
    line = progress_line(3, 10, 2, 90.0)
    assert line.startswith("[" + "#" * 9 + "." * 21 + "] 3/10 runs, 2 docked, 1:30 elapsed")
    assert line.endswith("~3:30 left")
    assert progress_line(0, 10, 0, 0.0).endswith("estimating")


def test_runs_fly_in_lockstep_unless_told_real_time() -> None:
    assert campaign.chosen_flight(realtime=False) == (fly_lockstep, "lockstep")
    assert campaign.chosen_flight(realtime=True) == (fly_realtime, "real time")


def stub_flight(request: FlightRequest) -> dict[str, Any]:
    """A flight that flies nothing: a made-up summary per seed (seed 3 raises)."""
    if request.seed == 3:
        raise RuntimeError("the stub cannot fly seed 3")
    docked = request.seed % 2 == 0
    closest = 0.01 if docked else 0.2
    dock = {"docked": docked, "closest_m": closest, "angle_at_closest_deg": 1.0}
    return _summary(request.seed, docking=dock)


@pytest.mark.parametrize("workers", [1, pytest.param(2, marks=pytest.mark.flight)])
def test_campaign_command_reports_json_and_draws_figures(
    workers: int,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setattr(campaign, "chosen_flight", lambda realtime: (stub_flight, "stub"))
    argv = ["campaign", "--runs", "6", "--seed", "1", "--workers", str(workers)]
    args = build_parser().parse_args([*argv, "--out", str(tmp_path), "--json"])
    assert campaign.run(args) == 1  # seed 3 did not fly
    captured = capsys.readouterr()
    out = json.loads(captured.out.strip().splitlines()[-1])
    assert out.keys() >= CAMPAIGN_JSON_KEYS
    # Seeds 1..6: 2, 4, 6 dock; 1 and 5 do not; 3 raised.
    assert (out["runs"], out["docked"], out["did_not_fly"]) == (6, 3, 1)
    assert out["dock_rate_lower95"] == pytest.approx(wilson_interval(3, 6)[0])
    assert out["worst"][0]["seed"] == 3
    assert out["worst"][0]["replay"] == (
        "teleopd sim --lockstep --scenario paper_experiment --seed 3"  # without --realtime
    )
    assert "6/6 runs" in captured.err  # the progress bar reached the end
    (folder,) = tmp_path.glob("campaign-paper_experiment-*")
    runs = [json.loads(line) for line in (folder / "runs.jsonl").read_text().splitlines()]
    assert [run["seed"] for run in runs] == [1, 2, 3, 4, 5, 6]
    assert "the stub cannot fly seed 3" in (folder / "run-3" / "error.txt").read_text()
    for name in ("docking_cdf.png", "rmse_histograms.png", "docking_vs_parameters.png"):
        assert (folder / "figures" / name).stat().st_size > 1000
    assert json.loads((folder / "campaign.json").read_text())["docked"] == 3


def test_campaign_stops_on_a_bad_world_before_any_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    world = tmp_path / "world.toml"
    world.write_text("[randomization]\nmass_fraction = 2.0\n")
    args = build_parser().parse_args(["campaign", "--world", str(world), "--out", str(tmp_path)])
    assert campaign.run(args) == 2
    assert f"{world}: randomization.mass_fraction:" in capsys.readouterr().err
    assert not list(tmp_path.glob("campaign-*"))


def test_runs_is_a_positive_count() -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["campaign", "--runs", "0"])


def dying_flight(request: FlightRequest) -> dict[str, Any]:
    """A flight whose worker process dies outright on seed 2."""
    if request.seed == 2:
        os._exit(3)
    return _summary(request.seed)


@pytest.mark.flight  # two worker processes
def test_a_worker_that_dies_is_a_run_that_did_not_fly() -> None:
    requests = [
        FlightRequest("x", DEFAULT_CONFIG, DEFAULT_WORLD, seed, Path("unused")) for seed in (1, 2)
    ]
    runs = campaign.fly_all(requests, dying_flight, 2, lambda done, results: None)
    assert [run["seed"] for run in runs] == [1, 2]
    assert "error" in runs[1] and runs[1]["error"].startswith("worker:")


@pytest.mark.flight
def test_a_real_time_run_flies_its_seeds_world_with_the_daemon(tmp_path: Path) -> None:
    """The real-time flight (the real daemon over loopback, on free ports): the seed's drawn
    world flies operation_follow and the summary says what was drawn. The ranges are those that
    do not tip the robot before the daemon's first setpoint (the world's start hover)."""
    world = tmp_path / "world.toml"
    world.write_text(
        "[randomization]\n"
        "cog_horizontal_m = 0.0\ncog_vertical_m = 0.0\nwind_horizontal_n = 0.0\n"
        "thrust_scale_fraction = 0.0\ngust_amplitude_n = 0.0\n"
    )
    request = FlightRequest("operation_follow", DEFAULT_CONFIG, world, 7, tmp_path / "run-7")
    summary = fly_realtime(request)
    draw = draw_world(load_world(world), 7)
    assert summary["seed"] == 7 and summary["mocap_rate_hz"] == draw.mocap_rate_hz
    assert summary["plant"] == draw.plant.model_dump(mode="json")
    assert summary["modes"] == ["operation", "idle"], summary
    assert summary["completed"] and not summary["left_geofence"]


@pytest.mark.parametrize(
    ("flags", "kept"), [([], False), (["--flight-logs"], True), (["--realtime"], True)]
)
def test_runs_keep_their_flight_logs_when_told_or_flown_in_real_time(
    flags: list[str], kept: bool, tmp_path: Path
) -> None:
    """A lockstep run's replay line flies it again to the bit, so by default no log is kept."""
    args = build_parser().parse_args(["campaign", "--runs", "2", *flags])
    assert [r.flight_logs for r in campaign.requests_for(args, tmp_path)] == [kept, kept]
