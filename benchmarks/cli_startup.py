"""How long the command line takes to answer ``--help``, against a bare
``import numpy, scipy.linalg`` in the same Python (docs/performance.md)::

    python -m benchmarks.cli_startup [--repeats 5]

Each command runs as a fresh process ``--repeats`` times, interleaved with
the baseline so that a change of the machine's load hits both; the median
wall time of each and its ratio to the baseline's median are printed.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

BASELINE = [sys.executable, "-c", "import numpy, scipy.linalg"]


def _command_line() -> list[str]:
    """The installed ``onlinecal`` script beside this Python, else ``-m``."""
    script = Path(sys.executable).with_name("onlinecal")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "onlinecal.cli"]


def wall_time(argv) -> float:
    start = time.perf_counter()
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    cli = _command_line()
    commands = {"import numpy, scipy.linalg": BASELINE,
                "onlinecal --help": [*cli, "--help"],
                "onlinecal calibrate --help": [*cli, "calibrate", "--help"]}
    times = {name: [] for name in commands}
    for _ in range(args.repeats):
        for name, command in commands.items():
            times[name].append(wall_time(command))
    base = statistics.median(times["import numpy, scipy.linalg"])
    for name, t in times.items():
        m = statistics.median(t)
        print(f"{name:<28} median {m:.3f} s over {len(t)} runs, {m / base:.2f}x the baseline")
    return 0


if __name__ == "__main__":
    sys.exit(main())
