"""Numerical building blocks: rotations, small dense linear algebra for the
compiled kernels, positive-definite factors, the floating-point guard,
numba's kernel cache."""
