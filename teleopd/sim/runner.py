"""`teleopd sim`: the simulated world with the real daemon in the loop, then a summary.

The daemon runs as its own process (``teleopd run``), exactly as on the robot, with the given
config plus one extra telemetry target on which the world listens (so a `teleopd display` on the
default target keeps working beside it). Everything else is loopback UDP between real peers.
The run's files go to one folder: the daemon's config and log, the summary as JSON, the
daemon's flight log (flights/) and, with matplotlib, its figures (figures/, `teleopd plot`).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import logging
import signal
import sys
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from protocol.telemetry import Status, TelemetryDecodeError, decode
from teleopd.config import (
    Config,
    ConfigError,
    PlantConfig,
    WorldConfig,
    dump_toml,
    load_config,
    load_world,
)
from teleopd.links.ticker import every
from teleopd.links.udp import Address, UdpEndpoint, bound_socket, open_endpoint
from teleopd.plot import sim_figures
from teleopd.scenario import Scenario, load_scenario
from teleopd.sim import scheduling
from teleopd.sim.flight_controller import DEFAULT_SIM_AUTOPILOT, SIM_AUTOPILOTS
from teleopd.sim.randomization import WorldDraw, draw_world
from teleopd.sim.summary import (
    docking,
    failsafes,
    faults_raised,
    left_box,
    mode_sequence,
    ridden_through,
    tracking_rmse,
)
from teleopd.sim.world import MOCAP_RATE_HZ, World
from teleopd.view import VIEW_LISTEN, WS_PORT

log = logging.getLogger("teleopd.sim")

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "configs" / "scenarios"
DEFAULT_CONFIG = ROOT / "configs" / "teleopd.toml"
DEFAULT_WORLD = ROOT / "configs" / "world.toml"
WORLD_TELEMETRY: Address = ("127.0.0.1", 9871)
PROGRESS_EVERY_S = 5.0
Echo = Callable[[str], None]
STOP_TIMEOUT_S = 5.0
GC_FREEZE_INTERVAL_S = 1.0
"""How often the world moves its surviving objects out of the garbage collector's scans."""
FLIGHT_LOGS = "flights"
"""The daemon's flight logs go to this folder in the run folder."""


def quiet(line: str) -> None:
    """An echo that prints nothing: for flights whose progress lines nobody reads (a campaign's
    runs, a benchmark's, lockstep by default)."""


