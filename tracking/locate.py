"""Locate every bead of one tap: cold (detect + height + refine) or warm (from the previous tap).

:func:`locate_stack` is the per-tap unit of work of :func:`tapjump.tracking.track`.
A *cold* tap runs stage 1 (normalise, container, seeds), stage 2 (height from
r(z)) and stage 3 (3D refinement).  A *warm* tap starts from the previous
tap's beads, refines them, drops those the image no longer supports (a jump,
a bead leaving the volume) and re-detects only where the image shows dark
matter the model does not explain.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from . import _kernels as K
from .config import AccuracyWarning, TrackConfig, resolve_fit_bin
from .detect import (
    Levels,
    bin_factors,
    block_mean,
    block_normalised,
    find_container,
    find_floor,
    fluid_levels,
    level_block,
    normalise,
    seed_beads,
)
from .geometry import Container, Geometry
from .height import stack_heights
from .refine import RefineResult, effective_sigmas, fit_grid, image_noise, model_image, refine_stack, wall_darkness

__all__ = ["TapResult", "SceneInfo", "locate_stack", "estimate_psf", "psf_limit_warnings", "accuracy_warnings",
           "BEAD_COLUMNS"]

#: fitted radii are capped at this multiple of R (beyond 1.25 R a fit is no bead, see _plausible)
_R_CAP = 1.3

#: Columns of the per-tap bead table (lengths in micrometres, image frame).
BEAD_COLUMNS = ["z_um", "y_um", "x_um", "r_um", "sigma_z_um", "sigma_y_um", "sigma_x_um", "sigma_r_um",
                "n_slices", "edge", "chi", "visible"]


@dataclass
class SceneInfo:
    """What the first tap taught about the scene (reused by warm taps)."""

    container: Container | None = None
    z_floor_um: float | None = None
    psf_sigma_um: tuple[float, float] = (0.0, 0.0)
    noise: tuple[float, float] | None = None   # voxel variance v0 + v1 (I - dark), ADU^2
    ghosts: list = field(default_factory=list)  # unexplained regions that fitted no bead: (centroid um, volume um^3)
    floor_searched: bool = False  # find_floor ran (a scene without a floor in view is not searched every tap)
    fit_bin: tuple | None = None  # the refinement's blocks (z, y, x), resolved on the first tap (config "auto")


@dataclass
class TapResult:
    """Beads of one tap and the bookkeeping of how they were found."""

    beads: pd.DataFrame
    mode: str                       # "cold" or "warm"
    n_refit: int = 0                # beads refined
    n_new: int = 0                  # beads re-detected on a warm tap
    n_lost: int = 0                 # warm beads dropped
    n_still: int = 0                # warm beads unmoved after the first sweep (not swept again)
    skipped_fraction: float = 0.0   # fraction of the cold-tap work a warm tap did not do
    scene: SceneInfo = field(default_factory=SceneInfo)
    timings: dict = field(default_factory=dict)  # seconds per stage
    levels: object = None           # the tap's Levels (dark and fluid level per slice)


def _visible_fraction(centres, radii, lo, hi, inside_fn=None):
    """Fraction of each ball inside the imaged box (axis-separable estimate from Monte Carlo nodes)."""
    rng = np.random.default_rng(12345)
    u = rng.normal(size=(512, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    u *= rng.random(512)[:, None] ** (1 / 3)
    out = np.empty(len(centres))
    for k, (c, r) in enumerate(zip(centres, radii)):
        p = c + r * u
        ok = np.all((p >= lo) & (p <= hi), axis=1)
        out[k] = ok.mean()
    return out


def _table(res, centres, radii, n_slices, lo, hi):
    edge = np.any((centres - radii[:, None] < lo) | (centres + radii[:, None] > hi), axis=1)
    vis = _visible_fraction(centres, radii, lo, hi)
    df = pd.DataFrame({
        "z_um": centres[:, 0], "y_um": centres[:, 1], "x_um": centres[:, 2], "r_um": radii,
        "sigma_z_um": res.sigma[:, 0], "sigma_y_um": res.sigma[:, 1], "sigma_x_um": res.sigma[:, 2],
        "sigma_r_um": res.sigma[:, 3], "n_slices": n_slices.astype(np.int64), "edge": edge, "chi": res.rms,
        "visible": vis,
    })
    for k, name in enumerate(["level_a", "level_b0", "level_bz", "level_by", "level_bx"]):
        df[name] = res.levels[:, k]
    return df


#: The range :func:`estimate_psf` searches for each Gaussian width, in voxels of its axis (z for sigma_z, x for
#: sigma_xy); a width that ends on a limit is reported by :func:`psf_limit_warnings`.
PSF_LIMITS_VOXELS = (0.05, 3.0)


def psf_limit_warnings(psf_sigma_um, voxel_um) -> list[str]:
    """Warn (:class:`~tapjump.tracking.config.AccuracyWarning`) where a fitted PSF width ended on a search limit.

    Parameters
    ----------
    psf_sigma_um : (float, float)
        (sigma_z, sigma_xy) from :func:`estimate_psf`, micrometres.
    voxel_um : (float, float, float)
        Voxel size (dz, dy, dx), micrometres.

    Returns
    -------
    list of str
        The messages (also issued as warnings): a width on its limit means the
        Gaussian blur model does not describe the images along that axis.
    """
    import warnings

    msgs = []
    wide = {"z": "a blur wider than the model allows, or a z step other than the nominal one",
            "x": "a blur wider than the model allows"}
    for name, axis, sigma, vox in (("sigma_z", "z", psf_sigma_um[0], voxel_um[0]),
                                   ("sigma_xy", "x", psf_sigma_um[1], voxel_um[2])):
        for limit, word, what in ((PSF_LIMITS_VOXELS[1], "upper", wide[axis]),
                                  (PSF_LIMITS_VOXELS[0], "lower", "edges sharper than a voxel resolves")):
            if abs(sigma - limit * vox) <= 1e-3 * limit * vox:
                msgs.append(f"the fitted PSF width {name} = {sigma:.3g} um ended on its {word} limit ({limit:g} "
                            f"voxels along {axis}): the Gaussian blur model does not describe these images along "
                            f"{axis} ({what}); positions and sigmas along {axis} are less reliable; give the PSF "
                            "with --psf-um SZ,SXY if it is known")
    for m in msgs:
        warnings.warn(m, AccuracyWarning, stacklevel=3)
    return msgs


def estimate_psf(image, centres, radii, geometry: Geometry, *, noise, start=(None, None), n_beads: int = 8,
                 stride: int = 1):
    """Fit the Gaussian PSF widths (sigma_z, sigma_xy) in µm on the best-visible beads of one stack.

    ``geometry`` gives the stack's grid (its PSF and container are not used: the
    fits run on a crop around the picked beads, without the wall).

    Minimises the summed weighted residual (fixed noise model, so the costs
    compare) of the beads' refinements over the two widths (a quadratic model
    on a shrinking 3 x 3 design in log space); each evaluation refits centres,
    radii and levels, iterated to convergence (``tol=0``: an early stop would
    add noise to the costs the design compares).  ``stride`` is passed to
    :func:`~tapjump.tracking.refine.refine_stack`.  Each width is searched
    within :data:`PSF_LIMITS_VOXELS` of its axis' voxel (a result on a limit:
    :func:`psf_limit_warnings`).
    """
    c, r = np.asarray(centres, float), np.asarray(radii, float)
    voxel_um, origin_um = geometry.voxel_um, geometry.origin_um
    dz, dy, dx = voxel_um
    # the best-seen beads near the middle of the stack, on a crop around them (each evaluation stays cheap)
    lo, hi = geometry.bounds(image.shape)
    inner = np.all((c - r[:, None] > lo) & (c + r[:, None] < hi), axis=1)
    pool = np.flatnonzero(inner) if inner.sum() >= n_beads else np.arange(len(c))
    mid = 0.5 * (lo + hi)
    pick = pool[np.argsort(np.linalg.norm(c[pool] - mid, axis=1))[: max(1, n_beads)]]
    reach = float(r.max()) * 1.5 + 3.5 * 3.0 * max(dz, dx)
    k0 = np.maximum(np.floor((c[pick].min(0) - reach - np.asarray(origin_um)) / np.asarray(voxel_um)).astype(int), 0)
    k1 = np.minimum(np.ceil((c[pick].max(0) + reach - np.asarray(origin_um)) / np.asarray(voxel_um)).astype(int) + 1,
                    image.shape)
    # the crop keeps the stack's dtype: refine_stack's kernel is then compiled for the one dtype of the scene
    image = np.ascontiguousarray(image[k0[0]:k1[0], k0[1]:k1[1], k0[2]:k1[2]])
    crop = Geometry(voxel_um, tuple(np.asarray(origin_um) + k0 * np.asarray(voxel_um)))
    clo, chi = crop.bounds(image.shape)
    near = np.all((c + r[:, None] > clo - reach) & (c - r[:, None] < chi + reach), axis=1)
    active = np.isin(np.flatnonzero(near), pick)  # fit the picked beads; their neighbours stay in the model
    c, r = c[near], r[near]
    x0 = np.log([start[0] or dz, start[1] or dx])
    lim = np.array(PSF_LIMITS_VOXELS)
    log_lo, log_hi = np.log(lim[0] * np.array([dz, dx])), np.log(lim[1] * np.array([dz, dx]))

    def refresh(logs, pad):
        # every bead of the crop refitted at these widths: the picked beads' neighbours must not be the
        # stage-2 guesses (stale neighbours bias the widths upwards, ~10 %)
        sz, sxy = np.exp(np.clip(logs, log_lo, log_hi))
        res = refine_stack(image, c, r, crop.replace(psf_sigma_um=(sz, sxy)),
                           n_sweeps=2, n_iter=4, noise=noise, roi_pad_um=pad, stride=stride, tol=0.0)
        ok = np.isfinite(res.centres).all(axis=1) & np.isfinite(res.radii) & np.isfinite(res.levels).all(axis=1)
        lv0 = np.median(res.levels[ok], axis=0) if ok.any() else res.levels[0]
        return (np.where(ok[:, None], res.centres, c), np.where(ok, res.radii, r),
                np.where(ok[:, None], res.levels, lv0))

    def cost(logs, cc, rr, lv, pad):
        sz, sxy = np.exp(np.clip(logs, log_lo, log_hi))
        res = refine_stack(image, cc, rr, crop.replace(psf_sigma_um=(sz, sxy)),
                           n_sweeps=1, n_iter=4, noise=noise, roi_pad_um=pad, active=active, levels=lv,
                           stride=stride, tol=0.0)
        return float(np.nansum((res.rms**2 * res.nvox)[active]))

    # Quadratic model of the cost in (log sigma_z, log sigma_xy) on a 3 x 3 design, stepped to its minimum;
    # the spacing shrinks 0.2 -> 0.07 -> 0.025 once the minimum lies inside the design (27 refinements
    # when the start is within ~30 %; Nelder-Mead needed ~60 per round on the same scene because the
    # cost is only piecewise smooth at the 1e-5 level).  The neighbours are refitted whenever the
    # widths moved by more than 5 %.
    g = np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)], float)
    design = np.column_stack([np.ones(9), g, 0.5 * g[:, 0] ** 2, g[:, 0] * g[:, 1], 0.5 * g[:, 1] ** 2])
    x = np.clip(x0, log_lo, log_hi)
    spacings, k, x_fit = (0.2, 0.07, 0.025), 0, None
    for _ in range(8):
        h = spacings[k]
        # one voxel set for every design point of a round (so their costs compare), reaching 3.5 of the
        # widest blur the round can try
        pad = 3.5 * float(np.exp(x + 3 * h).max()) + 0.5 * max(dz, dx)
        if x_fit is None or np.abs(x - x_fit).max() > 0.05:
            cc, rr, lv = refresh(x, pad)
            x_fit = x
        f = np.array([cost(x + h * gi, cc, rr, lv, pad) for gi in g])
        coef = np.linalg.lstsq(design, f, rcond=None)[0]
        grad, hess = coef[1:3], np.array([[coef[3], coef[4]], [coef[4], coef[5]]])
        if np.all(np.linalg.eigvalsh(hess) > 0):
            move = np.clip(-np.linalg.solve(hess, grad), -2.0, 2.0)
        else:                         # not convex here: go to the best design point
            move = g[int(np.argmin(f))]
        x = np.clip(x + h * move, log_lo, log_hi)
        if np.abs(move).max() < 1.0:  # the minimum was inside the design: refine
            k += 1
            if k == len(spacings):
                break
    sz, sxy = np.exp(np.clip(x, log_lo, log_hi))
    return float(sz), float(sxy)


#: Limits beyond which :func:`accuracy_warnings` warns (from the stress sweep, ``tapjump bench stress``).
MIN_PX_PER_D = 20.0          # 12 px per D: 0.004 D errors; 25 px: 0.0007 D
MAX_PSF_XY_D = 0.05          # sigma_xy 0.02 D: 0.0002 D errors; 0.1 D: 0.005 D
MAX_SIGMA_D = 0.001          # the design target for centre errors
SIGMA_MARGIN = 0.8           # warn from this fraction of it (3D): errors scatter 1.1-1.4x the bound
MAX_SATURATED = 1e-3         # fraction of voxels at the top of the range


def accuracy_warnings(image, beads, geometry: Geometry, *, noise=None) -> list[str]:
    """Warn (:class:`~tapjump.tracking.config.AccuracyWarning`) where the scene limits the centre accuracy.

    Checks the bead size in voxels, the PSF width, the beads' own reported
    uncertainties and saturated voxels (many voxels sharing the top value,
    in a noisy image: ``noise`` = (v0, v1) of :func:`tapjump.tracking.refine.image_noise`;
    a noiseless model image is flat at its top by construction); each warning
    says what it costs and what to change.  Returns the messages.
    """
    import warnings

    voxel_um, psf_sigma_um = geometry.voxel_um, geometry.psf_sigma_um
    D = 2.0 * geometry.radius_um
    msgs = []
    px = D / float(max(voxel_um[1], voxel_um[2]))
    if px < MIN_PX_PER_D:
        msgs.append(f"beads span {px:.0f} px (D / lateral voxel): centre errors grow beyond 0.001 D below about "
                    f"{MIN_PX_PER_D:.0f} px per D; image with smaller voxels")
    if psf_sigma_um is not None and psf_sigma_um[1] > MAX_PSF_XY_D * D:
        msgs.append(f"the PSF is wide (sigma_xy = {psf_sigma_um[1] / D:.3f} D, sigma_z = {psf_sigma_um[0] / D:.3f} D): "
                    f"bead edges blur into their neighbours and centre errors grow beyond 0.001 D above about "
                    f"{MAX_PSF_XY_D} D; check the focus and the objective's NA")
    if len(beads):
        # the 3D uncertainty of each centre, as the 3D error is measured against the target (bench stress)
        s = np.sqrt((beads[["sigma_x_um", "sigma_y_um", "sigma_z_um"]].to_numpy(float) ** 2).sum(axis=1))
        med = float(np.nanmedian(s)) if np.isfinite(s).any() else math.nan
        if med > SIGMA_MARGIN * MAX_SIGMA_D * D:
            msgs.append(f"noise-limited: the median 3D centre uncertainty is {med / D:.4f} D, near or above the "
                        f"{MAX_SIGMA_D} D target; average more frames or raise the laser power")
    img = np.asarray(image)
    if img.size:
        level = img.max()
        span = float(level) - float(img.min())
        noisy = noise is None or math.sqrt(max(noise[0], 0.0) + max(noise[1], 0.0) * span) > 1e-4 * span
    if img.size and noisy:
        frac = float(np.count_nonzero(img == level)) / img.size
        if frac > MAX_SATURATED and img.min() != level:
            msgs.append(f"{100 * frac:.1f} % of the voxels share the top value {float(level):g} (saturated): the fit "
                        "ignores the clipping, so the reported uncertainties are too small; lower the gain")
    for m in msgs:
        warnings.warn(m, AccuracyWarning, stacklevel=3)
    return msgs


def locate_stack(image, geometry: Geometry, *, config: TrackConfig, prev: pd.DataFrame | None = None,
                 scene: SceneInfo | None = None, levels=None, coarse=None, slice_means=None) -> TapResult:
    """Find and refine every bead of one (Z, Y, X) stack.

    A tap without previous beads (or with ``config.warm_start`` off) is *cold*
    (:func:`_locate_cold`); otherwise it is *warm* (:func:`_locate_warm`).

    Parameters
    ----------
    image : ndarray (Z, Y, X)
        One tap, z index 0 lowest.
    geometry : Geometry
        The stack's grid and the nominal bead radius R = D/2 (its container,
        PSF and floor are the ``scene``'s: found on the first tap, or given).
    config : TrackConfig
    prev : DataFrame, optional
        Beads of the previous tap (columns of :data:`BEAD_COLUMNS`); enables the warm start.
    scene : SceneInfo, optional
        Container, floor and PSF found on an earlier tap.
    levels : Levels, optional
        This stack's fluid levels (:func:`~tapjump.tracking.detect.fluid_levels` inside
        the scene's container) where the caller has them.
    coarse : ndarray, optional
        ``block_normalised(image, levels, bin_factors(R, voxel_um))``
        where the caller has it (the pipeline registers taps on it).
    slice_means : ndarray, optional
        Per-slice means of the level blocks (:func:`~tapjump.tracking.detect.tap_blocks`),
        from which the fit grid is made when its lateral blocks are the same size.

    Returns
    -------
    TapResult
    """
    img = np.asarray(image)
    if img.ndim != 3:
        raise ValueError("locate_stack needs a (Z, Y, X) stack; single sections go through tapjump.tracking.section")
    cold = prev is None or not config.warm_start or len(prev) == 0
    tap = _TapContext.prepare(img, geometry, config=config, scene=scene, levels=levels, slice_means=slice_means,
                              cold=cold)
    return _locate_cold(tap) if cold else _locate_warm(tap, prev, coarse)


class _TapContext:
    """What one tap's location needs at every stage: the image, its grid, the scene, levels and timings."""

    def __init__(self, img, geometry: Geometry, config):
        self.clock = time.perf_counter()
        self.timings: dict = {}
        self.img, self.geometry, self.config = img, geometry, config
        self.radius_um = geometry.radius_um
        self.lo, self.hi = geometry.bounds(img.shape)
        self._grid = None

    @classmethod
    def prepare(cls, img, geometry: Geometry, *, config, scene, levels, slice_means, cold):
        """Container, fluid levels, noise, floor and PSF of the tap (the scene's where it has them)."""
        if geometry.radius_um is None:
            raise ValueError("locate_stack needs the bead radius: give Geometry(..., radius_um=R)")
        t = cls(img, geometry, config)
        if scene is None:
            scene = SceneInfo()
            scene.container = find_container(img, geometry)
        t.scene, t.slice_means = scene, slice_means
        t.geometry = geometry = geometry.replace(container=scene.container)
        t.inside = geometry.inside(img.shape[1:])
        voxel_um, radius_um = geometry.voxel_um, geometry.radius_um
        t.levels = fluid_levels(img, inside=t.inside, block=level_block(radius_um, voxel_um)) if levels is None else levels
        # a warm tap needs the normalised image only on block means (the search for unexplained darkness) and
        # around new beads: the full-resolution copy is made only when it is needed
        t.norm = normalise(img, t.levels) if cold else None
        if scene.noise is None:
            scene.noise = image_noise(img, t.levels.dark)
        t.lap("normalise")
        if scene.z_floor_um is None and not scene.floor_searched:
            scene.z_floor_um = find_floor(t.norm if t.norm is not None else normalise(img, t.levels), t.inside,
                                          geometry)
            scene.floor_searched = True
        t.geometry = geometry = geometry.replace(z_floor_um=scene.z_floor_um)
        t.psf = config.psf_sigma_um or (scene.psf_sigma_um if scene.psf_sigma_um != (0.0, 0.0) else None)
        t.sxy0, t.sz0 = effective_sigmas(t.psf or (voxel_um[0], voxel_um[2]), voxel_um)
        # the refinement fits block means of fit_bin voxels (made once per tap); stage 2 and the PSF fit sample
        # every step2-th row and column ("auto" blocks before the PSF is known: those of the radius alone)
        blocks = t.fit_bin if (scene.fit_bin or t.psf) else resolve_fit_bin(config.fit_bin, radius_um, voxel_um)
        t.step2 = int(config.stride) * max(int(b) for b in blocks[1:])
        return t

    @property
    def fit_bin(self) -> tuple:
        """The refinement's blocks (z, y, x): the scene's, resolved from ``config.fit_bin`` once the PSF is known."""
        if self.scene.fit_bin is None:
            psf = self.psf or (self.scene.psf_sigma_um if self.scene.psf_sigma_um != (0.0, 0.0) else None)
            self.scene.fit_bin = resolve_fit_bin(self.config.fit_bin, self.radius_um, self.geometry.voxel_um, psf)
        return self.scene.fit_bin

    def lap(self, name: str) -> None:
        """Add the seconds since the last lap to stage ``name``."""
        now = time.perf_counter()
        self.timings[name] = self.timings.get(name, 0.0) + now - self.clock
        self.clock = now

    def with_psf(self, psf) -> Geometry:
        """The tap's geometry with the PSF widths ``psf`` (sigma_z, sigma_xy)."""
        self.geometry = self.geometry.replace(psf_sigma_um=tuple(psf))
        return self.geometry

    def grid(self):
        """The stack as block means of :attr:`fit_bin` voxels (made once), with the tap's geometry binned."""
        if self._grid is None:
            self._grid = fit_grid(self.img, self.geometry, noise=self.scene.noise, factors=self.fit_bin,
                                  slice_means=self.slice_means)
        return self._grid

    def fit_geometry(self) -> Geometry:
        """The fit grid's geometry with the tap's current PSF and container."""
        g = self.grid().geometry
        return g.replace(psf_sigma_um=self.geometry.psf_sigma_um, container=self.geometry.container)

    def refine_kw(self) -> dict:
        """Keyword arguments of :func:`refine_stack` on the fit grid, shared by a warm tap's refits."""
        g, c = self.grid(), self.config
        return dict(n_iter=c.n_iter, noise=g.noise, stride=c.stride, max_sweeps=c.max_sweeps,
                    settle_sigma=c.settle_sigma, max_radius_um=_R_CAP * self.radius_um)

    def result(self, beads, mode, **counts) -> TapResult:
        return TapResult(beads, mode, scene=self.scene, timings=self.timings, levels=self.levels, **counts)


