"""The estimators behind :class:`onlinecal.Calibrator`."""
