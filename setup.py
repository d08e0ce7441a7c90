"""Package layout and the kernel precompile; everything else is in pyproject.toml.

The simulator's folder ``sim/`` installs as ``onlinecal_sim`` (a top-level
``sim`` would collide with other projects'), and the demo configs
``demos/*.toml``, which its benchmarks read, install beside it as
``onlinecal_sim.demos``. Every subpackage is found, none listed by hand.

A wheel carries the estimators' compiled kernels: after copying the
sources, the build runs ``onlinecal_sim.precompile`` on them, which fills
their ``__pycache__`` folders (numba's on-disk cache, valid for the build's
numba and processor). An editable install, or ``ONLINECAL_PRECOMPILE=0``,
skips it; the kernels then compile on first use.
"""

import os
import subprocess
import sys

from setuptools import find_packages, setup
from setuptools.command.build_py import build_py

SIM = "onlinecal_sim"
packages = find_packages(include=["onlinecal", "onlinecal.*"])
packages += [SIM + name[len("sim"):] for name in find_packages(include=["sim", "sim.*"])]
packages.append(f"{SIM}.demos")


class BuildWithKernels(build_py):
    """``build_py``, then the kernels compiled into the build (module doc)."""

    def run(self):
        super().run()
        if getattr(self, "editable_mode", False) or os.environ.get("ONLINECAL_PRECOMPILE") == "0":
            return
        lib = os.path.abspath(self.build_lib)
        env = dict(os.environ, PYTHONPATH=lib + os.pathsep + os.environ.get("PYTHONPATH", ""))
        print("onlinecal: compiling the estimators' kernels into the build (a few minutes)",
              file=sys.stderr, flush=True)
        done = subprocess.run([sys.executable, "-m", f"{SIM}.precompile"], env=env, cwd=lib)
        if done.returncode != 0:
            print("onlinecal: precompile failed; the kernels will compile on first use",
                  file=sys.stderr)


setup(packages=packages,
      package_dir={SIM: "sim", f"{SIM}.demos": "demos"},
      package_data={f"{SIM}.demos": ["*.toml"]},
      cmdclass={"build_py": BuildWithKernels})
