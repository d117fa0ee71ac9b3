"""A loose random packing of non-overlapping beads (D = 600 µm) for the neighbour tests."""

from __future__ import annotations

import numpy as np

D = 600.0


def packing(n, seed=0, box_um=(6000.0, 6000.0, 3600.0)):
    """Random sequential addition of ``n`` spheres of diameter D in a box; (n, 3) µm."""
    rng = np.random.default_rng(seed)
    pts = []
    while len(pts) < n:
        p = rng.uniform(0.5 * D, np.asarray(box_um) - 0.5 * D)
        if pts and np.min(np.linalg.norm(np.asarray(pts) - p, axis=1)) < D + 1.0:
            continue
        pts.append(p)
    return np.asarray(pts)
