"""Stage 2: bead height from apparent radius.

A horizontal section at height z through a sphere of radius R centred at z0
has radius r with ``r^2 = R^2 - (z - z0)^2``.  Over the slices a bead spans,
``r^2 + z^2 = (R^2 - z0^2) + 2 z0 z`` is *linear* in the unknowns
(c = R^2 - z0^2, z0), so ordinary least squares gives z0 and R with no
ill-conditioning at the equator.  The axial blur of the microscope (Gaussian,
width s_z) turns the section areas into ``pi (R^2 - s_z^2 - (z - z0)^2)``,
which only shifts c; it is added back to R.

In a single section (one slice per tap) the same relation gives
``|h| = sqrt(R^2 - r^2)`` with the sign left open; :func:`section_heights`
resolves it with the appearance cue of the paper (beads of the lower layer
show a bright centre, beads of the upper layer are black).
"""

from __future__ import annotations

import math

import numpy as np

from . import _kernels as K
from .geometry import Geometry
from .refine import neighbour_lists

__all__ = ["fit_height", "stack_heights"]


def fit_height(z_um, r2_um2, *, weights=None):
    """Least-squares centre height z0 and radius R from r(z)^2 over slices.

    Parameters
    ----------
    z_um : array (n,)
        Slice heights, micrometres.
    r2_um2 : array (n,)
        Squared apparent radii, µm^2.
    weights : array (n,), optional
        Least-squares weights.

    Returns
    -------
    z0 : float
        Centre height, micrometres (NaN if fewer than 2 slices).
    R : float
        Radius, micrometres (NaN if the fit has no real solution).

    Examples
    --------
    >>> z = np.array([-100.0, 0.0, 120.0]) + 40.0
    >>> z0, R = fit_height(z, 300.0**2 - (z - 40.0) ** 2)
    >>> round(z0, 6), round(R, 6)
    (40.0, 300.0)
    """
    z = np.asarray(z_um, float)
    r2 = np.asarray(r2_um2, float)
    if len(z) < 2 or np.ptp(z) == 0:
        return math.nan, math.nan
    w = np.ones_like(z) if weights is None else np.asarray(weights, float)
    A = np.column_stack([np.ones_like(z), 2.0 * z]) * np.sqrt(w)[:, None]
    sol, *_ = np.linalg.lstsq(A, (r2 + z * z) * np.sqrt(w), rcond=None)
    c, z0 = sol
    R2 = c + z0 * z0
    return float(z0), (math.sqrt(R2) if R2 > 0 else math.nan)


def _face_side(z_seed, z_slices, dz) -> int:
    """+1 for a seed within a slice of the top slice, -1 of the bottom one (seeds on block means of 2 slices
    sit half a slice in), else 0: a cap whose centre lies beyond that face."""
    if z_seed >= z_slices[-1] - dz:
        return 1
    if z_seed <= z_slices[0] + dz:
        return -1
    return 0


def stack_heights(norm, seeds_um, geometry: Geometry, *, sigma_z_um: float, pad_um: float, step: int = 1):
    """Stage 2 for every seed: (z0, y, x, R) from the slice areas r(z) of a normalised stack.

    ``geometry`` gives the stack's grid and the nominal bead radius; ``sigma_z_um``
    is the axial blur (PSF and voxel) added back to the fitted radius; ``pad_um``
    how far around a bead its neighbours are looked for.

    Slices whose dark area is at most 30 % of the bead's largest section, or
    0.8 R or farther from the seed's height, are left out (caps are
    dominated by blur and neighbours).  A fitted height more than 0.5 R from
    the seed is not taken: the seed's own estimate stays, except for a seed in
    (or next to) the top or bottom slice (a bead whose centre lies beyond that face: its
    distance maximum is on the face), which is placed where the nominal radius
    puts the centre, beyond the face by the median of sqrt(R^2 - r^2) over its
    slices (at most R from the seed).

    ``step`` > 1 measures the slice areas on every step-th row and column only.

    Returns
    -------
    centres : ndarray (N, 3)
        (z0, y, x), micrometres; rows of beads seen in fewer than 2 slices keep
        their seed.
    radii : ndarray (N,)
        Radii, micrometres (the nominal radius where the fit failed).
    n_slices : ndarray (N,) of int
        Slices that entered each fit.
    """

    voxel_um, origin_um, radius_um = geometry.voxel_um, geometry.origin_um, geometry.radius_um
    seeds = np.ascontiguousarray(np.asarray(seeds_um, float).reshape(-1, 3))
    n, nz = len(seeds), norm.shape[0]
    radii = np.full(n, float(radius_um))
    ptr, idx = neighbour_lists(seeds, radii, pad_um)
    area = np.zeros((n, nz))
    cy = np.zeros((n, nz))
    cx = np.zeros((n, nz))
    K.slice_areas(np.ascontiguousarray(norm, np.float32), np.asarray(origin_um, float), np.asarray(voxel_um, float),
                  seeds, radii, ptr, idx, float(pad_um), int(step), area, cy, cx)
    z = origin_um[0] + voxel_um[0] * np.arange(nz)
    centres = seeds.copy()
    out_r = radii.copy()
    used = np.zeros(n, np.int64)
    for k in range(n):
        a = area[k]
        ok = (a > 0.3 * a.max()) & (np.abs(z - seeds[k, 0]) < 0.8 * radius_um) if a.max() > 0 else np.zeros(nz, bool)
        if ok.sum() < 2:
            continue
        z0, R = fit_height(z[ok], a[ok] / math.pi)
        if not math.isfinite(z0) or abs(z0 - seeds[k, 0]) > 0.5 * radius_um:
            side = _face_side(seeds[k, 0], z, voxel_um[0])
            if side == 0:
                continue
            # a cap: the seed (the distance maximum) lies on the top or bottom face and the centre beyond it;
            # with the nominal radius each slice puts the centre sqrt(R^2 - r^2) past its own height
            h = np.sqrt(np.clip(radius_um**2 - a[ok] / math.pi, 0.0, None))
            z0, R = float(np.median(z[ok] + side * h)), math.nan
            if abs(z0 - seeds[k, 0]) > radius_um:
                continue
        wts = a[ok]
        centres[k] = (z0, np.average(cy[k, ok], weights=wts), np.average(cx[k, ok], weights=wts))
        if math.isfinite(R):
            out_r[k] = math.sqrt(R * R + sigma_z_um**2)
        used[k] = int(ok.sum())
    return centres, out_r, used
