"""Numerical building blocks: rotations, small dense linear algebra for the
compiled kernels, positive-definite factors, the floating-point guard,
numba's kernel cache."""

# first: numba's cache locators, before any kernel of the package is decorated
from . import kernel_cache  # noqa: F401  # isort: skip