def _locate_cold(t: _TapContext) -> TapResult:
    """Cold tap: seeds from the distance transform, heights from r(z), PSF where unknown, 3D refinement."""
    cfg, R = t.config, t.radius_um
    seeds, peak = seed_beads(t.norm, t.geometry, inside=t.inside, min_fraction=cfg.min_visible)
    t.lap("seeds")
    if len(seeds) == 0:
        return t.result(pd.DataFrame(columns=BEAD_COLUMNS), "cold")
    centres, radii, n_slices = stack_heights(t.norm, seeds, t.geometry, sigma_z_um=t.sz0, pad_um=3 * t.sxy0,
                                             step=t.step2)
    t.lap("heights")
    psf = t.psf
    if psf is None:
        psf = estimate_psf(t.img, centres, radii, t.geometry, noise=t.scene.noise, stride=t.step2)
        psf_limit_warnings(psf, t.geometry.voxel_um)
    t.scene.psf_sigma_um = tuple(psf)
    t.with_psf(psf)
    t.lap("psf")
    g = t.grid()
    res = refine_stack(g.image, centres, radii, t.fit_geometry(), n_sweeps=cfg.n_sweeps, n_iter=cfg.n_iter,
                       noise=g.noise, stride=cfg.stride, max_sweeps=cfg.max_sweeps, settle_sigma=cfg.settle_sigma,
                       max_radius_um=_R_CAP * R)
    keep = _plausible(res, R, t.lo, t.hi)
    keep &= _not_duplicate(res, keep, R)
    df = _table(_subset(res, keep), res.centres[keep], res.radii[keep], n_slices[keep], t.lo, t.hi)
    t.lap("refine")
    accuracy_warnings(t.img, df, t.geometry, noise=t.scene.noise)
    return t.result(df, "cold", n_refit=len(seeds))


