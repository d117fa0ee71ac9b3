"""Refine bead centres in 3D by least squares on the blurred-sphere image model.

Each bead is fitted on its own voxels (a ball of radius R + 4 sigma around its
centre) with its neighbours held at their current estimates; a few Jacobi
sweeps over all beads converge the coupled problem.  Per bead the parameters
are the centre (z, y, x), the radius R and a local intensity model
``a + (b0 + b1 t)`` (dark level, fluid level and its linear change with height,
which absorbs depth attenuation and bleaching).  Uncertainties come from the
Gauss-Newton covariance, ``s^2 (J^T J)^-1`` with ``s^2`` the residual variance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["RefineResult", "refine_stack", "effective_sigmas", "neighbour_lists", "model_image"]


def effective_sigmas(psf_sigma_um, voxel_um) -> tuple[float, float]:
    """Blur widths (sigma_xy, sigma_z) in micrometres of PSF plus voxel integration.

    Integrating over a voxel of side d adds d^2/12 to the variance of the blur.

    Parameters
    ----------
    psf_sigma_um : (float, float)
        (sigma_z, sigma_xy) of the Gaussian PSF, micrometres.
    voxel_um : (float, float, float)
        (dz, dy, dx), micrometres.
    """
    sz, sxy = (float(v) for v in psf_sigma_um)
    dz, dy, dx = (float(v) for v in voxel_um)
    return (math.sqrt(sxy**2 + (dy * dx) / 12.0), math.sqrt(sz**2 + dz**2 / 12.0))


def neighbour_lists(centres, radii, pad):
    """CSR lists of the beads whose blurred images overlap: |c_i - c_j| < R_i + R_j + 2 pad."""
    from scipy.spatial import cKDTree

    n = len(centres)
    if n == 0:
        return np.zeros(1, np.int64), np.zeros(0, np.int64)
    tree = cKDTree(centres)
    rmax = float(np.max(radii)) if n else 0.0
    pairs = tree.query_pairs(2 * rmax + 2 * pad, output_type="ndarray")
    if len(pairs):
        d = np.linalg.norm(centres[pairs[:, 0]] - centres[pairs[:, 1]], axis=1)
        pairs = pairs[d < radii[pairs[:, 0]] + radii[pairs[:, 1]] + 2 * pad]
    both = np.concatenate([pairs, pairs[:, ::-1]]) if len(pairs) else np.zeros((0, 2), np.int64)
    order = np.lexsort((both[:, 1], both[:, 0])) if len(both) else np.zeros(0, np.int64)
    both = both[order]
    counts = np.bincount(both[:, 0], minlength=n) if len(both) else np.zeros(n, np.int64)
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(counts, out=ptr[1:])
    return ptr, np.ascontiguousarray(both[:, 1].astype(np.int64))


@dataclass
class RefineResult:
    """Refined beads of one stack (all lengths in micrometres, image frame).

    Attributes
    ----------
    centres : ndarray (N, 3)
        (z, y, x) centres.
    radii : ndarray (N,)
        Radii R.
    sigma : ndarray (N, 4)
        Standard errors of (z, y, x, R).
    levels : ndarray (N, 5)
        Local dark level a, fluid level b0 and its slopes (bz, by, bx) per R, ADU.
    rms : ndarray (N,)
        Weighted residual RMS of each bead's fit, in units of the noise (about 1 for a good fit).
    nvox : ndarray (N,)
        Voxels used in each fit.
    """

    centres: np.ndarray
    radii: np.ndarray
    sigma: np.ndarray
    levels: np.ndarray
    rms: np.ndarray
    nvox: np.ndarray
    noise: tuple[float, float] = (1.0, 0.0)


def _initial_levels(image, centres, radii, origin, voxel):
    lo = float(np.percentile(image, 1.0))
    hi = float(np.percentile(image, 99.0))
    levels = np.zeros((len(centres), 5))
    levels[:, 0] = lo
    levels[:, 1] = max(hi - lo, 1e-6)
    return levels


def noise_model(image, centres, radii, levels, *, voxel_um, origin_um, psf_sigma_um):
    """Voxel variance v0 + v1 f against the model's fluid fraction f, fitted to the residuals (ADU^2)."""
    P = model_image(image.shape, centres, radii, voxel_um=voxel_um, origin_um=origin_um, psf_sigma_um=psf_sigma_um)
    f = np.clip(1.0 - P, 0.0, 1.0)
    a = float(np.median(levels[:, 0]))
    b = float(np.median(levels[:, 1]))
    res2 = (image - (a + b * f)) ** 2
    # use only voxels where the model is sure (bead interior, open fluid): edges carry model error
    sure = (f < 0.02) | (f > 0.98)
    lo, hi = sure & (f < 0.5), sure & (f >= 0.5)
    if lo.sum() < 50 or hi.sum() < 50:
        v = float(np.median(res2)) + 1e-12
        return v, 0.0
    v0 = float(np.median(res2[lo]) / 0.4549)  # median of chi2(1) = 0.4549
    v1 = max(float(np.median(res2[hi]) / 0.4549) - v0, 0.0)
    return max(v0, 1e-12), v1


