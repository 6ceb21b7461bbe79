"""Metrics: planning (L2, collision, DACR), map AP, uncertainty calibration, tables."""