def _locate_warm(t: _TapContext, prev: pd.DataFrame, coarse) -> TapResult:
    """Warm tap: refine the previous beads, refit the suspicious, drop the lost, re-detect the unexplained."""
    c0 = prev[["z_um", "y_um", "x_um"]].to_numpy(float)
    r0 = prev["r_um"].to_numpy(float)
    n_slices = prev["n_slices"].to_numpy()
    t.with_psf(t.scene.psf_sigma_um)
    kw = t.refine_kw()
    fgeo = t.fit_geometry()
    res, n_refit, n_still = _warm_refine(t, c0, r0, _prev_levels(prev), fgeo, kw)
    t.lap("warm_refine")
    # a bead's own previous residual is its reference: beads cut by a face or against the wall fit worse than
    # the median on every tap, and judged against the median alone they were dropped and re-detected each tap
    chi_prev = prev["chi"].to_numpy(float) if "chi" in prev.columns else np.full(len(c0), np.nan)
    res, n_refit, ok = _refit_suspicious(t, res, c0, chi_prev, n_refit, fgeo, kw)
    res, n_slices, n_lost, n_refit = _drop_lost(t, res, c0, n_slices, ok, n_refit, fgeo, kw)
    res, n_slices, n_new, n_refit, regions, owner, fitted = _add_unexplained(t, res, n_slices, n_refit, coarse, fgeo,
                                                                             kw)
    _remember_ghosts(t, regions, owner, fitted)
    df = _table(res, res.centres, res.radii, n_slices, t.lo, t.hi)
    # work a warm tap skipped: bead fits not redone, and seeding/stage 2 of every bead it did not re-detect
    skipped = 1.0 - n_new / max(len(df), 1)
    return t.result(df, "warm", n_refit=n_refit, n_new=n_new, n_lost=n_lost, n_still=n_still,
                    skipped_fraction=skipped)


