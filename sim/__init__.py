"""The streaming stereo simulator: builds a scenario from the ``[scenario]``
config section and yields :class:`onlinecal.Sample` frames, deterministic by
seed. It imports onlinecal; onlinecal never imports it."""

from .scenario import World, build_world, demo_config
from .stream import simulate, stream

__all__ = ["World", "build_world", "demo_config", "simulate", "stream"]
