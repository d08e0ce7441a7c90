"""Many logs at once against a shell loop of ``onlinecal calibrate``
(docs/performance.md, "Many logs")::

    python -m benchmarks.fleet [--logs 8] [--samples 200] [--workers 2] [--ray]

Simulates ``--logs`` paper-arm logs (seeds 1..N), then times, each as one
fresh command: the loop (one ``onlinecal calibrate LOG --out`` process per
log, one after the other), ``calibrate LOG ... --out-dir`` in one process
(``--workers 1``), on ``--workers`` local processes, and with ``--ray`` on a
local Ray cluster of as many CPUs (its start included). Prints the wall
times, their ratio to the loop, the load average, and checks that every
result.json is the loop's, byte for byte.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import onlinecal as oc
from onlinecal_sim.cli import write_simulated_log


def _onlinecal() -> list[str]:
    script = Path(sys.executable).with_name("onlinecal")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "onlinecal.cli"]


def _timed(commands) -> float:
    start = time.perf_counter()
    for argv in commands:
        subprocess.run(argv, check=False, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=8)
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--ray", action="store_true", help="also on a local Ray cluster")
    args = ap.parse_args(argv)
    cli = _onlinecal()
    root = Path(tempfile.mkdtemp(prefix="onlinecal-fleet-"))
    logs = [root / "logs" / f"arm{k}" for k in range(1, args.logs + 1)]
    for k, log in enumerate(logs, start=1):
        write_simulated_log(oc.Config().scenario, log, samples=args.samples, seed=k)
    names = [str(log) for log in logs]
    runs = {"loop of onlinecal calibrate": [[*cli, "calibrate", str(log), "--out",
                                             str(root / "loop" / f"{log.name}.json")]
                                            for log in logs],
            "--out-dir, --workers 1": [[*cli, "calibrate", *names, "--out-dir",
                                        str(root / "one"), "--workers", "1"]],
            f"--out-dir, --workers {args.workers}": [[*cli, "calibrate", *names, "--out-dir",
                                                      str(root / "workers"), "--workers",
                                                      str(args.workers)]]}
    if args.ray:
        runs[f"--out-dir, --ray (local, {args.workers} CPUs)"] = [
            [*cli, "calibrate", *names, "--out-dir", str(root / "ray"), "--workers",
             str(args.workers), "--ray"]]
    (root / "loop").mkdir()
    print(f"{args.logs} logs x {args.samples} frames (paper arm); load average before "
          f"{os.getloadavg()[0]:.1f}, {os.cpu_count()} cores")
    loop = None
    for label, commands in runs.items():
        seconds = _timed(commands)
        loop = loop or seconds
        print(f"{label:<34} {seconds:7.1f} s  {seconds / loop:5.2f}x the loop  "
              f"(load {os.getloadavg()[0]:.1f})")
    for folder in ("one", "workers", "ray")[:len(runs) - 1]:
        same = all((root / folder / log.name / "result.json").read_bytes()
                   == (root / "loop" / f"{log.name}.json").read_bytes() for log in logs)
        print(f"{folder}: every result.json the loop's byte for byte: {same}")
    print(f"files in {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