def _warm_refine(t: _TapContext, c0, r0, levels, fgeo, kw):
    """Refine the previous tap's beads on this tap: one sweep, then the other sweeps only where something moved.

    With ``still_sigma`` > 0 and ``warm_sweeps`` >= 2, every bead first gets one sweep
    against its neighbours' previous fits.  A bead whose centre and radius moved by at most
    ``still_sigma`` standard errors agrees with its previous fit within the noise: it keeps
    that sweep's fit.  The beads that moved, and every bead within 2.2 R of one (their
    models hold the moved bead), get the remaining ``warm_sweeps - 1`` sweeps (and the
    settling sweeps), the others frozen.  On a tap where every bead moved this is the
    plain ``warm_sweeps`` sweeps.  Returns (fits, beads refitted after the first sweep,
    beads found still).
    """
    cfg = t.config
    img = t.grid().image
    if cfg.still_sigma <= 0 or cfg.warm_sweeps < 2 or len(c0) == 0:
        return refine_stack(img, c0, r0, fgeo, n_sweeps=cfg.warm_sweeps, levels=levels, **kw), len(c0), 0
    first = refine_stack(img, c0, r0, fgeo, n_sweeps=1, levels=levels, **dict(kw, settle_sigma=0.0))
    step = np.abs(np.column_stack([first.centres - c0, first.radii - r0]))
    with np.errstate(invalid="ignore"):
        still = np.all(step <= cfg.still_sigma * first.sigma[:, :4], axis=1)   # a NaN sigma is no agreement
    if still.all():
        return first, len(c0), len(c0)
    active = _around(first.centres, ~still, 2.2 * t.radius_um)
    res = refine_stack(img, first.centres, first.radii, fgeo, n_sweeps=cfg.warm_sweeps - 1, levels=first.levels,
                       active=active, **dict(kw, max_sweeps=max(1, kw.get("max_sweeps", 1) - 1)))
    _keep_frozen_stats(res, first, active)
    return res, len(c0), int(still.sum())


