"""Single-section mode: one horizontal section per tap, as in the paper's experiment.

A bead whose centre lies at height h from the section plane shows a dark disc
of apparent radius ``r = sqrt(R^2 - h^2)``.  Each disc is fitted with the same
blurred-sphere model as a stack (:mod:`tracking.refine`), evaluated on the
plane only, with R fixed at the nominal radius, so the fit gives (y, x, |h|).
The sign of h is left open by the radius; the paper's appearance cue decides
it: beads of the lower layer (centre below the plane) show a dark outline and
a brighter centre, beads of the upper layer are uniformly black.  The disc's
inner part (inside 0.7 of its apparent radius) is left out of the fit and its
mean normalised brightness ``cue`` is measured instead.  Where the cue is too
weak to decide, hard-sphere geometry does: two beads whose discs are closer
than 2R must be separated by at least ``sqrt(4R^2 - s^2)`` in height, which
forbids some sign pairs; the constraints are propagated from the decided
beads (:func:`resolve_signs`).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy import ndimage as ndi

from .config import TrackConfig
from .detect import find_container, fluid_levels, normalise, seed_beads
from .locate import BEAD_COLUMNS, SceneInfo, TapResult, _visible_fraction
from .refine import image_noise, refine_stack

__all__ = ["locate_section", "resolve_signs", "SECTION_COLUMNS"]

SECTION_COLUMNS = BEAD_COLUMNS + ["h_um", "r_apparent_um", "above", "cue", "sign_from"]

#: parameters fitted in a section: z (= plane - h side chosen later), y, x, a, b0, by, bx (R and bz fixed)
_FREE = np.array([True, True, True, False, True, True, False, True, True])
_CUE_THRESHOLD = 0.2   # normalised brightness of the disc's centre above which the bead is below the plane
_INNER = 0.7


def _section_voxel(voxel_um):
    dz, dy, dx = voxel_um
    return (1.0, dy, dx)  # a single plane: dz only sizes the (one-slice) ROI; no axial box is added


def resolve_signs(h_abs, yx, cue, cue_sigma, radius_um, *, threshold=_CUE_THRESHOLD, tol_um=1.0):
    """Signs of h (+1 above the plane) from the cue, completed by hard-sphere constraints.

    Parameters
    ----------
    h_abs : array (N,)
        |h| of each bead, micrometres.
    yx : array (N, 2)
        Centres in the plane, micrometres.
    cue, cue_sigma : array (N,)
        Measured centre brightness (normalised) and its standard error.
    radius_um : float
        Bead radius R.

    Returns
    -------
    sign : ndarray of int (N,)
        +1 (above) or -1 (below).
    source : ndarray of str (N,)
        "cue", "geometry" or "default" (undecided: above).
    """
    from scipy.spatial import cKDTree

    n = len(h_abs)
    sign = np.zeros(n, int)
    source = np.array(["default"] * n, dtype=object)
    decided = np.abs(cue - threshold) > 3 * np.maximum(cue_sigma, 1e-3)
    if n and (cue > threshold).mean() < 0.05:
        # no bright centre anywhere: the cue is absent (switched off, or a matched index); a section and its
        # mirror image about the plane then look the same, so nothing here decides the sign
        decided[:] = False
    sign[decided] = np.where(cue[decided] > threshold, -1, 1)
    source[decided] = "cue"
    # pairs whose discs are closer than 2R: same side only if their heights differ enough
    tree = cKDTree(yx)
    must_differ = []
    for i, j in tree.query_pairs(2 * radius_um):
        s = np.linalg.norm(yx[i] - yx[j])
        need = math.sqrt(max(4 * radius_um**2 - s * s, 0.0))
        if abs(h_abs[i] - h_abs[j]) < need - tol_um:   # same side would overlap
            must_differ.append((i, j))
    nb: dict[int, list[int]] = {}
    for i, j in must_differ:
        nb.setdefault(i, []).append(j)
        nb.setdefault(j, []).append(i)
    queue = [i for i in range(n) if sign[i] != 0]
    while queue:
        i = queue.pop()
        for j in nb.get(i, []):
            if sign[j] == 0:
                sign[j] = -sign[i]
                source[j] = "geometry"
                queue.append(j)
    sign[sign == 0] = 1
    return sign, source


def locate_section(image, *, voxel_um, origin_um, radius_um: float, config: TrackConfig,
                   prev: pd.DataFrame | None = None, scene: SceneInfo | None = None) -> TapResult:
    """Find every bead cut by one horizontal section and its height from its apparent radius.

    Parameters
    ----------
    image : ndarray (Y, X)
        The section.
    voxel_um : (dz, dy, dx)
        Pixel size (dz unused), micrometres.
    origin_um : (z, y, x)
        z is the height of the section plane; (y, x) the centre of pixel (0, 0).
    radius_um : float
        Nominal bead radius R.
    config : TrackConfig
        ``psf_sigma_um`` should be given (sigma_z, sigma_xy); else (2 dx, dx) is assumed.
    prev : DataFrame, optional
        Accepted for the pipeline's sake; sections are located cold every tap
        (a section is small: the warm start pays off for stacks).
    scene : SceneInfo, optional
        Noise model and PSF of an earlier tap.
    """
    img = np.asarray(image, np.float64)
    if img.ndim != 2:
        raise ValueError("locate_section needs a (Y, X) section")
    plane = float(origin_um[0])
    scene = scene or SceneInfo()
    if scene.container is None:
        scene.container = find_container(img, voxel_um=voxel_um, origin_um=origin_um, radius_um=radius_um)
    inside = (scene.container.inside(img.shape, origin_um[1:], voxel_um[1:]) if scene.container is not None
              else None)
    lv = fluid_levels(img, inside=inside)
    norm = normalise(img, lv)
    if scene.noise is None:
        scene.noise = image_noise(img, lv.dark)
    psf = config.psf_sigma_um or (scene.psf_sigma_um if scene.psf_sigma_um != (0.0, 0.0)
                                  else (2 * voxel_um[2], voxel_um[2]))
    scene.psf_sigma_um = tuple(psf)
    # seeds: dark discs, their cue-brightened centres filled in -- only holes smaller than a bead's section
    # (the container's glass can ring the whole field, and filling every hole then made the field one disc)
    mask = norm < 0.5
    holes, n_holes = ndi.label(ndi.binary_fill_holes(mask) & ~mask)
    if n_holes:
        area = np.bincount(holes.ravel(), minlength=n_holes + 1) * float(voxel_um[1] * voxel_um[2])
        small = area < 0.8 * math.pi * radius_um**2
        small[0] = False
        mask = mask | small[holes]
    dark = mask
    filled = np.where(dark, 0.0, 1.0).astype(np.float32)
    seeds, peak = seed_beads(filled, voxel_um=voxel_um, origin_um=origin_um, radius_um=radius_um,
                             min_fraction=0.15, inside=inside)
    mode = "cold"
    if len(seeds) == 0:
        return TapResult(pd.DataFrame(columns=SECTION_COLUMNS), mode, scene=scene)
    r_app = np.clip(peak, 0.05 * radius_um, 0.999 * radius_um)
    h0 = np.sqrt(radius_um**2 - r_app**2)
    centres = np.column_stack([plane + h0, seeds[:, 0], seeds[:, 1]])
    radii = np.full(len(seeds), float(radius_um))
    vox = _section_voxel(voxel_um)
    org = (plane, origin_um[1], origin_um[2])
    kw = dict(voxel_um=vox, origin_um=org, psf_sigma_um=psf, noise=scene.noise, free=_FREE, inner_exclusion=_INNER)
    res = refine_stack(img[None], centres, radii, n_sweeps=config.n_sweeps, n_iter=config.n_iter,
                       levels=None, **kw)
    h_abs = np.abs(res.centres[:, 0] - plane)
    ok = np.all(np.isfinite(res.centres), axis=1) & (h_abs < radius_um) & (res.nvox > 0)
    # a bead, not the container's glass: located to 0.1 R and its centre inside the wall (the glass outside a
    # 6000 um container gave ~11 false discs per section)
    with np.errstate(invalid="ignore"):
        ok &= np.nan_to_num(res.sigma[:, 1:3], nan=np.inf).max(axis=1) < 0.1 * radius_um
    if scene.container is not None:
        (ay, ax), diam = scene.container.axis_yx_um, scene.container.diameter_um
        ok &= np.hypot(res.centres[:, 1] - ay, res.centres[:, 2] - ax) < 0.5 * diam
    res_c, h_abs = res.centres[ok], h_abs[ok]
    sig = res.sigma[ok]
    r_apparent = np.sqrt(np.maximum(radius_um**2 - h_abs**2, 0.0))
    cue, cue_sd = _measure_cue(norm, res_c[:, 1:], r_apparent, voxel_um, origin_um)
    sign, source = resolve_signs(h_abs, res_c[:, 1:], cue, cue_sd, radius_um)
    z = plane + sign * h_abs
    lo = np.array([plane, origin_um[1] - 0.5 * voxel_um[1], origin_um[2] - 0.5 * voxel_um[2]])
    hi = np.array([plane, lo[1] + img.shape[0] * voxel_um[1], lo[2] + img.shape[1] * voxel_um[2]])
    edge = np.any((res_c[:, 1:] - r_apparent[:, None] < lo[1:]) | (res_c[:, 1:] + r_apparent[:, None] > hi[1:]), axis=1)
    df = pd.DataFrame({
        "z_um": z, "y_um": res_c[:, 1], "x_um": res_c[:, 2], "r_um": radii[ok],
        "sigma_z_um": sig[:, 0], "sigma_y_um": sig[:, 1], "sigma_x_um": sig[:, 2], "sigma_r_um": 0.0,
        "n_slices": 1, "edge": edge, "chi": res.rms[ok],
        "visible": _visible_fraction(np.column_stack([z, res_c[:, 1:]]), radii[ok],
                                     np.array([-np.inf, lo[1], lo[2]]), np.array([np.inf, hi[1], hi[2]])),
        "h_um": sign * h_abs, "r_apparent_um": r_apparent, "above": sign > 0, "cue": cue, "sign_from": source,
    })
    for k, name in enumerate(["level_a", "level_b0", "level_bz", "level_by", "level_bx"]):
        df[name] = res.levels[ok, k]
    return TapResult(df, mode, n_refit=int(ok.sum()), scene=scene)


def _measure_cue(norm, yx, r_apparent, voxel_um, origin_um):
    """Mean normalised brightness inside half the apparent radius of each disc, and its standard error."""
    ny, nx = norm.shape
    y = origin_um[1] + voxel_um[1] * np.arange(ny)
    x = origin_um[2] + voxel_um[2] * np.arange(nx)
    out = np.full(len(yx), np.nan)
    sd = np.full(len(yx), np.inf)
    for k, ((cy, cx), r) in enumerate(zip(yx, r_apparent)):
        rr = 0.5 * r
        j0, j1 = np.searchsorted(y, [cy - rr, cy + rr])
        i0, i1 = np.searchsorted(x, [cx - rr, cx + rr])
        if j1 <= j0 or i1 <= i0:
            continue
        sub = norm[j0:j1, i0:i1]
        d2 = (y[j0:j1, None] - cy) ** 2 + (x[None, i0:i1] - cx) ** 2
        vals = sub[d2 < rr * rr]
        if len(vals) >= 3:
            out[k] = float(np.mean(vals))
            sd[k] = float(np.std(vals) / math.sqrt(len(vals)))
    out = np.where(np.isfinite(out), out, 0.0)
    return out, sd


def resolve_track_signs(positions: pd.DataFrame, radius_um: float, plane_um: float, *, tol_um: float = 1.0):
    """Signs of h for whole trajectories of a section sequence (positions already linked).

    A bead keeps its side of the plane along its trajectory.  Evidence, strongest first:

    1. the appearance cue of its taps (``sign_from == "cue"``);
    2. hard-sphere constraints with its neighbours in any tap (two beads whose
       discs are closer than 2R and whose |h| differ too little lie on
       opposite sides), propagated through the neighbour graph;
    3. compaction drift: beads sink over the taps, so |h| grows below the
       plane and shrinks above it (the sign of the slope of |h| against tap).

    Returns a copy of ``positions`` with ``z_um``, ``h_um``, ``above`` and
    ``sign_from`` ("cue", "geometry", "drift" or "default") set per trajectory.
    """
    from scipy.spatial import cKDTree

    pos = positions.copy()
    h_abs = pos["h_um"].abs()
    pid = pos["particle"].to_numpy()
    parts = np.unique(pid)
    index = {p: k for k, p in enumerate(parts)}
    cue_vote = np.zeros(len(parts))
    is_cue = (pos["sign_from"] == "cue").to_numpy()
    for p, a in zip(pid[is_cue], pos["above"].to_numpy()[is_cue]):
        cue_vote[index[p]] += 1.0 if a else -1.0
    drift_vote = np.zeros(len(parts))
    for p, g in pos.groupby("particle"):
        if len(g) >= 3 and np.ptp(g["tap"]) > 0:
            t = g["tap"].to_numpy(float)
            h = g["h_um"].abs().to_numpy()
            A = np.column_stack([np.ones_like(t), t - t.mean()])
            coef, res, *_ = np.linalg.lstsq(A, h, rcond=None)
            dof = len(t) - 2
            s2 = float(res[0]) / dof if len(res) and dof > 0 else np.nan
            se = math.sqrt(s2 / np.sum((t - t.mean()) ** 2)) if np.isfinite(s2) and s2 > 0 else np.inf
            drift_vote[index[p]] = -coef[1] / se if np.isfinite(se) and se > 0 else 0.0
    # must-differ edges between particles
    edges: dict[int, set[int]] = {}
    for tap, g in pos.groupby("tap"):
        yx = g[["y_um", "x_um"]].to_numpy()
        ha = g["h_um"].abs().to_numpy()
        ids = g["particle"].to_numpy()
        for i, j in cKDTree(yx).query_pairs(2 * radius_um):
            s = np.linalg.norm(yx[i] - yx[j])
            if abs(ha[i] - ha[j]) < math.sqrt(max(4 * radius_um**2 - s * s, 0.0)) - tol_um:
                a, b = index[ids[i]], index[ids[j]]
                edges.setdefault(a, set()).add(b)
                edges.setdefault(b, set()).add(a)
    colour = np.zeros(len(parts), int)
    source = np.array(["default"] * len(parts), dtype=object)
    seen = np.zeros(len(parts), bool)
    for start in range(len(parts)):
        if seen[start]:
            continue
        comp, rel, queue, consistent = [start], {start: 1}, [start], True
        seen[start] = True
        while queue:
            i = queue.pop()
            for j in edges.get(i, ()):
                if j not in rel:
                    rel[j] = -rel[i]
                    seen[j] = True
                    comp.append(j)
                    queue.append(j)
                elif rel[j] == rel[i]:
                    consistent = False
        if not consistent:  # contradictory constraints (noise): each bead on its own evidence
            for i in comp:
                v = 1e6 * cue_vote[i] + drift_vote[i]
                colour[i] = 1 if v >= 0 else -1
                source[i] = "cue" if cue_vote[i] else ("drift" if drift_vote[i] else "default")
            continue
        vote = sum(rel[i] * (1e6 * cue_vote[i] + drift_vote[i]) for i in comp)
        flip = 1 if vote >= 0 else -1
        any_cue = any(cue_vote[i] != 0 for i in comp)
        for i in comp:
            colour[i] = rel[i] * flip
            if cue_vote[i] != 0:
                source[i] = "cue"
            elif any_cue:
                source[i] = "geometry"
            elif vote != 0:
                source[i] = "drift"
    sgn = colour[[index[p] for p in pid]]
    pos["h_um"] = sgn * h_abs.to_numpy()
    pos["z_um"] = plane_um + pos["h_um"]
    pos["above"] = sgn > 0
    pos["sign_from"] = source[[index[p] for p in pid]]
    return pos