def add_flight_arguments(parser: argparse.ArgumentParser) -> None:
    """What a simulated flight is of: --scenario, --config (the daemon's), --world (`teleopd
    sim` and `teleopd campaign`)."""
    parser.add_argument(
        "--scenario",
        default="paper_experiment",
        metavar="NAME",
        help=f"a scenario in {SCENARIOS} (name without .toml) or a path "
        "(default: paper_experiment)",
    )
    parser.add_argument(
        "--config",
        type=Path,
        default=DEFAULT_CONFIG,
        metavar="FILE",
        help="the daemon's config (default: configs/teleopd.toml)",
    )
    parser.add_argument(
        "--world",
        type=Path,
        default=DEFAULT_WORLD,
        metavar="FILE",
        help="the simulated world: [plant] and the --seed ranges (default: configs/world.toml)",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `teleopd sim`."""
    add_flight_arguments(parser)
    parser.add_argument(
        "--seed",
        type=int,
        metavar="N",
        help="draw the plant and Motive's rate from the world's [randomization] ranges with "
        "seed N (default: the world's [plant] as it is, at --mocap-hz)",
    )
    parser.add_argument(
        "--duration", type=float, metavar="S", help="stop after S seconds (default: the scenario)"
    )
    parser.add_argument(
        "--natnet", choices=["3.0", "4.1"], default="4.1", help="NatNet version Motive streams"
    )
    parser.add_argument(
        "--mocap-hz",
        type=float,
        metavar="HZ",
        help=f"Motive's frame rate (default {MOCAP_RATE_HZ:.0f}, or the --seed draw's); the "
        "control tick runs on every k-th frame at any rate from mpc.min_rate_hz up (README, "
        "Timing)",
    )
    parser.add_argument(
        "--out", type=Path, default=Path("runs"), metavar="DIR", help="where the run folder goes"
    )
    parser.add_argument(
        "--autopilot",
        choices=sorted(SIM_AUTOPILOTS),
        default=DEFAULT_SIM_AUTOPILOT,
        help="what the simulated flight controller answers as: its HEARTBEAT autopilot type, "
        "AUTOPILOT_VERSION and, for ardupilot-bridge, the Lua bridge's announcement "
        f"(default {DEFAULT_SIM_AUTOPILOT}, which the default profile flies)",
    )
    parser.add_argument(
        "--no-daemon",
        action="store_true",
        help="run only the world; start `teleopd run` yourself on the same config",
    )
    parser.add_argument(
        "--lockstep",
        action="store_true",
        help="fly the world and the daemon in this process on a virtual clock, as fast as the "
        "machine computes (no sockets, no sleeps; the same seed gives the same flight); the "
        "summary gives the real-time factor",
    )


def world_for_seed(world: WorldConfig, seed: int | None) -> WorldDraw:
    """Seed's draw from world's ranges; without a seed, world's [plant] as it is (seed 0)."""
    if seed is None:
        return WorldDraw(0, world.plant, MOCAP_RATE_HZ)
    return draw_world(world, seed)


def scenario_path(name: str) -> Path:
    """A scenario by name (configs/scenarios/NAME.toml) or by path."""
    path = Path(name)
    return path if path.suffix == ".toml" or path.exists() else SCENARIOS / f"{name}.toml"


def run(args: argparse.Namespace) -> int:
    """The `teleopd sim` command."""
    try:
        config = load_config(args.config)
        world = load_world(args.world)
        scenario = load_scenario(scenario_path(args.scenario))
    except ConfigError as error:
        print(f"teleopd sim: {error}", file=sys.stderr)
        return 2
    if args.lockstep and args.no_daemon:
        print("teleopd sim: --lockstep runs the daemon itself; drop --no-daemon", file=sys.stderr)
        return 2
    draw = world_for_seed(world, args.seed)
    if args.seed is not None and args.mocap_hz not in (None, draw.mocap_rate_hz):
        log.info(
            "Motive at %.0f Hz (--mocap-hz), not the draw's %.0f Hz",
            args.mocap_hz,
            draw.mocap_rate_hz,
        )
    mocap_rate_hz = draw.mocap_rate_hz if args.mocap_hz is None else args.mocap_hz
    folder = args.out / time.strftime(f"sim-{scenario.spec.name}-%Y%m%d-%H%M%S")
    folder.mkdir(parents=True, exist_ok=True)
    version = (4, 1) if args.natnet == "4.1" else (3, 0)
    duration = scenario.duration_s if args.duration is None else args.duration
    if args.lockstep:
        from teleopd.sim import lockstep  # imports the daemon, which the real-time world needs not

        try:
            summary = lockstep.fly(
                config,
                scenario,
                folder,
                duration,
                version,
                mocap_rate_hz=mocap_rate_hz,
                echo=print,
                autopilot=args.autopilot,
                plant=draw.plant,
                seed=draw.seed,
            )
        except ConfigError as error:
            print(f"teleopd sim: {error}", file=sys.stderr)
            return 2
    else:
        config = with_view_target(config)
        print(
            f"watch it in Foxglove: teleopd view --config {folder / 'teleopd.toml'} --scenario "
            f"{args.scenario}, then Open connection ws://127.0.0.1:{WS_PORT}",
            flush=True,
        )
        summary = asyncio.run(
            simulate(
                config,
                scenario,
                folder,
                duration,
                version,
                start_daemon=not args.no_daemon,
                mocap_rate_hz=mocap_rate_hz,
                yield_cpu=True,
                autopilot=args.autopilot,
                plant=draw.plant,
                seed=draw.seed,
            )
        )
    print_summary(summary, folder)
    print(sim_figures(folder / FLIGHT_LOGS, folder / "figures"))
    return 0 if summary["completed"] else 1


class TelemetryLog:
    """Statuses the daemon sent, with the world time they arrived at."""

    def __init__(self, world: World, echo: Echo) -> None:
        self.world = world
        self.echo = echo
        self.statuses: list[Status] = []
        self.times: list[float] = []
        self.invalid = 0
        self.changed = asyncio.Event()

    def on_datagram(self, data: bytes, source: Address, now: float) -> None:
        """Keep each valid status; report mode changes as they happen."""
        try:
            status = decode(data)
        except TelemetryDecodeError:
            self.invalid += 1
            return
        t = self.world.clock(now)
        if not self.statuses or self.statuses[-1].mode != status.mode:
            self.echo(f"[{t:6.1f} s] mode {status.mode}")
        self.statuses.append(status)
        self.times.append(t)
        self.changed.set()

    async def wait_for(self, predicate: Callable[[Status], bool], timeout_s: float) -> Status:
        """The first status from now on that satisfies predicate (TimeoutError after timeout_s)."""
        seen = len(self.statuses)

        async def scan() -> Status:
            nonlocal seen
            while True:
                for status in self.statuses[seen:]:
                    if predicate(status):
                        return status
                seen = len(self.statuses)
                self.changed.clear()
                await self.changed.wait()

        return await asyncio.wait_for(scan(), timeout_s)


def with_view_target(config: Config) -> Config:
    """The config also sending telemetry to where `teleopd view` listens by default."""
    host, port = VIEW_LISTEN
    targets = [*config.telemetry.targets, f"{host}:{port}"]
    return config.model_copy(
        update={"telemetry": config.telemetry.model_copy(update={"targets": targets})}
    )


def daemon_config(
    config: Config, world_telemetry: Address = WORLD_TELEMETRY, folder: Path | None = None
) -> Config:
    """The user's config plus the world's telemetry target (and flight logs under folder)."""
    target = f"{world_telemetry[0]}:{world_telemetry[1]}"
    telemetry = config.telemetry.model_copy(update={"targets": [*config.telemetry.targets, target]})
    update: dict[str, object] = {"telemetry": telemetry}
    if folder is not None:
        flights = str((folder / FLIGHT_LOGS).resolve())
        update["recording"] = config.recording.model_copy(update={"folder": flights})
    return config.model_copy(update=update)


@dataclass
class SimSession:
    """A running world (and daemon process) with the telemetry the world receives."""

    world: World
    telemetry: TelemetryLog
    folder: Path
    process: asyncio.subprocess.Process | None

    async def kill_and_restart(self) -> None:
        """SIGKILL the daemon (no last setpoint, no stats) and start it again on its config."""
        if self.process is not None and self.process.returncode is None:
            self.process.kill()
            await self.process.wait()
        self.process = await start_daemon_process(self.folder)


async def start_daemon_process(folder: Path) -> asyncio.subprocess.Process:
    """`teleopd run` on folder/teleopd.toml, logging to folder/daemon.log (appended)."""
    with (folder / "daemon.log").open("ab") as daemon_log, scheduling.normal():
        return await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "teleopd.cli",
            "run",
            "--config",
            str(folder / "teleopd.toml"),
            "--stats-json",
            str(folder / "daemon-stats.json"),
            stdout=daemon_log,
            stderr=daemon_log,
        )


