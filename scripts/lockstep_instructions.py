"""Count the instructions a lockstep flight takes per second of flight, under valgrind.

Usage: python scripts/lockstep_instructions.py [--seconds SHORT LONG] [--scenario NAME]
       [--checkout DIR ...]

On this project's shared VM a lockstep flight's wall time moves by 10-30 % from one run to the
next with the host, so a speed-up of a few percent cannot be seen in it. Valgrind counts the
instructions executed instead (cachegrind, no cache model), which a lockstep flight repeats
exactly: the same seed gives the same flight, and the hash seed is fixed. The flight is flown
twice, SHORT and LONG seconds long, and the difference divided by LONG - SHORT is the count per
flight second without the start-up (imports, the MuJoCo model, the MPC's matrices; no bytecode
is written, so both flights compile the same modules). The flight log is off, as in a campaign.
Each --checkout (a `git worktree` of another commit, say) is counted the same way, for a
side-by-side ratio; the flights run one per core. Valgrind takes about 5 s per flight second.
Instructions are a proxy for time: C code such as OSQP's solve runs more of them per cycle than
Python's interpreter, so a Python saving shows a little larger in this count than in wall time.
A developer tool, not a test; needs `valgrind` on PATH.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

FLIGHT = """
import sys
from pathlib import Path
from teleopd.config import load_config
from teleopd.scenario import load_scenario
from teleopd.sim import lockstep
from teleopd.sim.runner import DEFAULT_CONFIG, scenario_path
config = load_config(DEFAULT_CONFIG)
config = config.model_copy(
    update={"recording": config.recording.model_copy(update={"enabled": False})}
)
scenario = load_scenario(scenario_path(sys.argv[1]))
lockstep.fly(config, scenario, Path(sys.argv[2]), float(sys.argv[3]))
"""
TOTAL = re.compile(r"I\s+refs:\s+([\d,]+)")


def instructions(checkout: Path, scenario: str, seconds: float) -> int:
    """Valgrind's instruction count of one lockstep flight of the checkout's code."""
    env = dict(
        os.environ, PYTHONHASHSEED="0", PYTHONPATH=str(checkout), PYTHONDONTWRITEBYTECODE="1"
    )
    with tempfile.TemporaryDirectory() as folder:
        command = [
            "valgrind",
            "--tool=cachegrind",
            "--cache-sim=no",
            "--cachegrind-out-file=/dev/null",
            sys.executable,
            "-c",
            FLIGHT,
            scenario,
            folder,
            str(seconds),
        ]
        done = subprocess.run(command, cwd=checkout, env=env, capture_output=True, text=True)
    found = TOTAL.search(done.stderr)
    if done.returncode != 0 or found is None:
        raise SystemExit(f"valgrind on {checkout} failed:\n{done.stderr[-2000:]}")
    return int(found.group(1).replace(",", ""))


def main() -> None:
    """Print millions of instructions per flight second for each checkout."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", nargs=2, type=float, default=(10.0, 30.0))
    parser.add_argument("--scenario", default="paper_experiment")
    parser.add_argument("--checkout", nargs="*", type=Path, default=[Path.cwd()])
    args = parser.parse_args()
    short, long = args.seconds
    if not 0.0 < short < long:
        parser.error("--seconds wants SHORT LONG with 0 < SHORT < LONG")
    checkouts = [checkout.resolve() for checkout in args.checkout]
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        counts = {
            (checkout, seconds): pool.submit(instructions, checkout, args.scenario, seconds)
            for checkout in checkouts
            for seconds in (short, long)
        }
        first: float | None = None
        for checkout in checkouts:
            extra = counts[checkout, long].result() - counts[checkout, short].result()
            per_second = extra / (long - short) / 1e6
            first = per_second if first is None else first
            print(
                f"{checkout}: {per_second:.1f} M instructions per flight second "
                f"({per_second / first:.3f} of the first)",
                flush=True,
            )


if __name__ == "__main__":
    main()