def _judge(t: _TapContext, r, c0, chi_prev):
    """(plausible, misfit, moved, poor) of a warm tap's fits against the previous tap.

    A residual above ``lost_chi`` times the reference is *poor* (the bead and its neighbours get
    refitted); a *misfit* (dropped as lost) needs the excess over the reference to exceed what
    ``lost_chi`` allows on single voxels: on block means of n voxels the noise variance is n times
    smaller while a smooth model error stays, so the excess in noise units grows n-fold.
    """
    cfg = t.config
    allow2 = 1.0 + float(np.prod(t.fit_bin)) * (cfg.lost_chi**2 - 1.0)
    moved = np.linalg.norm(r.centres - c0, axis=1)
    med = float(np.nanmedian(r.rms)) if len(r.rms) else 1.0
    ref = np.fmax(med, np.nan_to_num(chi_prev, nan=med))
    return _plausible(r, t.radius_um, t.lo, t.hi), r.rms**2 > allow2 * ref**2, moved, r.rms > cfg.lost_chi * ref


def _refit_suspicious(t: _TapContext, res, c0, chi_prev, n_refit, fgeo, kw):
    """Refit the implausible, poorly fitting or moved beads with their neighbours; return the fits to keep."""
    R = t.radius_um
    plausible, misfit, moved, poor = _judge(t, res, c0, chi_prev)
    suspicious = ~plausible | poor | (moved > 0.05 * R)
    if suspicious.any():
        # refit the suspicious beads and their neighbours together (a moved bead misleads its neighbours' fits);
        # fits that did not converge to a bead (a jumped bead's old place holds fluid or another bead) are left
        # out of the model meanwhile: kept, their ball would mislead the neighbours' refits (stay: lost, and
        # re-detected where the image still has a bead)
        near = _around(np.where(plausible[:, None], res.centres, c0), suspicious, 2.2 * R)
        stay = np.flatnonzero(plausible)
        sub = _subset(res, stay)
        res2 = refine_stack(t.grid().image, sub.centres, sub.radii, fgeo, n_sweeps=2, active=near[stay],
                            levels=sub.levels, **kw)
        _keep_frozen_stats(res2, sub, near[stay])
        res = _merge(res, res2, stay)
        n_refit += int(near[stay].sum())
        plausible, misfit, moved, _ = _judge(t, res, c0, chi_prev)
        t.lap("suspicious_refit")
    ok = plausible & ~misfit & (moved < 0.5 * R)
    return res, n_refit, ok


