"""The full-information estimator: one EKF on the image points (default)."""
