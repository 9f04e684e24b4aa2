"""`teleopd sim --lockstep` and `teleopd campaign`: the world and the daemon on one virtual clock.

The parity with the real-time daemon over loopback is in test_paper_scenario (it flies the
paper session both ways).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from teleopd.cli import main
from teleopd.config import load_config, load_world
from teleopd.control.mpc import Mpc
from teleopd.pilot import ActuatorSetpoint, Pilot
from teleopd.recording import Record, Session, load_session
from teleopd.replay import compare, pilot_calls, replay
from teleopd.scenario import load_scenario
from teleopd.sim import lockstep
from teleopd.sim.randomization import draw_world
from teleopd.sim.runner import DEFAULT_CONFIG, DEFAULT_WORLD, FLIGHT_LOGS, scenario_path
from tests.helpers import CAMPAIGN_JSON_KEYS, ticks_on_their_prepared_time

pytestmark = pytest.mark.flight  # flies the simulated world

SEED = 5
WALL_CLOCK_KEYS = ("wall_s", "flight_wall_s", "setup_s", "realtime_factor")


def _fly_seeded(folder: Path, seed: int = SEED) -> dict[str, Any]:
    """operation_follow in lockstep in the world drawn with seed from the default world file."""
    draw = draw_world(load_world(DEFAULT_WORLD), seed)
    scenario = load_scenario(scenario_path("operation_follow"))
    return lockstep.fly(
        load_config(DEFAULT_CONFIG),
        scenario,
        folder,
        scenario.duration_s,
        mocap_rate_hz=draw.mocap_rate_hz,
        plant=draw.plant,
        seed=draw.seed,
    )


@pytest.fixture(scope="module")
def twice(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The run folders of the same seeded flight flown twice."""
    folders = (tmp_path_factory.mktemp("first"), tmp_path_factory.mktemp("second"))
    for folder in folders:
        _fly_seeded(folder)
    return folders


def _without_wall_clock(summary: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in summary.items() if k not in WALL_CLOCK_KEYS}


def test_the_same_seed_flies_the_same_flight_to_the_bit(twice: tuple[Path, Path]) -> None:
    """Every record the daemon logged (each input with its virtual time, each target and
    command) and the world's summary are equal; only the wall-clock figures differ (the run's
    wall time and each solve's duration)."""
    first, second = (json.loads((f / "summary.json").read_text()) for f in twice)
    assert first["completed"] and first["modes"] == ["operation", "idle"], first
    assert _without_wall_clock(first) == _without_wall_clock(second)
    first_log, second_log = (_without_solve_times(load_session(f / FLIGHT_LOGS)) for f in twice)
    assert len(first_log) > 10_000
    assert first_log == second_log


def _without_solve_times(session: Session) -> list[Record]:
    """A flight log's records without each solve's wall-clock duration (mpc_ms)."""
    return [{k: v for k, v in r.items() if k != "mpc_ms"} for r in session.records]


def test_another_seed_flies_another_world(twice: tuple[Path, Path], tmp_path: Path) -> None:
    other = _fly_seeded(tmp_path, SEED + 1)
    first = json.loads((twice[0] / "summary.json").read_text())
    assert other["plant"] != first["plant"]
    assert other["rmse"] != first["rmse"]


def test_a_lockstep_flight_replays_to_the_bit(twice: tuple[Path, Path]) -> None:
    """No solve is judged against the wall clock in lockstep, so `teleopd replay` repeats
    every target and every command exactly."""
    session = load_session(twice[0] / FLIGHT_LOGS)
    report = compare(session, session.config, replay(session, session.config))
    assert report.problems == [] and report.overruns_repeated == 0
    assert report.targets.identical and report.commands.identical and report.modes_same
    assert report.commands.rows > 2000