def _drop_lost(t: _TapContext, res, c0, n_slices, ok, n_refit, fgeo, kw):
    """Drop the lost beads (jumped or left) and refit the kept beads beside them without their ball."""
    R = t.radius_um
    n_lost = int((~ok).sum())
    gone = np.vstack([res.centres[~ok], c0[~ok]])   # where the lost beads were fitted and where they had been
    res = _subset(res, ok)
    n_slices = n_slices[ok]
    if n_lost and len(res.centres):
        # the kept beads beside a lost one were fitted against its ball (a jumper's old place holds fluid)
        gone = gone[np.all(np.isfinite(gone), axis=1)]
        n_kept = len(res.centres)
        near = _around(np.vstack([res.centres, gone]), np.arange(n_kept + len(gone)) >= n_kept, 2.2 * R)[:n_kept]
        if near.any():
            res4 = refine_stack(t.grid().image, res.centres, res.radii, fgeo, n_sweeps=2, active=near,
                                levels=res.levels, **kw)
            _keep_frozen_stats(res4, res, near)
            n_refit += int(near.sum())
            keep = _plausible(res4, R, t.lo, t.hi)
            n_lost += int((~keep).sum())
            res, n_slices = _subset(res4, keep), n_slices[keep]
        t.lap("lost_refit")
    return res, n_slices, n_lost, n_refit


def _add_unexplained(t: _TapContext, res, n_slices, n_refit, coarse, fgeo, kw):
    """Seed and fit new beads where the image is dark and the model of the kept beads is not."""
    cfg, R, img, lv = t.config, t.radius_um, t.img, t.levels
    psf = t.scene.psf_sigma_um
    seeds, owner, regions, seen = _unexplained_seeds(img, lv, t.inside, res.centres, res.radii, t.geometry,
                                                     min_fraction=cfg.min_visible, ghosts=t.scene.ghosts, coarse=coarse)
    t.scene.ghosts = list(seen)
    t.lap("unexplained")
    n_new = len(seeds)
    fitted = np.zeros(0, bool)
    if not n_new:
        return res, n_slices, n_new, n_refit, regions, owner, fitted
    fimg = t.grid().image
    norm = normalise(img, lv)
    sxy, sz = effective_sigmas(psf, t.geometry.voxel_um)
    new_c, new_r, new_ns = stack_heights(norm, seeds, t.geometry, sigma_z_um=sz, pad_um=3 * sxy, step=t.step2)
    centres = np.vstack([res.centres, new_c])
    radii = np.concatenate([res.radii, new_r])
    n_slices = np.concatenate([n_slices, new_ns])
    lv_new = np.repeat(np.median(res.levels, axis=0, keepdims=True) if len(res.levels) else
                       np.array([[np.percentile(img, 1), np.ptp(np.percentile(img, [1, 99])), 0, 0, 0]]), n_new, 0)
    lv_new[:, 2:] = 0.0
    focus = np.r_[np.zeros(len(res.centres), bool), np.ones(n_new, bool)]
    levels = np.vstack([res.levels, lv_new])
    # first the new beads alone (neighbours frozen): seeds that do not converge to a bead (a sliver cut by
    # a face, re-seeded every tap) are dropped before they can pull their neighbours' fits
    res_new = refine_stack(fimg, centres, radii, fgeo, n_sweeps=1, active=focus, levels=levels,
                           **{**kw, "max_sweeps": None})
    n_refit += n_new
    keep = ~focus | _plausible(res_new, R, t.lo, t.hi)
    fitted = keep[len(res.centres):]
    centres = np.where(focus[:, None], res_new.centres, centres)[keep]
    radii = np.where(focus, res_new.radii, radii)[keep]
    levels = np.where(focus[:, None], res_new.levels, levels)[keep]
    n_slices, focus = n_slices[keep], focus[keep]
    base = _subset(_pad(res, n_new), keep)
    if focus.any():
        near = _around(centres, focus, 2.2 * R)
        res3 = refine_stack(fimg, centres, radii, fgeo, n_sweeps=cfg.n_sweeps, active=near, levels=levels, **kw)
        _keep_frozen_stats(res3, base, near)
        res = res3
        n_refit += int(near.sum())
        keep = _plausible(res, R, t.lo, t.hi)
        keep &= _not_duplicate(res, keep, R, prefer=~focus)
        res, n_slices = _subset(res, keep), n_slices[keep]
    else:
        res = _subset(base, np.ones(len(n_slices), bool))
    t.lap("new_refit")
    return res, n_slices, n_new, n_refit, regions, owner, fitted


