"""Keeps numba's on-disk kernel cache from outliving the code it was built from.

numba keys a cached kernel (``@njit(cache=True)``) on its own source file
only. A kernel that calls kernels of another module carries compiled copies
of them, so after an edit of that other module alone it would keep running
the old arithmetic, silently (an editable install, a developer's checkout).
:func:`drop_stale` removes every cache file older than the newest source
file of the package; ``import onlinecal`` calls it before any kernel runs.
An installed release is rewritten whole on upgrade, so there this only
costs a directory walk (~1 ms).
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["drop_stale"]

_ROOT = Path(__file__).resolve().parent


def drop_stale(root: Path = _ROOT) -> int:
    """Delete the ``*.nbi`` / ``*.nbc`` files under ``root`` older than its
    newest ``*.py``; returns how many. Files it may not delete (a read-only
    installation) are left: numba then checks them itself as before."""
    try:
        newest = max(p.stat().st_mtime for p in root.rglob("*.py"))
    except (OSError, ValueError):
        return 0
    dropped = 0
    for pattern in ("*.nbi", "*.nbc"):
        for c in root.rglob(pattern):
            try:
                if c.stat().st_mtime < newest:
                    c.unlink()
                    dropped += 1
            except OSError:
                pass
    return dropped