@contextlib.asynccontextmanager
async def sim_session(
    config: Config,
    scenario: Scenario,
    folder: Path,
    natnet_version: tuple[int, int] = (4, 1),
    start_daemon: bool = True,
    mocap_rate_hz: float = MOCAP_RATE_HZ,
    echo: Echo = print,
    world_telemetry: Address = WORLD_TELEMETRY,
    daemon: Config | None = None,
    signing_key: bytes | None = None,
    yield_cpu: bool = False,
    autopilot: str = DEFAULT_SIM_AUTOPILOT,
    plant: PlantConfig | None = None,
    seed: int = 0,
) -> AsyncIterator[SimSession]:
    """Start the world and `teleopd run` (on daemon, else config); on exit SIGTERM it, close all.

    yield_cpu: the world's thread never preempts the daemon (teleopd.sim.scheduling), for runs
    that show or measure the daemon's timing; tests leave it off, so that the world keeps real
    time against whatever else the machine runs. autopilot: what the flight controller answers
    as (teleopd.sim.flight_controller.SIM_AUTOPILOTS). plant and seed: the world's plant (default
    the nominal robot) and the seed of its noise and gust phases.
    """
    world = World(
        config,
        scenario,
        plant,
        seed=seed,
        natnet_version=natnet_version,
        mocap_rate_hz=mocap_rate_hz,
        signing_key=signing_key,
        autopilot=autopilot,
    )
    telemetry = TelemetryLog(world, echo)
    listener = await open_endpoint(
        bound_socket(*world_telemetry), UdpEndpoint(telemetry.on_datagram)
    )
    # The world plays Motive in real time, but a full garbage collection scans every object the
    # process holds: in a 30-minute soak the world's trace and telemetry log grew until one
    # stopped Motive's frames long enough for robot_stale and failsafe
    # (docs/performance.md#runner). What is alive now (in a test run, the whole
    # pytest session) is collected and frozen at once (every's first call), and what survives is
    # frozen again every second, so a collection only ever scans the last second's objects.
    gc.collect()
    freezer = every(GC_FREEZE_INTERVAL_S, lambda now: gc.freeze())
    await world.start()
    session = SimSession(world, telemetry, folder, None)
    with scheduling.batch() if yield_cpu else contextlib.nullcontext():
        try:
            toml = dump_toml(daemon_config(daemon or config, listener.local_address, folder))
            (folder / "teleopd.toml").write_text(toml)
            if start_daemon:
                (folder / "daemon.log").write_bytes(b"")
                session.process = await start_daemon_process(folder)
            else:
                echo(
                    f"the world waits for a daemon: teleopd run --config {folder / 'teleopd.toml'}"
                )
            yield session
        finally:
            await stop_daemon(session.process)
            await world.close()
            listener.close()
            freezer.close()
            gc.unfreeze()


