"""The demo configs (``*.toml``: every key with its default) and scripts;
installed as ``onlinecal_sim.demos``, where the benchmarks read the configs."""
