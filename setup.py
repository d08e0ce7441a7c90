"""Package layout; everything else is in pyproject.toml.

The simulator's folder ``sim/`` installs as ``onlinecal_sim`` (a top-level
``sim`` would collide with other projects'), and the demo configs
``demos/*.toml``, which its benchmarks read, install beside it as
``onlinecal_sim.demos``. Every subpackage is found, none listed by hand.
"""

from setuptools import find_packages, setup

SIM = "onlinecal_sim"
packages = find_packages(include=["onlinecal", "onlinecal.*"])
packages += [SIM + name[len("sim"):] for name in find_packages(include=["sim", "sim.*"])]
packages.append(f"{SIM}.demos")

setup(packages=packages,
      package_dir={SIM: "sim", f"{SIM}.demos": "demos"},
      package_data={f"{SIM}.demos": ["*.toml"]})
