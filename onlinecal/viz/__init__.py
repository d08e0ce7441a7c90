"""Rerun recordings of a calibration."""
