"""The estimators and what they share: EKF kernels, gating, frame checks, the
rank test, the batch maximum-likelihood fit, the divergence watch."""

# first: numba's cache locators, before any kernel of the package is decorated
from ..numerics import kernel_cache  # noqa: F401  # isort: skip
