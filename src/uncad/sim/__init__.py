"""Perception simulation: what a sensor would see (BEV raster + degradations)."""
