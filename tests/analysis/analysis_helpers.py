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


def relabel_to_truth(found: pd.DataFrame, truth: pd.DataFrame, gate_um: float):
    """Tracker rows relabelled with the truth particle they match, and the matching truth rows.

    Per tap, optimal one-to-one matching within ``gate_um`` (:func:`tapjump.validation.score.match_tap`);
    each tracker particle takes the truth particle it matches most often, and only the (tap,
    particle) rows where that match holds are kept, in both tables.
    """
    from tapjump.validation.score import match_tap

    pairs = []
    for t, f in found.groupby("tap"):
        tr = truth[truth["tap"] == t]
        i, j = match_tap(f.reset_index(drop=True), tr.reset_index(drop=True), gate_um)
        pairs.append(pd.DataFrame({"tap": t, "found": f["particle"].to_numpy()[i], "true": tr["particle"].to_numpy()[j]}))
    pairs = pd.concat(pairs, ignore_index=True)
    best = pairs.groupby(["found", "true"]).size().reset_index(name="n").sort_values("n", ascending=False)
    best = best.drop_duplicates("found").drop_duplicates("true")
    pairs = pairs.merge(best[["found", "true"]], on=["found", "true"])
    f = found.merge(pairs, left_on=["tap", "particle"], right_on=["tap", "found"])
    f = f.assign(particle=f["true"]).drop(columns=["found", "true"])
    tr = truth.merge(pairs[["tap", "true"]], left_on=["tap", "particle"], right_on=["tap", "true"]).drop(columns="true")
    key = ["tap", "particle"]
    return (f.sort_values(key).reset_index(drop=True), tr.sort_values(key).reset_index(drop=True))