def _remember_ghosts(t: _TapContext, regions, owner, fitted) -> None:
    """Remember small regions where no bead fitted, so an unchanged one is skipped on later taps.

    A region counts when it had no seed at all, or none of its own seeds converged; a region whose
    seeds were all another region's duplicates does not.
    """
    bead_um3 = (4 / 3) * math.pi * t.radius_um**3
    for g, (centroid, volume, seeded) in enumerate(regions):
        mine = owner == g
        failed = (not seeded) or (mine.any() and not fitted[mine].any())
        if failed and volume < 0.5 * bead_um3:
            t.scene.ghosts.append((centroid, volume))


def _around(centres, focus, radius):
    """Mask of the beads in ``focus`` and of every bead within ``radius`` of one."""
    from scipy.spatial import cKDTree

    near = np.asarray(focus, bool).copy()
    if near.any():
        tree = cKDTree(centres)
        for hits in tree.query_ball_point(centres[near], radius):
            near[hits] = True
    return near


def _pad(res, n):

    def grow(a, fill):
        return np.concatenate([a, np.full((n,) + a.shape[1:], fill, a.dtype)])

    return RefineResult(grow(res.centres, np.nan), grow(res.radii, np.nan), grow(res.sigma, np.nan),
                        grow(res.levels, np.nan), grow(res.rms, np.nan), grow(res.nvox, 0), res.sweeps,
                        res.noise, None if res.contrast_z is None else grow(res.contrast_z, np.nan))


def _merge(full, part, idx):
    """``full`` with rows ``idx`` replaced by the rows of ``part`` (a refit of that subset)."""

    def put(a, b):
        a = a.copy()
        a[idx] = b
        return a

    cz = None
    if full.contrast_z is not None and part.contrast_z is not None:
        cz = put(full.contrast_z, part.contrast_z)
    return RefineResult(put(full.centres, part.centres), put(full.radii, part.radii), put(full.sigma, part.sigma),
                        put(full.levels, part.levels), put(full.rms, part.rms), put(full.nvox, part.nvox),
                        max(full.sweeps, part.sweeps), full.noise, cz)


def _keep_frozen_stats(new, old, active):
    """Frozen beads of a partial refit keep the uncertainties and fit statistics of their last fit."""
    frozen = ~np.asarray(active, bool)
    new.sigma[frozen] = old.sigma[frozen]
    new.rms[frozen] = old.rms[frozen]
    new.nvox[frozen] = old.nvox[frozen]
    if new.contrast_z is not None and old.contrast_z is not None:
        new.contrast_z[frozen] = old.contrast_z[frozen]


def _prev_levels(prev):
    cols = ["level_a", "level_b0", "level_bz", "level_by", "level_bx"]
    return prev[cols].to_numpy(float) if all(c in prev for c in cols) else None


def _unexplained_mask(norm, centres, radii, geometry: Geometry, dark_max=0.5, explained_min=0.1):
    """``(norm < dark_max) & (model_image(...) < explained_min)`` without rendering the whole model."""
    wall = geometry.wall
    sxy, sz = effective_sigmas(geometry.psf_sigma_um, geometry.voxel_um)
    org = np.asarray(geometry.origin_um, np.float64)
    vox = np.asarray(geometry.voxel_um, np.float64)
    wd = (np.zeros((0, 0)) if wall is None else
          np.ascontiguousarray(wall_darkness(norm.shape[1:], org[1:], vox[1:], wall, sxy), np.float64))
    out = np.empty(norm.shape, np.bool_)
    K.unexplained_mask(np.ascontiguousarray(norm, np.float32), org, vox,
                       np.ascontiguousarray(np.asarray(centres, np.float64).reshape(-1, 3)),
                       np.ascontiguousarray(np.asarray(radii, np.float64).reshape(-1)), sxy, sz, wd,
                       float(dark_max), float(explained_min), out)
    return out


