"""A guard in front of LAPACK's SVD and least squares: given NaN or inf,
``dgelsd`` (``numpy.linalg.lstsq``) prints "On entry to DLASCL parameter
number 4 had an illegal value" to the process's standard output, and
``dgesdd`` (``numpy.linalg.svd``) and ``dgelsd`` on inf may never return.
numpy's error state does not help: the overflow that makes the inf can come
from ``einsum`` or BLAS, which do not raise, and LAPACK prints before numpy
checks."""

from __future__ import annotations

import numpy as np

__all__ = ["non_finite", "require_finite"]


def non_finite(what: str) -> FloatingPointError:
    """The error :func:`require_finite` raises, for a guard that tests
    finiteness itself (a compiled kernel's)."""
    return FloatingPointError(f"{what}: non-finite input to a LAPACK solve")


def require_finite(what: str, *arrays) -> None:
    """Raise ``FloatingPointError`` naming ``what`` unless every value of
    ``arrays`` is finite (the calibrator rejects such a frame as
    ``non_finite``, its state untouched)."""
    for a in arrays:
        if not np.all(np.isfinite(a)):
            raise non_finite(what)
