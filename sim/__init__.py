"""The streaming stereo simulator: builds a scenario from the ``[scenario]``
config section and yields :class:`onlinecal.Sample` frames, deterministic by
seed. It imports onlinecal; onlinecal never imports it.

The public names load on first use (PEP 562), so that the command line's
registrations (:mod:`.cli`) parse arguments without the simulator's imports."""

import sys
import types
from importlib import import_module

#: each lazily loaded public name and the module that defines it (``stream``: below)
_LAZY = {"World": "scenario", "build_world": "scenario", "demo_config": "scenario",
         "simulate": "stream"}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'onlinecal_sim' has no attribute {name!r}")
    value = getattr(import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | {*_LAZY, "stream"})


class _Package(types.ModuleType):
    """The package, whose ``stream`` is the function of its submodule of that
    name, also once the submodule is imported (the import binds the
    submodule on the package under its name; that binding is ignored)."""

    @property
    def stream(self):
        return import_module(".stream", __name__).stream

    @stream.setter
    def stream(self, module) -> None:
        pass


sys.modules[__name__].__class__ = _Package

__all__ = ["World", "build_world", "demo_config", "simulate", "stream"]
