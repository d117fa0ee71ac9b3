"""Numba tap simulator of the compaction model and a synthetic confocal renderer."""