async def simulate(
    config: Config,
    scenario: Scenario,
    folder: Path,
    duration_s: float,
    natnet_version: tuple[int, int] = (4, 1),
    start_daemon: bool = True,
    mocap_rate_hz: float = MOCAP_RATE_HZ,
    echo: Echo = print,
    world_telemetry: Address = WORLD_TELEMETRY,
    yield_cpu: bool = False,
    autopilot: str = DEFAULT_SIM_AUTOPILOT,
    plant: PlantConfig | None = None,
    seed: int = 0,
) -> dict[str, object]:
    """Run the world (and the daemon) for duration_s; return the summary as a plain dict
    (yield_cpu, autopilot, plant and seed as for sim_session)."""
    async with sim_session(
        config,
        scenario,
        folder,
        natnet_version,
        start_daemon,
        mocap_rate_hz,
        echo,
        world_telemetry,
        yield_cpu=yield_cpu,
        autopilot=autopilot,
        plant=plant,
        seed=seed,
    ) as session:
        await _play(session.world, session.telemetry, duration_s, session.process, echo)
    process = session.process
    exit_code = None if process is None else process.returncode
    summary = summarize(session.world, session.telemetry, exit_code, duration_s)
    (folder / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


async def _play(
    world: World,
    telemetry: TelemetryLog,
    duration_s: float,
    process: asyncio.subprocess.Process | None,
    echo: Echo,
) -> None:
    """Wait out the scenario, printing progress; stop early if the daemon dies (the world's
    clock starts when teleopd is heard: World.begin)."""
    while (left := duration_s - world.clock(time.monotonic())) > 0.0 or not world.begun:
        wait = min(PROGRESS_EVERY_S, left)
        if process is not None:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(process.wait(), timeout=max(wait, 0.0))
            if process.returncode is not None:
                log.error("the daemon exited with %s", process.returncode)
                return
        else:
            await asyncio.sleep(max(wait, 0.0))
        echo(progress_line(world, telemetry, world.clock(time.monotonic())))


def progress_line(world: World, telemetry: TelemetryLog, t: float) -> str:
    """Where the flight is at world time t: the scenario's segment, the mode, the robot."""
    truth = world.truth()
    mode = telemetry.statuses[-1].mode if telemetry.statuses else "(no telemetry)"
    segment = world.scenario.segment_at(t).name
    p = ", ".join(f"{x:+.2f}" for x in truth.p)
    return f"[{t:6.1f} s] {segment:<18} mode {mode:<10} robot ({p}) m"


async def stop_daemon(process: asyncio.subprocess.Process | None) -> int | None:
    """SIGTERM the daemon and wait for it (kill it if it does not go)."""
    if process is None:
        return None
    if process.returncode is None:
        process.send_signal(signal.SIGTERM)
        try:
            await asyncio.wait_for(process.wait(), timeout=STOP_TIMEOUT_S)
        except TimeoutError:
            process.kill()
            await process.wait()
    return process.returncode


def summarize(
    world: World, telemetry: TelemetryLog, exit_code: int | None, duration_s: float
) -> dict[str, object]:
    """The run's summary: modes, RMSE per mode, docking, daemon health."""
    scenario = world.scenario
    trace = world.trace
    truth_t, truth_p, truth_q = np.array(trace.t), np.array(trace.p), np.array(trace.q)
    modes = mode_sequence(telemetry.statuses)
    expected = scenario.expected_modes()
    valve = scenario.spec.world.valve
    dock = None
    if valve is not None and len(truth_t):
        tool = np.asarray(world.config.robot.end_effector_offset_m, dtype=float)
        dock = docking(valve, truth_t, truth_p, truth_q, tool)
    rmse = (
        tracking_rmse(telemetry.statuses, telemetry.times, truth_t, truth_p, truth_q)
        if len(truth_t)
        else []
    )
    full_run = duration_s >= scenario.duration_s
    safety = world.config.safety
    return {
        "scenario": scenario.spec.name,
        "seconds": duration_s,
        "seed": world.seed,
        "mocap_rate_hz": world.mocap_rate_hz,
        "plant": world.plant.options.model_dump(mode="json"),
        "modes": modes,
        "expected_modes": expected,
        "modes_as_expected": modes == expected,
        "failsafes_ridden_through": ridden_through(telemetry.statuses),
        "failsafes": failsafes(telemetry.statuses),
        "faults": faults_raised(telemetry.statuses),
        "left_geofence": left_box(truth_p, safety.geofence_min_m, safety.geofence_max_m),
        "rmse": [asdict(r) for r in rmse],
        "docking": None if dock is None else asdict(dock),
        "final_robot_p_m": truth_p[-1].tolist() if len(truth_t) else None,
        "setpoints_received": trace.commands,
        "statuses": len(telemetry.statuses),
        "rejections": dict(telemetry.statuses[-1].rejections or {}) if telemetry.statuses else {},
        "invalid_statuses": telemetry.invalid,
        "daemon_exit_code": exit_code,
        "completed": bool(
            telemetry.statuses
            and (not full_run or modes == expected)
            and (dock is None or not full_run or dock.docked)
            and exit_code in (0, None)
        ),
    }


def _short(value: object) -> str:
    """A drawn value for the summary: floats to 4 significant digits, lists item by item."""
    if isinstance(value, list):
        return "[" + ", ".join(_short(v) for v in value) + "]"
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def print_summary(summary: dict[str, object], folder: Path) -> None:
    """The short human summary at the end of a run."""
    print("\n=== teleopd sim summary ===")
    print(f"scenario     {summary['scenario']} ({summary['seconds']:.0f} s)")
    print(f"world        seed {summary['seed']}, Motive at {summary['mocap_rate_hz']:.0f} Hz")
    for key, value in summary["plant"].items():  # type: ignore[attr-defined]
        print(f"  plant      {key} = {_short(value)}")
    print(f"modes        {' -> '.join(summary['modes']) or '(none)'}")  # type: ignore[arg-type]
    expected_ok = "as expected" if summary["modes_as_expected"] else "expected"
    print(f"             {expected_ok}: {' -> '.join(summary['expected_modes'])}")  # type: ignore[arg-type]
    if summary["failsafes_ridden_through"]:
        print(
            f"failsafe     {summary['failsafes_ridden_through']} brief robot-pose loss(es) "
            "ridden through (back in the mode left; see daemon.log)"
        )
    for row in summary["rmse"]:  # type: ignore[attr-defined]
        p = " ".join(f"{x * 1000:6.1f}" for x in row["position_m"])
        a = " ".join(f"{x:5.2f}" for x in row["attitude_deg"])
        print(f"RMSE {row['mode']:<10} position x y z [mm] {p}   roll pitch yaw [deg] {a}")
    dock = summary["docking"]
    if isinstance(dock, dict):
        verdict = "DOCKED" if dock["docked"] else "not docked"
        print(
            f"valve        {verdict}: closest {dock['closest_m'] * 1000:.1f} mm "
            f"at {dock['angle_at_closest_deg']:.1f} deg; held within tolerance for "
            f"{dock['held_s']:.2f} s at most"
        )
    print(
        f"daemon       exit code {summary['daemon_exit_code']}, "
        f"{summary['setpoints_received']} setpoints received"
    )
    if summary["faults"]:
        print(f"faults       {', '.join(summary['faults'])}")  # type: ignore[arg-type]
    if summary["left_geofence"]:
        print("geofence     the robot LEFT the geofence")
    if summary["rejections"]:
        print(f"rejected     {summary['rejections']}")
    if summary.get("lockstep"):
        print(
            f"lockstep     {summary['seconds']:.0f} s of flight at "
            f"{summary['realtime_factor']:.1f}x real time ({summary['wall_s']:.1f} s wall, "
            f"{summary['setup_s']:.1f} s of it set-up)"
        )
    print(f"log          {folder}/ (daemon.log, teleopd.toml, summary.json, {FLIGHT_LOGS}/)")
    print("result       " + ("OK" if summary["completed"] else "FAILED"))
