"""Refine bead centres in 3D by least squares on the blurred-sphere image model.

Each bead is fitted on its own voxels (a ball of radius R + 4 sigma around its
centre) with its neighbours held at their current estimates; a few sweeps over
all beads converge the coupled problem (Gauss-Seidel by colour classes of the
neighbour graph: beads of one colour are fitted in parallel against the latest
fits of the others).  Per bead the parameters
are the centre (z, y, x), the radius R and a local intensity model
``a + (b0 + b1 t)`` (dark level, fluid level and its linear change with height,
which absorbs depth attenuation and bleaching).  Uncertainties come from the
Gauss-Newton covariance, ``s^2 (J^T J)^-1`` with ``s^2`` the residual variance.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from . import _kernels as K
from .detect import kernel_input, block_mean
from .geometry import Geometry

__all__ = ["RefineResult", "refine_stack", "effective_sigmas", "neighbour_lists", "colour_classes", "model_image", "image_noise",
           "wall_darkness", "FitGrid", "fit_grid"]


@dataclass
class FitGrid:
    """The image the refinement fits, with its grid and voxel noise: the stack itself or its block means.

    Attributes
    ----------
    image : ndarray (Z, Y, X)
        Voxels (or block means) fitted.
    geometry : Geometry
        Their grid (element size and the centre of element (0, 0, 0)) with the
        image's bead radius, PSF and container.
    noise : (float, float)
        Variance model ``v0 + v1 (I - a)`` of one element, ADU^2.
    factors : tuple of 3 int
        Voxels per element along (z, y, x); (1, 1, 1) is the stack itself.
    """

    image: np.ndarray
    geometry: Geometry
    noise: tuple
    factors: tuple = (1, 1, 1)


def fit_grid(image, geometry: Geometry, *, noise, factors=(1, 1, 1), slice_means=None) -> FitGrid:
    """The stack as block means of ``factors`` voxels, with the grid and the noise that go with them.

    A fit on block means keeps every photon (the variance of a mean of ``n``
    voxels is the voxel variance over ``n``) and costs ``n`` times fewer voxel
    evaluations; the block integration widens the blur the model sees by
    ``d^2 / 12`` per axis (:func:`effective_sigmas` of the block size), which
    the model takes in as it does a voxel's.  On the ``realistic`` scene
    (2, 4, 4) blocks give centre errors 1.2x those of a fit on every voxel at
    1/29 of its time, where fitting every 4th row and column (``stride`` 4)
    gives 3.5x (docs/tracking.md).  Only whole blocks are
    kept (a partial block at a far face would not sit at its nominal centre).

    Parameters
    ----------
    image : ndarray (Z, Y, X)
    geometry : Geometry
        Geometry of ``image``.
    noise : (float, float)
        Voxel variance model (v0, v1), ADU^2.
    factors : sequence of 3 int
        Block size (z, y, x) in voxels; clipped to the image's extent.
    slice_means : ndarray (Z, Y // fy, X // fy), optional
        Per-slice means of whole fy x fy pixel blocks (fy = factors[1] =
        factors[2]) where the caller has them (:func:`tapjump.tracking.detect.tap_blocks`):
        the blocks are then their means over ``factors[0]`` slices.

    Returns
    -------
    FitGrid
    """

    img = np.asarray(image)
    f = np.array([max(1, min(int(b), int(n))) for b, n in zip(factors, img.shape)], int)
    if np.all(f == 1):
        return FitGrid(img, geometry, (float(noise[0]), float(noise[1])))
    shp = (np.asarray(img.shape) // f) * f
    if (slice_means is not None and f[1] == f[2]
            and slice_means.shape == (img.shape[0], img.shape[1] // f[1], img.shape[2] // f[2])):
        m = slice_means[:shp[0]]
        img = m.reshape(shp[0] // f[0], f[0], *m.shape[1:]).mean(axis=1, dtype=np.float64).astype(np.float32)
    else:
        img = block_mean(img[:shp[0], :shp[1], :shp[2]], tuple(f))
    n = float(np.prod(f))
    return FitGrid(img, geometry.binned(f), (float(noise[0]) / n, float(noise[1]) / n), tuple(int(b) for b in f))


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


def colour_classes(nb_ptr, nb_idx, active) -> list:
    """Greedy colouring of the active beads' neighbour graph: masks of beads that share no neighbour edge.

    Beads are coloured in index order with the smallest colour none of their
    neighbours has, so the classes (and every sweep built on them) are
    deterministic.
    """

    n = len(active)
    colour = np.empty(n, np.int64)
    K.greedy_colours(np.ascontiguousarray(nb_ptr, np.int64), np.ascontiguousarray(nb_idx, np.int64),
                     np.ascontiguousarray(active, np.bool_), colour)
    return [colour == c for c in range(int(colour.max()) + 1)] if n and colour.max() >= 0 else []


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
    sweeps : int
        Jacobi sweeps done.
    noise : (float, float)
        The voxel noise model (v0, v1) used for the weights, ADU^2.
    contrast_z : ndarray (N,)
        Fluid level above the bead's dark level, b0, over its standard error:
        a bead is a significant dark object (a blob of noise fits b0 ~ 0).
    """

    centres: np.ndarray
    radii: np.ndarray
    sigma: np.ndarray
    levels: np.ndarray
    rms: np.ndarray
    nvox: np.ndarray
    sweeps: int = 0
    noise: tuple[float, float] = (1.0, 0.0)
    contrast_z: np.ndarray | None = None


def _initial_levels(image, centres, radii, origin, voxel):
    # starting levels only (each bead fits its own): percentiles of ~1M evenly spaced voxels
    flat = np.asarray(image).reshape(-1)
    lo, hi = (float(v) for v in np.percentile(flat[::max(1, flat.size // (1 << 20))], [1.0, 99.0]))
    levels = np.zeros((len(centres), 5))
    levels[:, 0] = lo
    levels[:, 1] = max(hi - lo, 1e-6)
    return levels


def image_noise(image, dark=None, *, max_slabs: int = 4) -> tuple[float, float]:
    """Voxel noise variance ``v0 + v1 (I - a)`` (ADU^2) measured on the image itself.

    ``a`` is the bead interiors' level where the image has them (the lowest
    bin of flat voxels), which is the dark level the fits find; else ``dark``.

    The residual of each voxel against the mean of its 2 (sections: 4) or 6
    face neighbours, in locally flat regions (bead interiors and open fluid,
    where the blurred image has no curvature), has variance 7/6 (5/4) of the
    voxel noise; a robust (MAD) variance is taken in bins of intensity and a
    line fitted through them.

    Parameters
    ----------
    image : ndarray (Z, Y, X) or (Y, X)
    dark : ndarray (Z,) or float, optional
        Dark level per slice (ADU); default the 1st percentile of the image.
    max_slabs : int
        Large stacks are sampled: at most this many slabs of 7 slices, evenly
        spaced in z (the noise does not depend on where it is measured), and
        no more than ~2M voxels in all.
    """
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[None]
    nz = img.shape[0]
    if dark is None:
        dark = np.full(nz, np.percentile(img, 1.0))
    dark = np.broadcast_to(np.asarray(dark, float), (nz,))
    sample = img[:: max(1, nz // 16)]
    contrast = float(np.percentile(sample, 99) - np.percentile(sample, 1)) or 1.0
    # ~2M voxels measure the variance line to a fraction of a percent: fewer slabs of large slices
    n_slabs = int(np.clip(math.ceil(2e6 / (7 * img[0].size)), 1, max_slabs))
    if nz > 7 * n_slabs:
        starts = np.linspace(0, nz - 7, n_slabs).round().astype(int)
        parts = [_noise_samples(img[a:a + 7].astype(np.float64), dark[a:a + 7], contrast) for a in starts]
        lv = np.concatenate([p[0] for p in parts])
        rs = np.concatenate([p[1] for p in parts])
        v0, v1 = _fit_noise(lv, rs, parts[0][2])
    else:
        lv, rs, factor = _noise_samples(img.astype(np.float64), dark, contrast)
        v0, v1 = _fit_noise(lv, rs, factor)
    # a noiseless (model) image still needs finite weights: a floor far below any real noise
    return max(v0, (1e-6 * contrast) ** 2), v1


def _noise_samples(img, dark, contrast):
    """Signal level above dark and Laplacian residual of the flat voxels of a (sub)stack."""
    nz = img.shape[0]
    core = img[:, 1:-1, 1:-1] if nz < 3 else img[1:-1, 1:-1, 1:-1]
    if nz < 3:
        nb = (img[:, :-2, 1:-1] + img[:, 2:, 1:-1] + img[:, 1:-1, :-2] + img[:, 1:-1, 2:]) / 4.0
        factor, dk = 1.25, dark[:, None, None]
    else:
        nb = (img[:-2, 1:-1, 1:-1] + img[2:, 1:-1, 1:-1] + img[1:-1, :-2, 1:-1] + img[1:-1, 2:, 1:-1]
              + img[1:-1, 1:-1, :-2] + img[1:-1, 1:-1, 2:]) / 6.0
        factor, dk = 7.0 / 6.0, dark[1:-1, None, None]
    res = core - nb
    # flat: the smoothed image barely changes there (no bead edge); judged against the image's contrast,
    # not against the noise, so that noisy fluid and quiet bead interiors are both kept
    from scipy.ndimage import gaussian_filter

    sm = gaussian_filter(img, 1.5)
    # the level of a voxel is read from the smoothed image, not from the neighbour mean: binning on the
    # neighbour mean conditions on half of the residual and removed its 1/6 share of the variance (v1 came
    # out 15-20 % low on a known Poisson-Gaussian image)
    level = (sm[:, 1:-1, 1:-1] if nz < 3 else sm[1:-1, 1:-1, 1:-1]) - dk
    grad = np.sqrt(sum(g**2 for g in (np.gradient(sm, axis=(1, 2)) if nz < 3 else np.gradient(sm))))
    flat_all = grad < 0.03 * contrast
    flat = flat_all[:, 1:-1, 1:-1] if nz < 3 else flat_all[1:-1, 1:-1, 1:-1]
    if flat.sum() < 200:  # no flat region: fall back on every voxel
        flat = np.ones_like(flat)
    return level[flat], res[flat], factor


def _fit_noise(lv, rs, factor):
    # bins equally spaced in level (a packing's flat voxels are two clusters, bead interiors and fluid:
    # percentile bins put one bin across the whole gap between them)
    edges = np.unique(np.linspace(*np.percentile(lv, [0.5, 99.5]), 13))
    xs, ys, ns = [], [], []
    for lo_, hi_ in zip(edges[:-1], edges[1:]):
        sel = (lv >= lo_) & (lv <= hi_)
        if sel.sum() > 50:
            mad = np.median(np.abs(rs[sel] - np.median(rs[sel])))
            xs.append(float(np.median(lv[sel])))
            ys.append(float((1.4826 * mad) ** 2 / factor))
            ns.append(float(sel.sum()))
    if len(xs) < 2 or max(xs) - min(xs) <= 1e-9 * max(1.0, abs(max(xs))) or max(ys) <= 0:
        # one level (a blank or clipped image) or no measurable noise: no slope to fit
        return max(float(np.median(ys)) if ys else 1.0, 1e-12), 0.0
    # each bin's variance estimate has a standard error ~ itself / sqrt(its voxels)
    w = np.sqrt(ns) / np.maximum(np.array(ys), 1e-6 * max(ys))
    with warnings.catch_warnings():
        warnings.simplefilter("error", np.exceptions.RankWarning)
        try:
            v1, v0 = np.polyfit(xs, ys, 1, w=w)
        except np.exceptions.RankWarning:
            v1, v0 = 0.0, float(np.median(ys))
    if v1 < 0:
        v1, v0 = 0.0, float(np.median(ys))
    span = max(xs) - min(xs)
    if span > 0 and xs[0] < 0.1 * span:
        # the lowest bin is the bead interiors, at the dark level the fits will find; a dark reference a few
        # ADU below it (a low percentile of a noisy image) would otherwise shift v0 by v1 times that offset
        v0 = v0 + v1 * xs[0]
    return max(float(v0), 1e-6 * max(ys)), float(v1)


def refine_stack(image, centres_um, radii_um, geometry: Geometry, *, n_sweeps: int = 3, n_iter: int = 8,
                 fit_radius: bool = True, levels=None, active=None, noise=None, roi_pad_um: float | None = None, free=None,
                 inner_exclusion: float = 0.0, stride: int = 1, tol: float = 1.0, max_sweeps: int | None = None,
                 settle_sigma: float = 0.0, max_radius_um: float | None = None,
                 gauss_seidel: bool = True) -> RefineResult:
    """Least-squares refinement of bead centres and radii in one stack.

    Parameters
    ----------
    image : ndarray (Z, Y, X)
        The stack, any real dtype (z index 0 lowest).
    centres_um : array (N, 3)
        Starting (z, y, x) centres in micrometres, image frame.
    radii_um : array (N,)
        Starting radii in micrometres.
    geometry : Geometry
        The image's grid, its PSF widths (the voxel integration is added) and
        its container (the dark glass outside the wall is part of the model,
        so beads touching the wall are not pulled towards it).
    n_sweeps : int
        Jacobi sweeps over the beads (neighbours updated between sweeps).
    max_sweeps : int, optional
        With ``settle_sigma`` > 0: after ``n_sweeps`` full sweeps, keep sweeping
        (up to ``max_sweeps`` in all) the beads whose centre moved by more than
        ``settle_sigma`` standard errors in the last sweep, and their neighbours.
    settle_sigma : float
        See ``max_sweeps``; 0 does exactly ``n_sweeps`` sweeps.
    n_iter : int
        Gauss-Newton iterations per bead per sweep.
    fit_radius : bool
        Fit each bead's radius (else keep ``radii_um``).
    levels : array (N, 5), optional
        Starting intensity levels (a, b0, bz, by, bx), e.g. ``RefineResult.levels``
        of an earlier call; estimated from the image's percentiles if omitted.
    active : array of bool (N,), optional
        Beads to fit; the others are frozen obstacles (warm starts).
    noise : (v0, v1), optional
        Voxel variance model v0 + v1 (I - a) in ADU^2 (I - a the modelled signal
        above the dark level); measured on the image (:func:`image_noise`) if omitted.
    roi_pad_um : float or (float, float), optional
        Each bead is fitted on the voxels of the spheroid of semi-axes R +
        pad_z (along z) and R + pad_xy (along y and x) around its centre, with
        ``roi_pad_um`` = (pad_z, pad_xy) or one pad for all axes; default 3.5
        of the wider blur width plus half a voxel on every axis.  (A spheroid
        padded by each axis' own blur fits 23 % fewer voxels but tripled the
        z error on face-cut beads of the ``realistic`` bench scene, 0.00047
        -> 0.0013 D: the fluid voxels beside a bead pin its level gradients.)
    free : sequence of 9 bool, optional
        Which of (z, y, x, R, a, b0, bz, by, bx) are fitted; overrides ``fit_radius``.
    inner_exclusion : float
        Leave out the voxels inside this fraction of each bead's apparent radius, the bead's own and its
        neighbours' (single sections: the lower-layer cue brightens those discs and is not in the model).
    stride : int
        Fit on every ``stride``-th row and column of the image only (about
        ``stride**2`` times fewer voxels; the errors and the reported
        uncertainties grow by about ``stride``).  1 uses every voxel.
    tol : float
        A bead's Gauss-Newton iterations stop once a step's Newton decrement
        (the step's squared length in units of its covariance) falls below
        ``tol``: the step is then about ``sqrt(tol)`` standard errors or less.
        0 iterates to ``n_iter`` or a 1e-3-voxel step.
    gauss_seidel : bool
        Sweep colour by colour (beads of one colour share no neighbour), each
        colour fitted against the latest fits of the others (default); False
        fits all beads against the previous sweep's (Jacobi).  Either way the
        result does not depend on the number of threads.
    max_radius_um : float, optional
        Radii are kept below this (a seed that is no bead -- a cut sliver, a
        jumped bead's old place -- can otherwise grow its radius, and with it
        its fit region, tenfold within a few sweeps; it is then rejected as
        implausible all the same).

    Returns
    -------
    RefineResult
    """

    img = np.ascontiguousarray(image)
    if img.dtype.kind not in "uif":
        raise ValueError(f"refine_stack needs a real-valued image, not {img.dtype}")
    img = kernel_input(img)   # uint16 or float32: the pixel types fit_beads is compiled for
    # fresh C-ordered, writeable float64 copies: one kernel signature whatever the caller passed (a read-only
    # or Fortran-ordered array would make numba compile fit_beads again, ~10 s each)
    centres = np.array(np.asarray(centres_um, np.float64).reshape(-1, 3), order="C")
    radii = np.array(np.asarray(radii_um, np.float64).reshape(-1), order="C")
    n = len(centres)
    origin = np.asarray(geometry.origin_um, np.float64)
    voxel = np.asarray(geometry.voxel_um, np.float64)
    sxy, sz = effective_sigmas(geometry.psf_sigma_um, geometry.voxel_um)
    wall = geometry.wall
    if roi_pad_um is None:
        pad_z = pad_xy = 3.5 * max(sxy, sz) + 0.5 * float(max(voxel))
    else:
        pad_z, pad_xy = (float(v) for v in np.broadcast_to(np.asarray(roi_pad_um, float), (2,)))
    pad = max(pad_z, pad_xy)
    r_cap = -1.0 if max_radius_um is None else float(max_radius_um)
    lv = (_initial_levels(img, centres, radii, origin, voxel) if levels is None
          else np.array(levels, np.float64, order="C"))
    act = np.ones(n, np.bool_) if active is None else np.ascontiguousarray(active, np.bool_)
    p = np.empty((n, K.NPAR))
    p[:, :3], p[:, 3], p[:, 4:] = centres, radii, lv   # beads never fitted keep their input
    cov = np.zeros((n, K.NPAR, K.NPAR))
    stats = np.zeros((n, 4))
    v0, v1 = image_noise(img) if noise is None else (float(noise[0]), float(noise[1]))
    if free is None:
        free = np.ones(K.NPAR, np.bool_)
        free[3] = bool(fit_radius)
    free = np.ascontiguousarray(free, np.bool_)
    if int(stride) < 1:
        raise ValueError(f"stride must be a positive integer, not {stride}")
    wall_dark = (np.zeros((0, 0)) if wall is None else
                 np.ascontiguousarray(wall_darkness(img.shape[1:], origin[1:], voxel[1:], wall, sxy), np.float64))
    blur_reach = 5.0 * max(sxy, sz)
    # a neighbour enters bead k's model when its blurred image can reach k's fit region, with room for k to move
    # half a radius during its iterations (farther and the fit is not a refinement any more)
    rmax = float(radii.max()) if n else 0.0
    slack = 0.5 * rmax
    n_min = max(1, int(n_sweeps))
    n_max = max(n_min, int(max_sweeps)) if (max_sweeps is not None and settle_sigma > 0) else n_min
    cur = act.copy()
    done = 0
    while True:
        nb_ptr, nb_idx = neighbour_lists(centres, radii, 0.5 * (1.25 * pad + blur_reach + slack))
        before = centres.copy()  # (with one bead the slices of p below are views of p)
        colours = colour_classes(nb_ptr, nb_idx, cur) if gauss_seidel else [cur]
        order = np.zeros(n, np.int64)
        for c, act_c in enumerate(colours):
            order[act_c] = c
        for act_c in colours:
            # beads of one colour share no neighbour: fitted together (in parallel), each sees the latest fits
            # of the colours before it (Gauss-Seidel by colour: the result does not depend on the thread count)
            K.fit_beads(img, wall_dark, origin, voxel, centres, radii, lv, act_c, nb_ptr, nb_idx, sxy, sz, pad_z,
                        pad_xy, n_iter, free, float(inner_exclusion), v0, v1, int(stride), float(tol), r_cap, p, cov,
                        stats)
            centres = np.ascontiguousarray(p[:, :3])
            radii = np.ascontiguousarray(p[:, 3])
            lv = np.ascontiguousarray(p[:, 4:])
        done += 1
        if done >= n_max:
            break
        if done >= n_min:
            # sweeps contract slowly where neighbours moved far (a flowing surface layer, Jacobi: 3.7 um of error
            # after one sweep, 0.45 after four, 0.21 after six): a bead is fitted again when a neighbour that was
            # fitted after it in this sweep (a later colour; in a Jacobi sweep any neighbour) moved by more than
            # settle_sigma of its standard error -- its own fit saw that neighbour where it was before --
            sig = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2)[:, :3], 0.0, None))
            moved = cur & (np.abs(centres - before) > settle_sigma * np.maximum(sig, 1e-12)).any(axis=1)
            if not moved.any():
                break
            # ... and a moved bead whose own Gauss-Newton iterations ran out (it has not converged yet)
            nxt = moved & (stats[:, 3] >= n_iter)
            for j in np.flatnonzero(moved):
                nb = nb_idx[nb_ptr[j]:nb_ptr[j + 1]]
                nxt[nb[order[nb] <= order[j]] if gauss_seidel else nb] = True
            cur = nxt & act
            if not cur.any():
                break
    var = np.clip(np.diagonal(cov, axis1=1, axis2=2)[:, :4], 0.0, None)
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.where(stats[:, 1] > 0, stats[:, 0] / np.maximum(stats[:, 1], 1), np.nan))  # in noise sd
    with np.errstate(divide="ignore", invalid="ignore"):
        contrast = lv[:, 1] / np.sqrt(np.clip(cov[:, 5, 5], 0.0, None))
    return RefineResult(centres.copy(), radii.copy(), np.sqrt(var), lv.copy(), rms, stats[:, 1].astype(np.int64), done,
                        (v0, v1), contrast)


def wall_darkness(shape_yx, origin_yx, voxel_yx, wall, sigma_xy_um) -> np.ndarray:
    """Dark fraction (Y, X) of the glass outside a cylinder wall blurred by the lateral PSF."""
    from scipy.special import erfc

    (ay, ax), diameter = wall
    y = origin_yx[0] + voxel_yx[0] * np.arange(shape_yx[0])
    x = origin_yx[1] + voxel_yx[1] * np.arange(shape_yx[1])
    rho = np.hypot(y[:, None] - ay, x[None, :] - ax)
    return 0.5 * erfc((0.5 * diameter - rho) / (np.sqrt(2.0) * max(sigma_xy_um, 1e-9)))


def model_image(shape, centres_um, radii_um, geometry: Geometry):
    """Dark-fraction image sum_j m_j of the model (1 inside beads, 0 in the fluid), plus the wall's glass.

    ``geometry`` gives the grid, the PSF widths and the container wall (None: no glass).
    """
    voxel_um, origin_um, wall = geometry.voxel_um, geometry.origin_um, geometry.wall

    sxy, sz = effective_sigmas(geometry.psf_sigma_um, voxel_um)
    out = np.zeros(tuple(int(s) for s in shape), np.float64)
    if wall is not None:
        out += wall_darkness(out.shape[1:], origin_um[1:], voxel_um[1:], wall, sxy)[None]
    K.render_model(np.asarray(shape, np.int64), np.asarray(origin_um, np.float64), np.asarray(voxel_um, np.float64),
                   np.ascontiguousarray(np.asarray(centres_um, np.float64).reshape(-1, 3)),
                   np.ascontiguousarray(np.asarray(radii_um, np.float64).reshape(-1)), sxy, sz,
                   6.0 * max(sxy, sz), out)
    return out
