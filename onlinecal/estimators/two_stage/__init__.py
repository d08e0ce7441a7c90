"""Kay's two-stage estimator: eq. (33) for the rotation, eq. (38) for the translation."""