def _unexplained_seeds(img, levels, inside, centres, radii, geometry: Geometry, *, min_fraction, ghosts=(),
                       coarse=None):
    """Seeds in dark regions the model of the kept beads does not explain.

    ``img`` is the raw stack and ``levels`` its :class:`~tapjump.tracking.detect.Levels`;
    ``geometry`` its grid with the bead radius, the PSF and the container;
    the normalised image is formed on block means and inside the regions' boxes only.

    The search runs on block means (:func:`~tapjump.tracking.detect.bin_factors`, ~8
    voxels per radius); each connected unexplained region is then seeded at full
    resolution on its own bounding box (plus a bead's margin), so a warm tap
    with a few jumps never pays for a distance transform of the whole stack.
    ``coarse`` is ``block_normalised(img, levels, bin_factors(...))`` where the
    caller has it.  ``ghosts`` are regions smaller than half a bead whose seeds did not fit as
    beads on an earlier tap (slivers of beads cut by a face, not tracked): a
    region at the same place with the same volume as when it was first
    remembered (within 10 % and 2 % of a bead) is skipped, because the image
    there did not change.

    Returns
    -------
    seeds : ndarray (K, 3)
        (z, y, x) in micrometres.
    region : ndarray (K,) of int
        Index into ``regions`` of each seed's region.
    regions : list of (centroid (3,), volume um^3, seeded)
        The regions searched this tap (``seeded``: seed_beads found a seed there,
        kept or dropped as a duplicate of another region's).
    seen : list of (centroid, volume)
        The ghosts found again, unchanged (to carry to the next tap).
    """
    from scipy import ndimage as ndi
    from scipy.spatial import cKDTree


    radius_um = geometry.radius_um
    vox = np.asarray(geometry.voxel_um, float)
    org = np.asarray(geometry.origin_um, float)
    f = np.asarray(bin_factors(radius_um, vox), int)
    blocks = geometry.binned(f)
    vb, ob = np.asarray(blocks.voxel_um), np.asarray(blocks.origin_um)
    nb = block_normalised(img, levels, f) if coarse is None else coarse
    U = _unexplained_mask(nb, centres, radii, blocks)
    if inside is not None:
        U &= (block_mean(np.asarray(inside, np.float32), f[1:]) > 0.999)[None]
    bead_um3 = (4 / 3) * math.pi * radius_um**3
    vb3 = float(np.prod(vb))
    empty = (np.zeros((0, 3)), np.zeros(0, int), [], [])
    if U.sum() * vb3 < 0.05 * bead_um3:
        return empty
    # the opening and the labels on the bounding box of the candidates (plus one empty cell: the same result)
    occupied = [np.flatnonzero(U.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
    lo_b = np.maximum(np.array([o.min() for o in occupied]) - 1, 0)
    hi_b = np.minimum(np.array([o.max() for o in occupied]) + 2, U.shape)
    U = ndi.binary_opening(U[lo_b[0]:hi_b[0], lo_b[1]:hi_b[1], lo_b[2]:hi_b[2]], iterations=1)
    if U.sum() * vb3 < 0.05 * bead_um3:
        return empty
    lab, n = ndi.label(U)
    sizes = np.bincount(lab.ravel(), minlength=n + 1) * vb3
    pad = np.ceil(1.2 * radius_um / vox).astype(int)
    gc = np.array([g[0] for g in ghosts]).reshape(-1, 3)
    gtree = cKDTree(gc) if len(gc) else None
    found, owner, regions, seen = [], [], [], []
    for k, sl in enumerate(ndi.find_objects(lab), start=1):
        if sl is None or sizes[k] < 0.05 * bead_um3:
            continue
        centroid = (np.array(ndi.center_of_mass(lab[sl] == k)) + [s.start for s in sl] + lo_b) * vb + ob
        if gtree is not None:
            hits = gtree.query_ball_point(centroid, 0.25 * radius_um)
            same = [h for h in hits if abs(sizes[k] - ghosts[h][1]) < 0.1 * ghosts[h][1] + 0.02 * bead_um3]
            if same:
                seen.append(ghosts[same[0]])  # the first record: a slowly growing sliver is re-seeded in time
                continue
        k0 = np.maximum((np.array([s.start for s in sl]) + lo_b) * f - pad, 0)
        k1 = np.minimum((np.array([s.stop for s in sl]) + lo_b) * f + pad, img.shape)
        box = tuple(slice(a, b) for a, b in zip(k0, k1))
        box_geometry = geometry.replace(origin_um=tuple(org + k0 * vox))
        Pbox = model_image(tuple(k1 - k0), centres, radii, box_geometry)
        nbox = normalise(img[box], Levels(levels.dark[box[0]], levels.fluid[box[0]]))
        sub = np.where(Pbox < 0.5, nbox, 1.0).astype(np.float32)
        seeds, _ = seed_beads(sub, box_geometry, inside=None if inside is None else inside[box[1:]],
                              min_fraction=min_fraction)
        regions.append((centroid, float(sizes[k]), len(seeds) > 0))
        found.extend(seeds)
        owner.extend([len(regions) - 1] * len(seeds))
    if not found:
        return np.zeros((0, 3)), np.zeros(0, int), regions, seen
    found, owner = np.array(found), np.array(owner)
    # regions seeded twice (overlapping boxes) give the same bead twice: keep one
    keep = np.ones(len(found), bool)
    for i, j in sorted(cKDTree(found).query_pairs(0.8 * radius_um)):
        if keep[i] and keep[j]:
            keep[j] = False
    return found[keep], owner[keep], regions, seen


def _not_duplicate(res, keep, radius_um, prefer=None):
    """Mask that drops the second of two kept fits closer than R (hard spheres touch at 2 R: two fits that
    close converged onto one bead).  The one in ``prefer`` (a bead tracked from the previous tap) stays, else
    the one with the smaller residual."""
    from scipy.spatial import cKDTree

    out = np.ones(len(keep), bool)
    idx = np.flatnonzero(keep)
    if len(idx) < 2:
        return out
    pairs = cKDTree(res.centres[idx]).query_pairs(radius_um, output_type="ndarray")
    rms = np.nan_to_num(res.rms, nan=np.inf)
    for a, b in pairs:
        i, j = idx[a], idx[b]
        if not (out[i] and out[j]):
            continue
        if prefer is not None and prefer[i] != prefer[j]:
            drop = j if prefer[i] else i
        else:
            drop = j if rms[i] <= rms[j] else i
        out[drop] = False
    return out


def _subset(res, keep):

    return RefineResult(res.centres[keep], res.radii[keep], res.sigma[keep], res.levels[keep], res.rms[keep],
                        res.nvox[keep], res.sweeps, res.noise, None if res.contrast_z is None else res.contrast_z[keep])


def _plausible(res, radius_um, lo, hi):
    """Fits that converged to a bead: finite, radius within 25 % of nominal, part of it inside the volume
    (centre less than 0.9 R outside it: a bead cut by a face darkens its neighbours' fit regions, and left out
    of the model it pulls their block-mean fits 1-6 um off on the ``realistic`` bench scene; such beads are reported with ``edge`` set and their small ``visible`` fraction), located
    to better than 0.1 R (a bead at SNR 1.2 is located to ~0.006 R), and darker than the fluid by more than
    10 standard errors of that contrast (a blob of noise in an empty stack fitted b0 = -0.4 ADU, sigma 0.09 R;
    a bead at SNR 1.2 has ~100)."""
    c, r = res.centres, res.radii
    finite = np.all(np.isfinite(c), axis=1) & np.isfinite(r) & (res.nvox > 0)
    ok_r = (r > 0.75 * radius_um) & (r < 1.25 * radius_um)
    near = np.all((c > lo - 0.9 * radius_um) & (c < hi + 0.9 * radius_um), axis=1)
    with np.errstate(invalid="ignore"):
        located = np.nan_to_num(res.sigma[:, :3], nan=np.inf).max(axis=1) < 0.1 * radius_um
    dark = np.ones(len(r), bool) if res.contrast_z is None else ~(res.contrast_z < 10.0)
    return finite & ok_r & near & located & dark