def refine_stack(image, centres_um, radii_um, *, voxel_um, origin_um=(0.0, 0.0, 0.0), psf_sigma_um=(0.0, 0.0),
                 n_sweeps: int = 3, n_iter: int = 8, fit_radius: bool = True, levels=None,
                 active=None, noise=None) -> RefineResult:
    """Least-squares refinement of bead centres and radii in one stack.

    Parameters
    ----------
    image : ndarray (Z, Y, X)
        The stack, any real dtype (z index 0 lowest).
    centres_um : array (N, 3)
        Starting (z, y, x) centres in micrometres, image frame.
    radii_um : array (N,)
        Starting radii in micrometres.
    voxel_um : (dz, dy, dx)
        Voxel size in micrometres.
    origin_um : (z, y, x)
        Centre of voxel (0, 0, 0) in micrometres.
    psf_sigma_um : (sigma_z, sigma_xy)
        Gaussian PSF widths in micrometres (voxel integration is added).
    n_sweeps : int
        Jacobi sweeps over the beads (neighbours updated between sweeps).
    n_iter : int
        Gauss-Newton iterations per bead per sweep.
    fit_radius : bool
        Fit each bead's radius (else keep ``radii_um``).
    levels : array (N, 3), optional
        Starting intensity levels (a, b0, b1); estimated from the image if omitted.
    active : array of bool (N,), optional
        Beads to fit; the others are frozen obstacles (warm starts).
    noise : (v0, v1), optional
        Voxel variance model v0 + v1 f in ADU^2 (f the model's fluid fraction);
        estimated from the residuals after the first sweep if omitted.

    Returns
    -------
    RefineResult
    """
    from . import _kernels as K

    img = np.ascontiguousarray(image, dtype=np.float64)
    centres = np.ascontiguousarray(np.asarray(centres_um, np.float64).reshape(-1, 3))
    radii = np.ascontiguousarray(np.asarray(radii_um, np.float64).reshape(-1))
    n = len(centres)
    origin = np.asarray(origin_um, np.float64)
    voxel = np.asarray(voxel_um, np.float64)
    sxy, sz = effective_sigmas(psf_sigma_um, voxel_um)
    pad = 3.5 * max(sxy, sz) + 0.5 * float(max(voxel))
    lv = _initial_levels(img, centres, radii, origin, voxel) if levels is None else np.array(levels, np.float64)
    act = np.ones(n, np.bool_) if active is None else np.ascontiguousarray(active, np.bool_)
    p = np.empty((n, K.NPAR))
    cov = np.zeros((n, K.NPAR, K.NPAR))
    stats = np.zeros((n, 4))
    v0, v1 = (1.0, 0.0) if noise is None else (float(noise[0]), float(noise[1]))
    for sweep in range(max(1, n_sweeps)):
        pall = np.zeros(img.shape, np.float64)
        K.render_model(np.asarray(img.shape, np.int64), origin, voxel, centres, radii, sxy, sz, 5.0 * max(sxy, sz), pall)
        K.fit_beads(img, pall, origin, voxel, centres, radii, lv, act, sxy, sz, pad, n_iter, fit_radius,
                    v0, v1, p, cov, stats)
        centres = np.ascontiguousarray(p[:, :3])
        radii = np.ascontiguousarray(p[:, 3])
        lv = np.ascontiguousarray(p[:, 4:])
        if sweep == 0 and n_sweeps > 1 and noise is None:
            v0, v1 = noise_model(img, centres, radii, lv, voxel_um=voxel_um, origin_um=origin_um,
                                 psf_sigma_um=psf_sigma_um)
    var = np.clip(np.diagonal(cov, axis1=1, axis2=2)[:, :4], 0.0, None)
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.where(stats[:, 1] > 0, stats[:, 0] / np.maximum(stats[:, 1], 1), np.nan))  # in noise sd
    return RefineResult(centres.copy(), radii.copy(), np.sqrt(var), lv.copy(), rms, stats[:, 1].astype(np.int64),
                        (v0, v1))


def model_image(shape, centres_um, radii_um, *, voxel_um, origin_um=(0.0, 0.0, 0.0), psf_sigma_um=(0.0, 0.0)):
    """Dark-fraction image sum_j m_j of the model (1 inside beads, 0 in the fluid)."""
    from . import _kernels as K

    sxy, sz = effective_sigmas(psf_sigma_um, voxel_um)
    out = np.zeros(tuple(int(s) for s in shape), np.float64)
    K.render_model(np.asarray(shape, np.int64), np.asarray(origin_um, np.float64), np.asarray(voxel_um, np.float64),
                   np.ascontiguousarray(np.asarray(centres_um, np.float64).reshape(-1, 3)),
                   np.ascontiguousarray(np.asarray(radii_um, np.float64).reshape(-1)), sxy, sz,
                   6.0 * max(sxy, sz), out)
    return out
