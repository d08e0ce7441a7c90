"""Compile the kernels a first ``onlinecal calibrate`` of either estimator
uses, into the cache beside the package's sources::

    python -m onlinecal_sim.precompile

The wheel build runs it (``setup.py``), so that an installed package starts
warm: its first ``calibrate`` loads the kernels instead of compiling them.
The cache is valid for the numba and the processor it was made with
(:mod:`onlinecal.numerics.kernel_cache`); anywhere else the kernels compile
on first use as without it.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import tempfile
from pathlib import Path

import onlinecal as oc
from onlinecal.cli import register_calibrate

from .cli import write_simulated_log

__all__ = ["precompile"]


def precompile(samples: int = 60) -> None:
    """Calibrate a short simulated log with each estimator (output discarded)."""
    parser = argparse.ArgumentParser()
    register_calibrate(parser.add_subparsers())
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_simulated_log(oc.Config().scenario, tmp / "log", samples)
        for estimator in ("full", "two_stage"):
            cfg = tmp / f"{estimator}.toml"
            cfg.write_text(f'[filter]\nestimator = "{estimator}"\n')
            args = parser.parse_args(["calibrate", str(tmp / "log"), "--config", str(cfg),
                                      "--out", str(tmp / f"{estimator}.json")])
            with contextlib.redirect_stdout(io.StringIO()):
                args.func(args)


if __name__ == "__main__":
    precompile()
    print(f"onlinecal: kernels compiled into {oc.numerics.kernel_cache.cache_dir()}",
          file=sys.stderr)
