"""Helpers of the analysis tests: synthetic position tables with known statistics."""

from __future__ import annotations

import numpy as np
import pandas as pd

D = 600.0


def table(xyz: np.ndarray, taps=None, particles=None) -> pd.DataFrame:
    """Positions table from an array (T, N, 3) of (x, y, z) µm; NaN rows are dropped."""
    T, N, _ = xyz.shape
    taps = np.arange(T) if taps is None else np.asarray(taps)
    particles = np.arange(N) if particles is None else np.asarray(particles)
    df = pd.DataFrame({"tap": np.repeat(taps, N).astype(np.int64), "particle": np.tile(particles, T).astype(np.int64),
                       "x_um": xyz[..., 0].ravel(), "y_um": xyz[..., 1].ravel(), "z_um": xyz[..., 2].ravel()})
    return df.dropna().reset_index(drop=True)


def random_walk(n=2000, taps=30, sigma_um=2.0, seed=0, box_um=6000.0):
    """Independent Gaussian random walks, steps of ``sigma_um`` per axis per tap, from uniform starts."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(0, box_um, (1, n, 3))
    steps = rng.normal(0, sigma_um, (taps, n, 3))
    steps[0] = 0
    return start + steps.cumsum(axis=0)


def lattice(kind="fcc", n=6, spacing_um=D):
    """Cubic or FCC lattice points (M, 3) µm: ``n`` cells a side, cubic spacing ``spacing_um``."""
    g = np.arange(n) * spacing_um
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    base = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    if kind == "sc":
        return base
    h = 0.5 * spacing_um
    return np.concatenate([base, base + [h, h, 0], base + [h, 0, h], base + [0, h, h]])
