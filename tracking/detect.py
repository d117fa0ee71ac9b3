"""Find dark beads: normalise by the local fluid level, locate the container, seed bead centres.

Stage 1 of the tracker.  The fluid glows and the beads are dark, so after
dividing out the fluid level (which falls with depth and bleaches from tap to
tap) a voxel's normalised value ``f`` is about 1 in the fluid and 0 inside a
bead.  Seeds are the maxima of the Euclidean distance transform (in
micrometres) of the dark mask ``f < 1/2``; a watershed from those maxima gives
each bead its own voxels, and the dark area of each slice gives the bead's
apparent radius r(z) (stage 2, :mod:`tapjump.tracking.height`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage as ndi

from . import _kernels as K
from .geometry import Container, Geometry

__all__ = ["Levels", "fluid_levels", "normalise", "Container", "find_container", "find_floor", "seed_beads",
           "bin_factors", "block_mean", "block_normalised"]


#: pixel types the numba kernels are compiled for: each kernel is compiled once per type it meets, and a
#: first run pays ~20 s per type for the largest, so every other type is converted (exactly: uint8 and bool
#: to uint16; to float32, whose 24-bit mantissa holds any camera's counts and far more than its noise)
_KERNEL_DTYPES = (np.uint16, np.float32)


def kernel_input(a):
    """``a`` as one of the kernels' pixel types, ``_KERNEL_DTYPES`` (a copy only where it converts)."""
    a = np.asarray(a)
    if a.dtype in _KERNEL_DTYPES:
        return a
    return a.astype(np.uint16 if a.dtype in (np.uint8, np.bool_) else np.float32)


@dataclass
class Levels:
    """Per-slice dark and fluid levels of a stack (ADU), lowest slice first."""

    dark: np.ndarray
    fluid: np.ndarray