def test_every_tick_on_a_jitter_free_clock_uses_its_preparation(
    twice: tuple[Path, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each control tick runs at the time the one before prepared its QP for (the phase lock's
    expected frame arrival), and so starts from that preparation: the whole tick's build is
    off the path from frame to setpoint. The exception is a tick measured past
    relinearize_tolerance from the state its preparation started from, which builds its own;
    the estimator's prediction is rarely that far off. The real-time test checks the same on
    the ticks the host let run on time (test_daemon_sim)."""
    session = load_session(twice[0] / FLIGHT_LOGS)
    on_time, prepared_before = ticks_on_their_prepared_time(session.records)
    assert on_time == prepared_before > 2000
    strayed: list[bool] = []
    check = Mpc._strayed

    def counted(mpc: Mpc, x: np.ndarray, thrust: np.ndarray) -> bool:
        strayed.append(check(mpc, x, thrust))
        return strayed[-1]

    monkeypatch.setattr(Mpc, "_strayed", counted)
    pilot = Pilot(session.config, mpc_time_budget=False)
    results = [(kind, call()) for kind, call in pilot_calls(session, pilot)]
    setpoints = [setpoint for kind, setpoint in results if kind == "control"]
    actuators = [s for s in setpoints if isinstance(s, ActuatorSetpoint)]
    assert len(actuators) == on_time
    assert sum(s.mpc_prepared for s in actuators) == on_time - sum(strayed)
    assert sum(strayed) <= 0.01 * on_time  # 2 of 2160 here: body rates 0.7-1 rad/s off


def test_the_daemon_links_ran_on_the_virtual_network(twice: tuple[Path, Path]) -> None:
    """The daemon's links decoded the world's bytes: the NatNet session came up, the autopilot
    check passed, setpoints reached the flight controller, nothing was rejected, and the log
    lines carry virtual times (the clock starts at lockstep.CLOCK_START_S)."""
    summary = json.loads((twice[0] / "summary.json").read_text())
    assert summary["setpoints_received"] > 2000 and summary["rejections"] == {}
    log = (twice[0] / lockstep.LOG_FILE).read_text()
    assert "mocap: ServerConnected" in log and "profile actuator can fly it" in log
    first_stamp = float(log.split()[0])
    assert first_stamp == lockstep.CLOCK_START_S


def test_sim_lockstep_prints_the_draw_and_the_real_time_factor(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["sim", "--lockstep", "--scenario", "operation_follow", "--seed", "2"]
    assert main([*argv, "--duration", "3", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "world        seed 2" in out and "plant      mass_error_fraction = " in out
    assert "x real time" in out and "result       OK" in out
    (summary_file,) = tmp_path.glob("sim-operation_follow-*/summary.json")
    summary = json.loads(summary_file.read_text())
    assert summary["lockstep"] and summary["seconds"] == 3.0 and summary["realtime_factor"] > 0


def test_sim_lockstep_refuses_what_it_cannot_fly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["sim", "--lockstep", "--no-daemon", "--out", str(tmp_path)]) == 2
    assert "drop --no-daemon" in capsys.readouterr().err
    config = tmp_path / "px4.toml"
    config.write_text('[mavlink]\nprofile = "px4_dds"\n')
    assert main(["sim", "--lockstep", "--config", str(config), "--out", str(tmp_path)]) == 2
    assert "lockstep flies the MAVLink profiles only" in capsys.readouterr().err


def test_a_five_run_campaign_flies_seeded_lockstep_runs_in_workers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """CI's short campaign: five seeded lockstep runs of operation_follow (18 s each; a paper
    session campaign is minutes even at five runs), two worker processes at a time. Each run
    flies its seed's world through the expected modes, and the report's last line has the
    figures the issue names (the docking ones say none docked: this scenario has no valve)."""
    argv = ["campaign", "--scenario", "operation_follow", "--runs", "5", "--seed", "10"]
    code = main([*argv, "--workers", "2", "--json", "--out", str(tmp_path)])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out.keys() >= CAMPAIGN_JSON_KEYS
    assert code == 0 and out["flight"] == "lockstep"
    assert (out["runs"], out["did_not_fly"], out["docked"], out["runaways"]) == (5, 0, 0, 0)
    (folder,) = tmp_path.glob("campaign-operation_follow-*")
    runs = [json.loads(line) for line in (folder / "runs.jsonl").read_text().splitlines()]
    assert [run["seed"] for run in runs] == [10, 11, 12, 13, 14]
    assert all(run["lockstep"] and run["modes_as_expected"] for run in runs), runs
    assert not list(folder.glob("run-*/flights/*"))  # no --flight-logs: none kept
    draws = [draw_world(load_world(DEFAULT_WORLD), seed) for seed in range(10, 15)]
    assert [run["plant"] for run in runs] == [d.plant.model_dump(mode="json") for d in draws]
    assert 0.0 < out["rmse_op_p_m_p50"] <= out["rmse_op_p_m_p95"]
