"""The `teleopd` command line: one subcommand per job, each with its own --help."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from teleopd.config import ConfigError, dump_toml, load_config

DESCRIPTION = """\
teleopd flies an omnidirectional tiltable quadrotor from the operator's hand: OptiTrack mocap
(NatNet) and a StretchSense glove (Hand Engine OSC) in, MAVLink setpoints out."""


def _check_config(args: argparse.Namespace) -> int:
    """Validate a config file and print the effective values (defaults filled in)."""
    try:
        config = load_config(args.file)
    except ConfigError as error:
        print(f"teleopd: invalid config:\n{error}", file=sys.stderr)
        return 2
    sys.stdout.write(dump_toml(config, comments=args.comments))
    print(f"# {args.file}: OK", file=sys.stderr)
    return 0


def setup_logging(verbose: bool = False) -> None:
    """One line per event on stderr (journald adds its own timestamps under systemd)."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def _run(args: argparse.Namespace) -> int:
    """Run the daemon in the foreground until SIGTERM/SIGINT."""
    import uvloop

    from teleopd.daemon import run_daemon

    setup_logging(args.verbose)
    try:
        config = load_config(args.config)
    except ConfigError as error:
        print(f"teleopd: invalid config:\n{error}", file=sys.stderr)
        return 2
    try:
        return uvloop.run(run_daemon(config, args.stats_json))
    except (OSError, ValueError) as error:  # a port in use, an unreadable signing key
        logging.getLogger("teleopd").error("cannot run: %s", error)
        return 1


def _sim(args: argparse.Namespace) -> int:
    """Run the simulated world with the daemon."""
    from teleopd.sim import runner

    setup_logging()
    return runner.run(args)


def _campaign(args: argparse.Namespace) -> int:
    """Fly a randomized campaign."""
    from teleopd import campaign

    setup_logging()
    return campaign.run(args)


def _fake(args: argparse.Namespace) -> int:
    """Send fake packets."""
    from teleopd import fake

    setup_logging()
    return fake.run(args)


def _bench(args: argparse.Namespace) -> int:
    """Run one benchmark and print its figures (one JSON line with --json)."""
    runners: dict[str, Callable[[argparse.Namespace], dict[str, float | str]]] = {
        "natnet": _bench_natnet,
        "loop": _bench_loop,
        "mpc": _bench_mpc,
    }
    result = runners[args.what](args)
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        for key, value in result.items():
            print(f"{key:>28}: {value}")
    return 0


def _bench_loop(args: argparse.Namespace) -> dict[str, float | str]:
    """The daemon against the simulated world: latency, jitter, CPU and memory."""
    from teleopd.bench import loop

    setup_logging()
    return loop.run(seconds=args.seconds, mocap_rate_hz=args.mocap_hz)


def _bench_mpc(args: argparse.Namespace) -> dict[str, float | str]:
    """The closed loop on the MuJoCo plant: MPC step time, tracking, against NMPC and PD."""
    from teleopd.bench import mpc

    return dict(mpc.run(quick=args.quick))


def _bench_natnet(args: argparse.Namespace) -> dict[str, float | str]:
    """NatNet FRAMEOFDATA decoding speed, ours against the natnet package on the same bytes."""
    from teleopd.bench import natnet

    return dict(natnet.run())


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand that works today."""
    parser = argparse.ArgumentParser(prog="teleopd", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser(
        "run",
        help="run the daemon in the foreground (what systemd starts)",
        description="Run teleopd: NatNet and Hand Engine in, MAVLink setpoints and telemetry "
        "out, until SIGTERM or SIGINT (then one hold setpoint is sent and it exits 0).",
    )
    run.add_argument("--config", required=True, metavar="FILE", help="TOML config file")
    run.add_argument(
        "--stats-json",
        type=Path,
        metavar="FILE",
        help="on exit, write latency, jitter, missed ticks (and when each was, "
        "missed_deadlines_s on time.monotonic()), CPU and memory as JSON here",
    )
    run.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    run.set_defaults(func=_run)

    check = sub.add_parser(
        "check-config",
        help="validate a config file and print the effective values",
        description="Validate a TOML config; print every key with its effective value. "
        "Exits 2 and names the file, key and bad value on any error.",
    )
    check.add_argument("file", metavar="FILE", help="TOML config, e.g. configs/teleopd.toml")
    check.add_argument(
        "--comments", action="store_true", help="print each key's documentation above it"
    )
    check.set_defaults(func=_check_config)

    bench = sub.add_parser(
        "bench",
        help="run a benchmark",
        description="Benchmarks. natnet: FRAMEOFDATA decode rate (4.1 frame, 3 rigid bodies, "
        "20 labeled markers) and the ratio of the natnet package's time to ours. loop: the "
        "daemon against the simulated world: latency from NatNet arrival to setpoint, control "
        "tick jitter, missed ticks, CPU percent of one core, resident memory. mpc: the closed loop "
        "(estimator + controller + MuJoCo plant, no UDP) on hover, a 1 m step, 90 degree pitch "
        "and an Operation-mode hand trajectory: MPC step time and tracking RMSE, against a CasADi "
        "NMPC reference and the PD baseline.",
    )
    bench.add_argument("what", choices=["natnet", "loop", "mpc"], help="which benchmark")
    bench.add_argument("--quick", action="store_true", help="mpc: a shorter scenario (for CI)")
    bench.add_argument(
        "--seconds", type=float, default=30.0, help="loop: how long to fly (default 30)"
    )
    bench.add_argument(
        "--mocap-hz", type=float, default=240.0, help="loop: Motive frame rate (default 240)"
    )
    bench.add_argument("--json", action="store_true", help="print one JSON line")
    bench.set_defaults(func=_bench)

    from teleopd.sim import runner as sim_command

    sim = sub.add_parser(
        "sim",
        help="run the simulated world with the daemon in the loop",
        description="Play a scenario in a simulated world (fake Motive, fake Hand Engine, and "
        "a MuJoCo plant behind a fake flight controller, all on loopback UDP) with `teleopd "
        "run` in the loop; print progress and a summary (modes, RMSE per mode, docking).",
    )
    sim_command.add_arguments(sim)
    sim.set_defaults(func=_sim)

    from teleopd import campaign as campaign_command

    campaign = sub.add_parser(
        "campaign", help=campaign_command.HELP, description=campaign_command.DESCRIPTION
    )
    campaign_command.add_arguments(campaign)
    campaign.set_defaults(func=_campaign)

    from teleopd import fake as fake_command

    fake = sub.add_parser(
        "fake",
        help="send fake glove (and mocap) packets to a daemon, for checking a real setup",
        description=fake_command.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    fake_command.add_arguments(fake)
    fake.set_defaults(func=_fake)

    from teleopd import display as display_command

    display = sub.add_parser(
        "display", help=display_command.HELP, description=display_command.DESCRIPTION
    )
    display_command.add_arguments(display)
    display.set_defaults(func=display_command.run)

    from teleopd import export as export_command
    from teleopd import plot as plot_command
    from teleopd import replay as replay_command
    from teleopd import view as view_command

    commands = (
        ("replay", replay_command),
        ("plot", plot_command),
        ("export", export_command),
        ("view", view_command),
    )
    for name, command in commands:
        parser_ = sub.add_parser(name, help=command.HELP, description=command.DESCRIPTION)
        command.add_arguments(parser_)
        parser_.set_defaults(func=command.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script."""
    args = build_parser().parse_args(argv)
    code: int = args.func(args)
    return code


if __name__ == "__main__":
    sys.exit(main())