def fluid_levels(image, *, inside=None, dark_pct: float = 2.0, fluid_pct: float = 98.0, block: int = 1,
                 means=None) -> Levels:
    """Dark (bead) and fluid levels per slice from robust percentiles.

    The fluid level is each slice's high percentile.  The dark level of real
    data rises with the illumination (out-of-focus light reaches the bead
    interiors), so it is modelled as ``dark = alpha + beta * fluid`` and
    fitted over the slices that show both beads and fluid; slices without
    beads (above the packing, below the floor) take the fitted line instead of
    their own, noise-dominated, low percentile.

    Parameters
    ----------
    image : ndarray (Z, Y, X) or (Y, X)
    inside : ndarray of bool (Y, X), optional
        Pixels inside the container (the dark glass outside is left out).
    dark_pct, fluid_pct : float
        Percentiles taken as the dark and fluid levels.
    block : int
        The percentiles are taken on means of ``block`` x ``block`` pixels, so
        that voxel noise does not widen them (at SNR 2 single voxels put the
        2nd and 98th percentiles a whole contrast outside the true levels);
        blocks partly outside ``inside`` are left out.  1 uses single pixels.
    means : ndarray (Z, Y // block, X // block), optional
        Those block means where the caller has them (:func:`tap_blocks`).
    """
    img = image[None] if image.ndim == 2 else image
    b = int(max(1, block))
    if b > 1 and min(img.shape[1:]) >= 4 * b:

        ny, nx = (img.shape[1] // b) * b, (img.shape[2] // b) * b
        if means is None:
            means = np.empty((img.shape[0], ny // b, nx // b), np.float64)
            K.block_mean_norm(kernel_input(img[:, :ny, :nx]), 1, b, b, np.zeros(img.shape[0]),
                              np.ones(img.shape[0]), means)
        elif means.shape != (img.shape[0], ny // b, nx // b):
            raise ValueError(f"fluid_levels: block means of shape {means.shape}, expected "
                             f"{(img.shape[0], ny // b, nx // b)}")
        img = means
        if inside is not None:
            inside = inside[:ny, :nx].reshape(ny // b, b, nx // b, b).all(axis=(1, 3))
            if not inside.any():
                inside = None
    flat = img[:, inside] if inside is not None else img.reshape(img.shape[0], -1)
    dark, fluid = np.percentile(flat, [dark_pct, fluid_pct], axis=1).astype(np.float64)
    contrast = fluid - dark
    good = contrast > 0.5 * contrast.max()
    if good.sum() >= 3 and np.ptp(fluid[good]) > 0.05 * np.median(fluid[good]):
        beta, alpha = np.polyfit(fluid[good], dark[good], 1)
        beta = float(np.clip(beta, 0.0, 0.9))
        alpha = float(np.median(dark[good] - beta * fluid[good]))
        dark = alpha + beta * fluid
    else:
        dark[:] = np.median(dark[good]) if good.any() else np.median(dark)
    return Levels(dark, np.maximum(fluid, dark + 1e-6 * max(1.0, float(np.abs(fluid).max()))))


def tap_blocks(image, geometry: Geometry, *, inside=None):
    """A tap's fluid levels, its normalised block means (:func:`bin_factors`) and its raw level-block means.

    One read of the stack gives both block sizes (:func:`~tapjump.tracking._kernels.slice_block_means`)
    where the coarse blocks are single-slice squares; otherwise the separate passes.

    Returns
    -------
    levels : Levels
        ``fluid_levels(image, inside=inside, block=level_block(...))``.
    coarse : ndarray float32
        ``block_normalised(image, levels, bin_factors(R, voxel_um))`` (R, voxel_um: the geometry's).
    means : ndarray (Z, Y // b, X // b) float64 or None
        Per-slice means of whole b x b pixel blocks, b = ``level_block`` (None
        where the levels are taken on single pixels).
    """

    img = np.asarray(image)
    f = bin_factors(geometry.radius_um, geometry.voxel_um)
    b = level_block(geometry.radius_um, geometry.voxel_um)
    if not (img.ndim == 3 and f[0] == 1 and f[1] == f[2] and b > 1 and min(img.shape[1:]) >= 4 * b):
        lv = fluid_levels(img, inside=inside, block=b)
        return lv, block_normalised(img, lv, f), None
    nz, ny, nx = img.shape
    m1 = np.empty((nz, -(-ny // f[1]), -(-nx // f[2])), np.float64)
    m2 = np.empty((nz, ny // b, nx // b), np.float64)
    K.slice_block_means(kernel_input(img), int(f[1]), int(b), m1, m2)
    lv = fluid_levels(img, inside=inside, block=b, means=m2)
    inv = 1.0 / (lv.fluid - lv.dark)
    coarse = ((m1 - lv.dark[:, None, None]) * inv[:, None, None]).astype(np.float32)
    return lv, coarse, m2


def level_block(radius_um: float, voxel_um) -> int:
    """Pixel block for :func:`fluid_levels`: up to 4, and at most 0.3 R, so blocks fit inside beads."""
    return int(max(1, min(4, int(0.3 * radius_um / float(max(voxel_um[-1], voxel_um[-2]))))))


def normalise(image, levels: Levels) -> np.ndarray:
    """``(I - dark) / (fluid - dark)`` per slice, float32 (fluid ~ 1, beads ~ 0)."""

    img = image[None] if image.ndim == 2 else image
    out = np.empty(img.shape, np.float32)
    K.normalise_slices(kernel_input(img), np.asarray(levels.dark, np.float64),
                       1.0 / np.asarray(levels.fluid - levels.dark, np.float64), out)
    return out[0] if image.ndim == 2 else out


def block_normalised(image, levels: Levels, factors) -> np.ndarray:
    """``block_mean(normalise(image, levels), factors)`` in one pass, without the full-resolution copy."""

    img = image[None] if image.ndim == 2 else image
    f = (1,) * (3 - len(factors)) + tuple(int(v) for v in factors)[-3:]
    out = np.empty(tuple(-(-n // b) for n, b in zip(img.shape, f)), np.float32)
    K.block_mean_norm(kernel_input(img), f[0], f[1], f[2], np.asarray(levels.dark, np.float64),
                      1.0 / np.asarray(levels.fluid - levels.dark, np.float64), out)
    return out[0] if image.ndim == 2 else out


def find_container(image, geometry: Geometry, *, min_outside_fraction: float = 0.01) -> Container | None:
    """Find the container wall: pixels dark in every slice, bounded by a circle.

    The glass outside the container is dark at every height, while every
    column inside it crosses fluid somewhere.  The boundary of the always-dark
    region is fitted with a circle (algebraic least squares).  In a single
    section beads are dark too: only dark regions touching the border that
    survive an opening (a twentieth of the field) and, where the geometry
    gives the bead radius, hold more dark area than two bead sections count as glass.

    Returns
    -------
    Container or None
        None when no wall is in the field of view (the step is then skipped).
    """
    voxel_um, origin_um, radius_um = geometry.voxel_um, geometry.origin_um, geometry.radius_um
    img = image[None] if image.ndim == 2 else image
    # the levels from percentiles of 4 x 4 pixel means (per-voxel percentiles of a 240 x 500 x 500 stack took
    # 0.6 s, of a quarter of its voxels 0.1 s per call)
    lv = fluid_levels(img, block=4 if min(img.shape[1:]) >= 16 else 1)
    f = normalise(img, lv)
    brightest = f.max(axis=0) if img.shape[0] > 1 else f[0]
    brightest = ndi.uniform_filter(brightest, size=5)
    outside = brightest < 0.5
    section = img.shape[0] == 1
    if section:
        # a single section: beads are dark too; only large dark regions touching the border count. The
        # opening only picks the regions: its wide structuring element rounds their outline off the wall
        # (a 6000 um container came out 6501 um), so the outline is the unopened region's
        big = ndi.binary_opening(outside, iterations=max(3, min(outside.shape) // 20))
        lab_b, n_b = ndi.label(big)
        edge_b = np.unique(np.concatenate([lab_b[0], lab_b[-1], lab_b[:, 0], lab_b[:, -1]]))
        edge_b = edge_b[edge_b > 0]
        if radius_um is not None and len(edge_b):
            # glass, not beads cut by the border: more dark area than two bead sections
            area = np.bincount(lab_b.ravel(), minlength=n_b + 1) * float(voxel_um[1] * voxel_um[2])
            edge_b = edge_b[area[edge_b] > 2.0 * math.pi * radius_um**2]
        big = np.isin(lab_b, edge_b)
        if n_b == 0 or big.mean() < min_outside_fraction:
            return None
        lab0, _ = ndi.label(outside)
        outside = np.isin(lab0, np.unique(lab0[big & (lab0 > 0)]))
    lab, n = ndi.label(outside)
    if n == 0:
        return None
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    keep = np.isin(lab, border[border > 0])
    if keep.mean() < min_outside_fraction:
        return None
    edge = keep & ~ndi.binary_erosion(keep)
    edge &= np.pad(np.ones((edge.shape[0] - 2, edge.shape[1] - 2), bool), 1, constant_values=False)  # not the frame
    jj, ii = np.nonzero(edge)
    if len(jj) < 10:
        return None
    y = origin_um[1] + voxel_um[1] * jj
    x = origin_um[2] + voxel_um[2] * ii
    dyx = 0.5 * (voxel_um[1] + voxel_um[2])
    use = np.ones(len(x), bool)
    for _ in range(6 if section else 1):
        A = np.column_stack([2 * x[use], 2 * y[use], np.ones(int(use.sum()))])
        sol, *_ = np.linalg.lstsq(A, x[use] ** 2 + y[use] ** 2, rcond=None)
        xc, yc, c = sol
        r = math.sqrt(max(c + xc**2 + yc**2, 0.0))
        # in a section, beads touching the glass join its dark region: their outlines lie inside the circle
        # and are trimmed (points more than 3 px off the current circle), then the circle is refitted
        nxt = np.abs(np.hypot(x - xc, y - yc) - r) < 3 * dyx
        if nxt.sum() < 10 or np.array_equal(nxt, use):
            break
        use = nxt
    # the edge pixels lie just outside the wall: move half a pixel in
    r -= 0.5 * 0.5 * (voxel_um[1] + voxel_um[2])
    if img.shape[0] > 1:
        return _refine_wall(f, (float(yc), float(xc)), float(r), voxel_um=voxel_um, origin_um=origin_um)
    return Container((float(yc), float(xc)), float(2 * r))


def _refine_wall(norm, axis_yx, r, *, voxel_um, origin_um, width_px: float = 6.0, pct: float = 90.0):
    """Sub-pixel wall: fit a blurred circular step to each column's high percentile near the wall.

    The pixel-edge circle of :func:`find_container` sits a few micrometres out
    (the maximum over z of a noisy column is biased bright), and beads touching
    the wall inherit that error.  Every column crosses fluid in more than
    ``100 - pct`` % of its slices inside the container and never outside, so the
    ``pct`` percentile over z is a bright plateau inside and a dark one outside
    (noise moves both alike); ``lo + (hi - lo) erfc((rho - r) / (sqrt 2 s)) / 2``
    is fitted to it on the pixels within ``width_px`` pixels of the first circle
    (axis, radius, blur width and the two levels free).  The first circle is
    kept if the fit fails or moves it by more than four pixels (the first circle
    of a low-SNR stack sits 2.3 pixels out: 3054 um for a 3000 um container).
    """
    from scipy.optimize import least_squares
    from scipy.special import erfc

    dyx = 0.5 * (voxel_um[1] + voxel_um[2])
    y = origin_um[1] + voxel_um[1] * np.arange(norm.shape[1])
    x = origin_um[2] + voxel_um[2] * np.arange(norm.shape[2])
    rho0 = np.hypot(y[:, None] - axis_yx[0], x[None, :] - axis_yx[1])
    band = np.abs(rho0 - r) < width_px * dyx
    if band.sum() < 20:
        return Container(axis_yx, 2 * r)
    jj, ii = np.nonzero(band)
    prof = np.percentile(norm[:, jj, ii], pct, axis=0).astype(np.float64)
    yy, xx = y[jj], x[ii]

    def resid(p):
        ay, ax, rr, sw, lo, hi = p
        rho = np.hypot(yy - ay, xx - ax)
        return lo + (hi - lo) * 0.5 * erfc((rho - rr) / (math.sqrt(2.0) * abs(sw) + 1e-9)) - prof

    p0 = [axis_yx[0], axis_yx[1], r, dyx, float(np.percentile(prof, 5)), float(np.percentile(prof, 95))]
    try:
        fit = least_squares(resid, p0, x_scale=[dyx, dyx, dyx, dyx, 0.1, 0.1])
    except (ValueError, FloatingPointError):
        return Container(axis_yx, 2 * r)
    ay, ax, rr = fit.x[:3]
    if not (fit.success and np.all(np.isfinite(fit.x)) and abs(rr - r) < 4 * dyx
            and math.hypot(ay - axis_yx[0], ax - axis_yx[1]) < 4 * dyx):
        return Container(axis_yx, 2 * r)
    return Container((float(ay), float(ax)), float(2 * rr))


def find_floor(norm, inside, geometry: Geometry, *, fluid_fraction: float = 0.05) -> float | None:
    """Height (µm) of the container floor: top of the lowest slices that hold no fluid, or None.

    ``inside`` is the container's interior (Y, X) or None; ``geometry`` gives the slices' heights.
    """
    if norm.ndim != 3:
        return None
    sel = (lambda sl: sl[inside]) if inside is not None else (lambda sl: sl.ravel())
    frac = np.array([(sel(sl) > 0.5).mean() for sl in norm])
    k = 0
    while k < len(frac) and frac[k] < fluid_fraction:
        k += 1
    if k == 0 or k == len(frac):
        return None
    return float(geometry.origin_um[0] + geometry.voxel_um[0] * (k - 0.5))


def bin_factors(radius_um: float, voxel_um, px_per_r: float = 8.0) -> tuple[int, ...]:
    """Block sizes per axis that leave about ``px_per_r`` voxels per bead radius (at least 1).

    Seeding and the warm taps' search for unexplained darkness need beads of
    ~8 voxels radius, not the 25 of a finely sampled stack: a 3 x 3 lateral block
    cuts their cost ~9-fold, and stage 2 and the refinement work at full resolution.
    """
    return tuple(int(max(1, math.floor(radius_um / (float(v) * px_per_r)))) for v in voxel_um)


def block_mean(arr, factors):
    """Mean over blocks of ``factors`` voxels; the far faces are padded by edge values (no false darkness)."""
    a = np.asarray(arr)
    f = tuple(int(b) for b in factors)[-a.ndim:]
    if all(b == 1 for b in f):
        return a
    if a.ndim == 3 and a.dtype.kind in "fiu":

        out = np.empty(tuple(-(-n // b) for n, b in zip(a.shape, f)), np.float32)
        K.block_mean_norm(kernel_input(a), f[0], f[1], f[2], np.zeros(a.shape[0]), np.ones(a.shape[0]), out)
        return out
    pad = [(0, (-n) % b) for n, b in zip(a.shape, f)]
    if any(p[1] for p in pad):
        a = np.pad(a, pad, mode="edge")
    shape = []
    for n, b in zip(a.shape, f):
        shape += [n // b, b]
    return a.reshape(shape).mean(axis=tuple(range(1, 2 * a.ndim, 2)), dtype=np.float32)


def distance_transform(mask, sampling) -> np.ndarray:
    """Euclidean distance (in the units of ``sampling``) of every True voxel to the nearest False one.

    The same as :func:`scipy.ndimage.distance_transform_edt` (exact; tested
    against it), from a parallel numba kernel: 0.29 s instead of 1.8 s on a
    240 x 167 x 167 mask (2 cores).  A mask with no False voxel is left to scipy.
    """

    m = np.asarray(mask, bool)
    if m.ndim not in (2, 3) or m.all():
        return ndi.distance_transform_edt(m, sampling=sampling)
    m3 = m[None] if m.ndim == 2 else m
    samp = (1.0,) * (3 - m.ndim) + tuple(float(v) for v in np.broadcast_to(np.asarray(sampling, float), (m.ndim,)))
    out = np.empty(m3.shape, np.float64)
    K.distance_transform(np.ascontiguousarray(m3), samp[0], samp[1], samp[2], out)
    return out[0] if m.ndim == 2 else out


def seed_beads(norm, geometry: Geometry, *, inside=None, min_fraction: float = 0.35, px_per_r: float | None = 8.0):
    """Seed bead centres at the maxima of the distance transform of the dark mask.

    Parameters
    ----------
    norm : ndarray (Z, Y, X) or (Y, X)
        Normalised image (fluid ~ 1, beads ~ 0).
    geometry : Geometry
        Its grid (for sections the z entries are unused) and the nominal bead radius R.
    inside : ndarray of bool (Y, X), optional
        Container interior; dark glass outside is not a bead.
    min_fraction : float
        Smallest distance-transform peak kept, in units of R.
    px_per_r : float or None
        Seed on block means with about this many voxels per radius
        (:func:`bin_factors`; seeds are then good to a block, which stage 2
        and the refinement remove); None seeds at full resolution.

    Returns
    -------
    seeds : ndarray (N, 3) or (N, 2)
        (z, y, x) (or (y, x)) of the distance maxima, micrometres.
    peak : ndarray (N,)
        Distance-transform value at each seed (about the apparent radius), micrometres.
    """
    two_d = norm.ndim == 2
    radius_um = geometry.radius_um
    vox = np.asarray(geometry.voxel_um, float)[-norm.ndim:]
    org = np.asarray(geometry.origin_um, float)[-norm.ndim:]
    if px_per_r is not None:
        f = bin_factors(radius_um, vox, px_per_r)
        if any(b > 1 for b in f):
            fa = np.asarray(f, float)
            if inside is not None:
                fi = f[-2:]
                inside = block_mean(np.asarray(inside, np.float32), fi) > 0.999
            norm = block_mean(norm, f)
            org = org + 0.5 * (fa - 1.0) * vox
            vox = vox * fa
    # threshold a lightly smoothed image (sigma 0.1 R): at low SNR single voxels speckle the dark mask
    # with holes, and the distance transform of a speckled bead never reaches min_fraction R
    smooth = ndi.gaussian_filter(np.asarray(norm, np.float32), sigma=tuple(0.1 * radius_um / vox), truncate=3.0)
    dark = smooth < 0.5
    del smooth
    if inside is not None:
        dark &= inside if two_d else inside[None]
    edt = distance_transform(dark, vox)
    size = np.maximum(3, np.round(0.8 * radius_um / vox).astype(int) | 1)
    maxf = ndi.maximum_filter(edt, size=tuple(size), mode="nearest")
    peaks = (edt == maxf) & (edt > min_fraction * radius_um)
    lab, n = ndi.label(peaks)
    if n == 0:
        return np.zeros((0, norm.ndim)), np.zeros(0)
    # centroid and height of each peak plateau from its own voxels (scipy's labelled statistics sort the
    # whole array: 2 s of a 240 x 500 x 500 first tap)
    where = np.nonzero(peaks)
    ids = lab[where] - 1
    cnt = np.bincount(ids, minlength=n).astype(float)
    com = np.column_stack([np.bincount(ids, weights=w, minlength=n) / cnt for w in where])
    val = np.full(n, -np.inf)
    np.maximum.at(val, ids, edt[where])
    pos_um = com * vox + org
    # one seed per bead: maxima closer than 0.8 R are plateaus of the same bead; keep the highest
    from scipy.spatial import cKDTree

    order = np.argsort(-val, kind="stable")
    tree = cKDTree(pos_um)
    taken = np.zeros(n, bool)
    kept = []
    for k in order:
        if taken[k]:
            continue
        kept.append(k)
        taken[tree.query_ball_point(pos_um[k], 0.8 * radius_um)] = True
    kept = np.array(sorted(kept))
    return pos_um[kept], val[kept]
