"""The estimators and what they share: EKF kernels, gating, frame checks, the
rank test, the batch maximum-likelihood fit, the divergence watch."""
