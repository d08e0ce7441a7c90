"""Independent tasks run at once: in this process, on local worker processes
(the standard library's ``ProcessPoolExecutor``, started by ``spawn``) or on
a Ray cluster (``pip install 'onlinecal[ray]'``).

A task is a module-level function and one picklable argument: what runs is
the same function on the same input in each case, so the results are those
of a serial loop, in the order of the inputs. A worker imports onlinecal
afresh and loads the compiled kernels from numba's on-disk cache
(:mod:`onlinecal.numerics.kernel_cache`), written by the first run on the
machine (or shipped in the wheel); it does not compile them again.
"""

from __future__ import annotations

import multiprocessing
import os
import socket
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor

from ..errors import OnlinecalError

__all__ = ["available_cores", "run_tasks"]


def available_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:                   # not on Linux
        return os.cpu_count() or 1


def run_tasks(function: Callable, items: Iterable, workers: int | None = None,
              ray_address: str | None = None) -> list:
    """``[function(x) for x in items]``, run on ``workers`` local processes
    (default: one per core, at most one per item; 1 runs in this process),
    or on Ray when ``ray_address`` is given: ``""`` starts a local cluster of
    ``workers`` CPUs (default all) unless this process already joined one,
    else the address of the cluster to join."""
    items = list(items)
    if ray_address is not None:
        return _on_ray(function, items, workers, ray_address)
    workers = min(workers or available_cores(), len(items))
    if workers <= 1:
        return [function(x) for x in items]
    with ProcessPoolExecutor(max_workers=workers,
                             mp_context=multiprocessing.get_context("spawn")) as pool:
        return list(pool.map(function, items))


def _check_reachable(address: str, timeout: float = 10.0) -> None:
    """Fail at once when nothing listens at a cluster's ``[ray://]host:port``
    (Ray itself retries an unreachable address for minutes)."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not (host and port.isdigit()):
        raise OnlinecalError(f"--ray {address}: expected HOST:PORT, ray://HOST:PORT or auto")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as e:
        raise OnlinecalError(f"--ray {address}: no Ray cluster answers there ({e})") from None


def _apply(function: Callable, item):
    """A Ray task: ``function(item)`` (``function`` may be a ``functools.partial``)."""
    return function(item)


def _on_ray(function: Callable, items: list, workers: int | None, address: str) -> list:
    """:func:`run_tasks` on Ray: one task of one CPU per item."""
    try:
        import ray
    except ImportError:
        raise OnlinecalError("--ray: Ray is not installed (pip install 'onlinecal[ray]')") \
            from None
    if address and address != "auto":          # a named cluster must answer, joined or not
        _check_reachable(address)
    started = not ray.is_initialized()
    if started:
        where = {"address": address} if address else {"num_cpus": workers}
        try:
            ray.init(**where, include_dashboard=False, logging_level="warning")
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise OnlinecalError(f"--ray {address or '(local)'}: cannot start or join the "
                                 f"cluster ({e})") from None
    try:
        task, shipped = ray.remote(_apply), ray.put(function)     # the function sent once
        return ray.get([task.remote(shipped, x) for x in items])
    finally:
        if started:
            ray.shutdown()
