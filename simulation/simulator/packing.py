"""Geometry of a packing: packing fraction (exact slab integrals), profiles, surface height.

Units: lengths in R (sphere radius 1), floor at z = 0 so a sphere on the floor
has its centre at z = 1; x and y periodic with side L.
"""

from __future__ import annotations

import numpy as np

__all__ = ["slab_volume", "phi_slab", "phi_profile", "surface_height", "bulk_limits", "phi_bulk"]

#: Bulk slab starts this far above the floor (R): 2 D, past the wall layering.
FLOOR_EXCLUSION_R = 4.0
#: Bulk slab ends this far below the free surface h_s (R): 3 D.
SURFACE_EXCLUSION_R = 6.0


def slab_volume(z: np.ndarray, a: float, b: float) -> np.ndarray:
    """Volume of each unit sphere (centre height ``z``) inside the slab a <= z' <= b.

    Parameters
    ----------
    z : ndarray, R
        Centre heights.
    a, b : float, R
        Slab limits, a < b.

    Returns
    -------
    ndarray, R^3
        pi [ (u - l) - ((u - z)^3 - (l - z)^3) / 3 ] with l = max(a, z - 1),
        u = min(b, z + 1), zero where the sphere misses the slab.
    """
    z = np.asarray(z, dtype=float)
    lo = np.maximum(a, z - 1.0)
    hi = np.minimum(b, z + 1.0)
    vol = np.pi * ((hi - lo) - ((hi - z) ** 3 - (lo - z) ** 3) / 3.0)
    return np.where(hi > lo, vol, 0.0)


def phi_slab(z: np.ndarray, L: float, a: float, b: float) -> float:
    """Packing fraction of the slab [a, b] (R) of a periodic L x L box (exact)."""
    return float(slab_volume(z, a, b).sum() / (L * L * (b - a)))


def surface_height(pos: np.ndarray, L: float, grid: int = 8) -> float:
    """Free-surface height h_s (R): mean over a grid x grid of columns of the highest sphere top.

    Empty columns are ignored.
    """
    ix = np.minimum((pos[:, 0] / L * grid).astype(np.int64), grid - 1)
    iy = np.minimum((pos[:, 1] / L * grid).astype(np.int64), grid - 1)
    top = np.full(grid * grid, -np.inf)
    np.maximum.at(top, ix * grid + iy, pos[:, 2] + 1.0)
    top = top[np.isfinite(top)]
    return float(top.mean()) if top.size else 0.0


def bulk_limits(pos: np.ndarray, L: float,
                floor_exclusion: float = FLOOR_EXCLUSION_R,
                surface_exclusion: float = SURFACE_EXCLUSION_R) -> tuple[float, float]:
    """Bulk slab [a, b] (R): ``floor_exclusion`` above the floor to ``surface_exclusion`` below h_s.

    If the pile is too thin for a bulk slab the whole pile [0, h_s] is returned.
    """
    hs = surface_height(pos, L)
    a, b = floor_exclusion, hs - surface_exclusion
    if b - a < 2.0:
        return 0.0, hs
    return a, b


def phi_bulk(pos: np.ndarray, L: float, **kw) -> float:
    """Bulk packing fraction: :func:`phi_slab` over :func:`bulk_limits`."""
    a, b = bulk_limits(pos, L, **kw)
    return phi_slab(pos[:, 2], L, a, b)


def phi_profile(pos: np.ndarray, L: float, dz: float = 0.5, zmax: float | None = None):
    """Packing fraction profile Phi(z) in slabs of thickness ``dz`` (R).

    Returns
    -------
    centres : ndarray, R
        Slab centres.
    phi : ndarray
        Packing fraction of each slab (exact).
    """
    z = pos[:, 2]
    if zmax is None:
        zmax = float(z.max() + 1.0)
    edges = np.arange(0.0, zmax + dz, dz)
    phi = np.array([phi_slab(z, L, edges[k], edges[k + 1]) for k in range(edges.size - 1)])
    return 0.5 * (edges[1:] + edges[:-1]), phi
