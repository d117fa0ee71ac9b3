"""The image model: exact voxel coverage of the beads, shading, PSF and detector, one image at a time.

The model follows peri's (Bierbaum et al., PRX 7, 041007, 2017)::

    M = H * (I (1 - (1 - C) P)) + B

``P`` is the exact fraction of each voxel covered by the beads (and by the
dark glass outside the container), ``I`` the illumination (Beer-Lambert
attenuation with height, bleaching from image to image, a slow lateral
modulation), ``C`` the bead level (0: black beads), ``H`` a separable
anisotropic Gaussian PSF and ``B`` a uniform background.  The detector turns
``photons * M`` into Poisson photo-electrons, adds Gaussian read noise, applies
gain and offset, rounds, and saturates.

Where the time goes (numba kernels in :mod:`tapjump.simulation.render._kernels`):
the geometry visits only each bead's bounding box, sets voxels wholly inside
a bead without any integral and integrates only the voxels its surface
crosses (see :func:`render_coverage` for the error bound); shading and the
x-y blur run on each slice while it is in cache, the z blur and the detector
on each (Z, X) plane.  Noise comes from counter-based splitmix64 streams, one
per image row, so a seed gives the same bytes whatever the thread count.
Shot noise is exact Poisson (tabulated inversion every 1/16 photon plus a
Poisson remainder; PTRS rejection above the tables), read noise a ziggurat
normal.
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np

from tapjump.errors import ParameterError

from . import _kernels as K
from .params import _DTYPES, RenderParams, gaussian_kernel
from .window import Window, window_centre_yx

__all__ = ["render_image", "render_coverage", "sphere_box_fraction"]

#: log(k!) for k < 4096, for the Poisson sampler.
_LOGFACT = np.concatenate([[0.0], np.cumsum(np.log(np.arange(1, 4096, dtype=np.float64)))])
_GUIDE = 128


def _poisson_tables(lam_max: float):
    """Poisson CDF tables for means up to ``lam_max`` (see ``poisson_split``): (cdf, off, length, guide, scale).

    The means are tabulated every 1/scale photons, scale <= 16 chosen so the
    tables stay under ~2 MB; larger means use the PTRS sampler.
    """
    lam_max = max(float(lam_max), 1.0)
    for scale in (16, 8, 4, 2, 1):
        est = scale * lam_max * (0.5 * lam_max + 6.0 * math.sqrt(lam_max) + 13.0)
        if est <= 2 ** 18:
            break
    n = int(min(scale * lam_max + 1, 512 if scale == 1 else 1e9))
    return _poisson_tables_cached(n, scale)


@functools.lru_cache(maxsize=1)
def _ziggurat():
    return K.ziggurat_tables()


@functools.lru_cache(maxsize=8)
def _poisson_tables_cached(m_max: int, scale: int):
    from scipy.special import gammaln

    cdfs, off, length = [], np.zeros(m_max, np.int64), np.zeros(m_max, np.int64)
    guide = np.zeros(m_max * _GUIDE, np.int32)
    pos = 0
    for m in range(m_max):
        mu = m / scale
        kmax = int(math.ceil(mu + 12.0 * math.sqrt(mu))) + 12
        k = np.arange(kmax + 1, dtype=np.float64)
        logp = -mu + k * math.log(mu) - gammaln(k + 1) if m > 0 else np.where(k == 0, 0.0, -np.inf)
        c = np.cumsum(np.exp(logp))
        c[-1] = max(c[-1], 1.0)
        cdfs.append(c)
        off[m], length[m] = pos, len(c)
        guide[m * _GUIDE:(m + 1) * _GUIDE] = np.searchsorted(c, np.arange(_GUIDE) / _GUIDE, side="left")
        pos += len(c)
    return np.concatenate(cdfs), off, length, guide, float(scale)


def _disc_rect_area_np(a0, a1, b0, b1, r):
    """Vectorised numpy twin of :func:`tapjump.simulation.render._kernels.disc_rect_area`."""
    a0, a1, b0, b1, r = np.broadcast_arrays(*(np.asarray(v, float) for v in (a0, a1, b0, b1, r)))

    def corner(x, y):
        s = np.sign(x) * np.sign(y)
        x = np.minimum(np.abs(x), r)
        y = np.minimum(np.abs(y), r)
        r2 = r * r
        inside = x * x + y * y <= r2
        t = np.sqrt(np.maximum(r2 - y * y, 0.0))
        w = np.sqrt(np.maximum(r2 - x * x, 0.0))
        ang = np.arctan2(x * y - w * t, w * y + x * t)
        return s * np.where(inside, x * y, 0.5 * (t * y + x * w + r2 * ang))

    out = corner(a1, b1) - corner(a0, b1) - corner(a1, b0) + corner(a0, b0)
    return np.where(r > 0, out, 0.0)


def sphere_box_fraction(centres_zyx, radii, lo_zyx, hi_zyx, nodes: int = 48) -> np.ndarray:
    """Fraction of each sphere's volume inside an axis-aligned box.

    Parameters
    ----------
    centres_zyx : array (N, 3)
        Centres (z, y, x), micrometres.
    radii : array (N,)
        Radii, micrometres.
    lo_zyx, hi_zyx : sequence of 3 float
        Box corners, micrometres.
    nodes : int
        Gauss-Legendre nodes along z (the cross-section is exact in x, y).

    Returns
    -------
    numpy.ndarray (N,)
        Fraction in [0, 1]; exactly 1 for spheres wholly inside, 0 outside.
    """
    c = np.asarray(centres_zyx, float).reshape(-1, 3)
    r = np.asarray(radii, float).reshape(-1)
    lo = np.asarray(lo_zyx, float)
    hi = np.asarray(hi_zyx, float)
    inside = np.all((c - r[:, None] >= lo) & (c + r[:, None] <= hi), axis=1)
    out = np.where(inside, 1.0, 0.0)
    todo = ~inside & np.all((c + r[:, None] > lo) & (c - r[:, None] < hi), axis=1)
    if todo.any():
        cc, rr = c[todo], r[todo]
        za = np.maximum(lo[0], cc[:, 0] - rr)
        zb = np.minimum(hi[0], cc[:, 0] + rr)
        x, w = np.polynomial.legendre.leggauss(nodes)
        zq = 0.5 * (za + zb)[:, None] + 0.5 * (zb - za)[:, None] * x[None, :]
        rq = np.sqrt(np.maximum(rr[:, None] ** 2 - (zq - cc[:, :1]) ** 2, 0.0))
        area = _disc_rect_area_np((lo[2] - cc[:, 2])[:, None], (hi[2] - cc[:, 2])[:, None],
                                  (lo[1] - cc[:, 1])[:, None], (hi[1] - cc[:, 1])[:, None], rq)
        vol = 0.5 * (zb - za) * (area * w[None, :]).sum(axis=1)
        out[todo] = np.clip(vol / (4.0 / 3.0 * math.pi * rr ** 3), 0.0, 1.0)
    return out


def _check_beads(centres, radii, params: RenderParams, where: str, ids=None) -> None:
    if centres.size and not (np.isfinite(centres).all() and np.isfinite(radii).all()):
        bad = np.nonzero(~(np.isfinite(centres).all(axis=1) & np.isfinite(radii)))[0]
        raise ParameterError(f"{where}: {bad.size} bead(s) have NaN or infinite positions or radii "
                             f"(first at row {int(bad[0])}); drop or fix them before rendering")
    if radii.size and (radii <= 0).any():
        raise ParameterError(f"{where}: bead radii must be > 0 um; fix the r_um column")
    if len(centres) < 2:
        return
    from scipy.spatial import cKDTree

    tol = params.overlap_tolerance_D * params.diameter_um
    tree = cKDTree(centres)
    pairs = tree.query_pairs(2.0 * float(radii.max()) - tol, output_type="ndarray")
    if len(pairs):
        d = np.linalg.norm(centres[pairs[:, 0]] - centres[pairs[:, 1]], axis=1)
        ov = radii[pairs[:, 0]] + radii[pairs[:, 1]] - d
        worst = int(np.argmax(ov))
        if ov[worst] > tol:
            a, b = pairs[worst]
            if ids is not None:
                a, b = ids[a], ids[b]
            raise ParameterError(
                f"{where}: beads {int(a)} and {int(b)} overlap by {ov[worst] / params.diameter_um:.4f} D, more "
                f"than overlap_tolerance_D = {params.overlap_tolerance_D}; fix the packing or raise the tolerance")


def _slab_lists(centres, radii, nz, oz, dz):
    """CSR list of the beads touching each slice."""
    k_lo = np.ceil((centres[:, 0] - radii - oz) / dz - 0.5).astype(np.int64)
    k_hi = np.floor((centres[:, 0] + radii - oz) / dz + 0.5).astype(np.int64)
    k_lo = np.clip(k_lo, 0, nz)
    k_hi = np.clip(k_hi, -1, nz - 1)
    cnt = np.maximum(k_hi - k_lo + 1, 0)
    beads = np.repeat(np.arange(len(radii), dtype=np.int64), cnt)
    ks = np.repeat(k_lo, cnt) + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    order = np.argsort(ks, kind="stable")
    start = np.searchsorted(ks[order], np.arange(nz + 1)).astype(np.int64)
    return start, beads[order]


def _gl(n):
    x, w = np.polynomial.legendre.leggauss(n)
    return x.astype(np.float64), w.astype(np.float64)


def render_coverage(centres_zyx, radii_um, shape, origin_um, voxel_um, *, quadrature: int = 4,
                    cue_level: float = 0.0, cue_radius_fraction: float = 0.6) -> np.ndarray:
    """Exact fraction of each voxel covered by spheres (the platonic field P).

    Parameters
    ----------
    centres_zyx : array (N, 3)
        Sphere centres (z, y, x), micrometres, image frame.
    radii_um : array (N,)
        Radii, micrometres.
    shape : tuple of 3 int
        (Z, Y, X).
    origin_um, voxel_um : tuple of 3 float
        Centre of voxel (0, 0, 0) and voxel size (dz, dy, dx), micrometres.
    quadrature : int
        Gauss-Legendre nodes along z per slab.
    cue_level, cue_radius_fraction : float
        Lower-layer cue (see :class:`RenderParams`); 0 switches it off.

    Returns
    -------
    numpy.ndarray float32 (Z, Y, X)
        Coverage in [0, 1].

    Notes
    -----
    Error bound.  The area of a disc inside a rectangle is closed-form, so
    each horizontal cross-section is exact to rounding.  Along z, the area of
    a pixel's cross-section A(z) is smooth except where the circle touches an
    edge of the pixel or passes one of its corners; the slab (clipped to the
    sphere) is split at those heights and each piece is integrated with a
    ``quadrature``-node Gauss-Legendre rule, along z on the flanks of a
    sphere and along x or y near its poles (the axis most parallel to the
    surface, which needs the fewest pieces).  Largest per-voxel error in the
    covered fraction, against 10 nodes, 25 spheres at random sub-voxel
    offsets (R = 300 um, pixel 12 um x 12 um):

    ======  ===========  ===========  ===========  ===========
    q       dz = 1 um    dz = 12 um   dz = 24 um   dz = 48 um
    ======  ===========  ===========  ===========  ===========
    2       7.1e-4       6.3e-5       4.4e-4       2.0e-3
    3       1.0e-4       5.6e-6       3.0e-5       4.4e-5
    4       2.9e-5       1.1e-6       5.4e-6       1.1e-5
    ======  ===========  ===========  ===========  ===========

    Summed over a slice or a whole sphere the errors cancel: the dark volume
    matches the analytic slab volume to ~1e-7 relative (float32 storage
    limits the image itself to ~1e-7; tests/simulation/render asserts 1e-3 and 1e-5).  Presets: ideal 4,
    section 3, realistic and lowsnr 2 (4.4e-4 of a voxel is under 0.1 ADU
    there, far below the shot noise of ~20 ADU).
    """
    centres = np.ascontiguousarray(np.asarray(centres_zyx, np.float64).reshape(-1, 3))
    radii = np.ascontiguousarray(np.asarray(radii_um, np.float64).reshape(-1))
    P = np.zeros(tuple(int(s) for s in shape), np.float32)
    start, beads = _slab_lists(centres, radii, P.shape[0], float(origin_um[0]), float(voxel_um[0]))
    x, w = _gl(quadrature)
    K.bead_coverage(P, centres, radii, start, beads, np.asarray(origin_um, np.float64),
                    np.asarray(voxel_um, np.float64), x, w, float(cue_level), float(cue_radius_fraction))
    return P


def _stream_key(seed: int, tap: int) -> np.uint64:
    """splitmix64 key of the noise stream of one image."""
    def mix(z):
        z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9 & 0xFFFFFFFFFFFFFFFF
        z = (z ^ (z >> 27)) * 0x94D049BB133111EB & 0xFFFFFFFFFFFFFFFF
        return z ^ (z >> 31)

    return np.uint64(mix((mix(int(seed) & 0xFFFFFFFFFFFFFFFF) + 0x9E3779B97F4A7C15 * (int(tap) + 1))
                         & 0xFFFFFFFFFFFFFFFF))


def render_image(centres_zyx, radii_um, params: RenderParams, window: Window, *, image_index: int = 0,
                 tap: int = 0, container_axis_yx_um=None, check: bool = True,
                 timings: dict | None = None, _fused: bool = True) -> np.ndarray:
    """Render one stack (Z, Y, X) or, with ``params.section_z_um``, one section (Y, X).

    Parameters
    ----------
    centres_zyx : array (N, 3)
        Bead centres (z, y, x), micrometres, image frame.  Beads must already be
        filtered for the container (see :func:`render_sequence`).
    radii_um : array (N,)
        Bead radii, micrometres.
    params : RenderParams
        Image model and detector.
    window : Window
        Imaged volume; with the voxel size it fixes shape and origin.
    image_index : int
        Number of exposures before this one (bleaching).
    tap : int
        Tap number (selects the noise stream).
    container_axis_yx_um : tuple of 2 float, optional
        Container axis when ``params.container_diameter_um`` is set and
        ``params.container_axis_yx_um`` is None; default the window centre.
    check : bool
        Refuse NaN positions and overlapping beads (done once per tap by
        :func:`render_sequence`).
    timings : dict, optional
        Filled with the seconds spent in each stage (prepare; geometry with
        shading and the x-y blur; z blur with the detector).

    Returns
    -------
    numpy.ndarray of ``params.dtype``
        (Z, Y, X) for stacks, (Y, X) for sections; values in ADU.
    """
    clock = time.perf_counter
    t0 = clock()
    centres = np.ascontiguousarray(np.asarray(centres_zyx, np.float64).reshape(-1, 3))
    radii = np.ascontiguousarray(np.asarray(radii_um, np.float64).reshape(-1))
    if len(radii) != len(centres):
        raise ParameterError(f"{len(centres)} centres but {len(radii)} radii; give one radius per bead")
    if check:
        _check_beads(centres, radii, params, f"tap {tap}")
    shape_out, origin_out, spacing = _image_grid(params, window)
    sxy, sz = params.psf_sigmas_um
    kx = gaussian_kernel(sxy / spacing[2], params.psf_truncate)
    ky = gaussian_kernel(sxy / spacing[1], params.psf_truncate)
    kz = gaussian_kernel(sz / spacing[0], params.psf_truncate) if shape_out[0] > 1 else np.ones(1, np.float32)
    # render a margin of the PSF's support around the field of view and crop it after the blur, so that border
    # voxels see the beads just outside the field, as a microscope does (sections: the sub-stack is that margin)
    mz = 0 if params.section_z_um is not None else len(kz) // 2
    my, mx = len(ky) // 2, len(kx) // 2
    shape = (shape_out[0] + 2 * mz, shape_out[1] + 2 * my, shape_out[2] + 2 * mx)
    origin = (origin_out[0] - mz * spacing[0], origin_out[1] - my * spacing[1], origin_out[2] - mx * spacing[2])
    nz, ny, nx = shape
    # keep the beads that touch the rendered grid
    lo = np.array(origin) - 0.5 * np.array(spacing)
    hi = lo + np.array(shape) * np.array(spacing)
    keep = np.all((centres + radii[:, None] > lo) & (centres - radii[:, None] < hi), axis=1)
    centres, radii = centres[keep], radii[keep]
    G = np.zeros((ny, nx), np.float32)
    if params.container_diameter_um is not None:
        axis = params.container_axis_yx_um or container_axis_yx_um or window_centre_yx(window)
        K.wall_coverage(G, np.array(origin[1:], np.float64), np.array(spacing[1:], np.float64),
                        np.array(axis, np.float64), 0.5 * params.container_diameter_um)
    zc = origin[0] + spacing[0] * np.arange(nz)
    illum_z = np.full(nz, (1.0 - params.bleach_per_image) ** image_index)
    if params.attenuation_length_um is not None:
        illum_z *= np.exp(-(zc - params.floor_z_um) / params.attenuation_length_um)
    illum_z = illum_z.astype(np.float32)
    per = 2 * math.pi / params.lateral_period_um
    lat_y = np.cos(per * (origin[1] + spacing[1] * np.arange(ny)) + params.lateral_phase[0]).astype(np.float32)
    lat_x = np.cos(per * (origin[2] + spacing[2] * np.arange(nx)) + params.lateral_phase[1]).astype(np.float32)
    amp, level = np.float32(params.lateral_amplitude), np.float32(params.bead_level)
    k_lo = nz // 2 if params.section_z_um is not None else mz
    out = np.empty((1 if params.section_z_um is not None else shape_out[0], shape_out[1], shape_out[2]),
                   _DTYPES[params.dtype])
    # brightest possible signal (blur kernels are normalised): sizes the Poisson tables
    m_max = float(illum_z.max()) * (1.0 + params.lateral_amplitude) * max(1.0, params.bead_level)
    tables = _poisson_tables(params.photons * (m_max + params.background) if params.noise else 1.0)
    det = (_stream_key(params.seed, tap), float(params.photons), float(params.background), float(params.gain),
           float(params.read_noise_e), float(params.offset_adu), params.vmax, bool(params.noise),
           params.dtype != "float32", _LOGFACT, *tables, _GUIDE, *_ziggurat())
    start, beads = _slab_lists(centres, radii, nz, float(origin[0]), float(spacing[0]))
    gx, gw = _gl(params.quadrature)
    P = np.zeros(shape, np.float32)
    t1 = clock()
    if _fused:
        K.coverage_shade_blur_xy(P, G, centres, radii, start, beads, np.asarray(origin, np.float64),
                                 np.asarray(spacing, np.float64), gx, gw, float(params.cue_level),
                                 float(params.cue_radius_fraction), illum_z, lat_y, lat_x, amp, level, kx, ky)
        t2 = clock()
        K.blur_z_detect(P, out, k_lo, my, mx, kz, *det)
    else:  # the same model stage by stage (kept as the reference of the fused kernels)
        K.bead_coverage(P, centres, radii, start, beads, np.asarray(origin, np.float64),
                        np.asarray(spacing, np.float64), gx, gw, float(params.cue_level),
                        float(params.cue_radius_fraction))
        K.shade_and_blur_x(P, G, illum_z, lat_y, lat_x, amp, level, kx)
        if len(ky) > 1:
            K.blur_y(P, ky)
        t2 = clock()
        if len(kz) > 1:
            K.blur_z(P, kz)
        K.detect(np.ascontiguousarray(P[k_lo:k_lo + out.shape[0], my:my + out.shape[1], mx:mx + out.shape[2]]),
                 out, *det)
    if timings is not None:
        timings.update(prepare=t1 - t0, geometry_psf_xy=t2 - t1, psf_z_detector=clock() - t2)
    return out[0] if params.section_z_um is not None else out


def _image_grid(params: RenderParams, window: Window):
    """Shape, origin and spacing of the rendered grid (sections: a thin sub-stack)."""
    dz, dy, dx = params.voxel_um
    if params.section_z_um is None:
        shape, origin = window.grid((dz, dy, dx))
        spacing = (dz, dy, dx)
    else:
        (_, ny, nx), (_, oy, ox) = Window(window.x_um, window.y_um, (0.0, 1.0)).grid((1.0, dy, dx))
        step = params.section_step_um
        sz = params.psf_sigmas_um[1]
        half = int(math.ceil(params.psf_truncate * sz / step)) if sz > 0 else 0
        shape = (2 * half + 1, ny, nx)
        origin = (params.section_z_um - half * step, oy, ox)
        spacing = (step, dy, dx)
    n = int(np.prod(shape, dtype=np.int64))
    if n > params.max_voxels:
        raise ParameterError(f"the image would have {shape} = {n:,} voxels per tap, more than max_voxels = "
                             f"{params.max_voxels:,}; shrink the window, use larger voxels or raise max_voxels")
    return shape, origin, spacing
