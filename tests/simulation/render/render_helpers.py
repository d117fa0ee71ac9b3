"""Helpers of the renderer tests: small packings and a fake simulation run directory."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd


def random_packing(n, box_um, r_um=300.0, seed=0, gap_um=1.0, rng_r=0.0):
    """Non-overlapping spheres by random sequential addition: (x, y, z) um (n, 3) and radii."""
    rng = np.random.default_rng(seed)
    pts, rad = [], []
    tries = 0
    while len(pts) < n:
        tries += 1
        assert tries < 200000, "packing too dense for random sequential addition"
        r = r_um * (1.0 + rng_r * rng.uniform(-1, 1))
        p = rng.uniform(r, np.asarray(box_um) - r)
        if pts:
            d = np.linalg.norm(np.asarray(pts) - p, axis=1)
            if np.any(d < np.asarray(rad) + r + gap_um):
                continue
        pts.append(p)
        rad.append(r)
    return np.asarray(pts), np.asarray(rad)


def write_fake_run(path, positions_R, images, taps, L, jumps=None):
    """A run directory with the simulator's contract (positions in R, zarr v3)."""
    import zarr

    path.mkdir(parents=True, exist_ok=True)
    F, N, _ = positions_R.shape
    (path / "run.json").write_text(json.dumps({"n": N, "L": L, "radius": 1.0, "units": "R"}))
    g = zarr.open_group(str(path / "positions.zarr"), mode="w", zarr_format=3)
    g.create_array("positions", data=np.asarray(positions_R, np.float64))
    g.create_array("images", data=np.asarray(images, np.int32))
    g.create_array("taps", data=np.asarray(taps, np.int64))
    if jumps is not None:
        pd.DataFrame(jumps).to_parquet(path / "jumps.parquet")
    return path
