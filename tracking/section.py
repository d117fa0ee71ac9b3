"""Single-section mode: one horizontal section per tap, as in the paper's experiment.

A bead whose centre lies at height h from the section plane shows a dark disc
of apparent radius ``r = sqrt(R^2 - h^2)``.  Each disc is fitted with the same
blurred-sphere model as a stack (:mod:`tapjump.tracking.refine`), evaluated on the
plane only, with R fixed at the nominal radius, so the fit gives (y, x, |h|).

The sign of h (above or below the plane) is left open by the radius.  The rules
that decide it, strongest first, all physics:

1. **Appearance cue** (per tap, :func:`resolve_signs`).  The paper's lower-layer
   beads show a dark outline and a brighter centre, upper-layer beads are
   uniformly black.  The disc's inner part (inside 0.7 of its apparent radius)
   is left out of the fit and its mean normalised brightness measured; only the
   brightness above what axial blur alone gives a black bead counts (where the
   bead's pole lies within the PSF's axial extent of the plane, a fraction
   ``Phi(-(R - |h|) / sigma_z)`` of the PSF sees fluid).  A tap where fewer
   than 5 % of the discs are bright has no cue (switched off, or a matched index).
2. **Container floor** (per trajectory, :func:`resolve_track_signs`).  No bead
   centre lies below ``z_floor + R``: a disc with ``|h| > plane - z_floor - R``
   is above the plane.  The floor is not seen in a section; it comes from
   ``TrackConfig.z_floor_um`` or the sequence's ``z_floor_um``.
3. **Hard spheres** (per trajectory).  In every tap, two beads whose discs are
   closer than 2R are ``sqrt(s^2 + (|h_1| -+ |h_2|)^2)`` apart on the same /
   opposite sides; a distance below 2R is an overlap, which hard spheres do not
   have.  Floor and pair overlaps are weighed alike, as the log-likelihood that
   the measured overlap (with its propagated uncertainty) hides no true one,
   counted from contact (a pair measured exactly touching says nothing).  The
   assignment of signs violating the least of these is kept (a signed graph,
   solved from its maximum-weight spanning forest with single-bead and cluster
   flips), so one noisy constraint cannot poison a whole group of neighbours.
4. **Compaction drift** (per trajectory): beads sink, so |h| shrinks above the
   plane.  Only a tie-breaker: it decides the one global bit of a group of
   beads that nothing above reaches (without cue or floor every group has one
   such bit, and in a packing that does not sink it is a coin toss).

A bead keeps its side along its trajectory between the steps where it may have
crossed the plane: a jump (a step of 0.15 D or more) and any step where the
crossing move ``|h_1| + |h_2|`` is no larger than the bead's largest vertical
step between its jumps.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy import ndimage as ndi

from .config import TrackConfig
from .detect import find_container, fluid_levels, normalise, seed_beads
from .geometry import Geometry
from .locate import BEAD_COLUMNS, SceneInfo, TapResult, _visible_fraction
from .refine import image_noise, refine_stack

__all__ = ["locate_section", "resolve_signs", "SECTION_COLUMNS"]

SECTION_COLUMNS = BEAD_COLUMNS + ["h_um", "r_apparent_um", "above", "cue", "sign_from"]

#: parameters fitted in a section: z (= plane - h side chosen later), y, x, a, b0, by, bx (R and bz fixed)
_FREE = np.array([True, True, True, False, True, True, False, True, True])
_CUE_THRESHOLD = 0.2   # normalised brightness of the disc's centre above which the bead is below the plane
_INNER = 0.7
#: a hole in the dark mask is a cue (filled) only if at least this solid (area / convex hull area): a round
#: cue ~0.95-1; the gaps enclosed by three touching discs measured 0.62-0.71 (47 gaps of ~380 pixels in the
#: 44 sections of the section preset's validation sequences)
_CUE_SOLIDITY = 0.85
#: a drift t-statistic counts this many log-likelihood units: drift only breaks ties
_DRIFT_WEIGHT = 1e-6
_MAX_PASSES = 100   # local-search passes of _best_signs (each flips only what gains; it stops when none does)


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


def locate_section(image, geometry: Geometry, *, config: TrackConfig, prev: pd.DataFrame | None = None,
                   scene: SceneInfo | None = None) -> TapResult:
    """Find every bead cut by one horizontal section and its height from its apparent radius.

    Parameters
    ----------
    image : ndarray (Y, X)
        The section.
    geometry : Geometry
        Pixel size (dz unused), the origin (z: the height of the section plane; (y, x): the centre of
        pixel (0, 0)) and the nominal bead radius R, micrometres.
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
    voxel_um, origin_um, radius_um = geometry.voxel_um, geometry.origin_um, geometry.radius_um
    plane = float(origin_um[0])
    scene = scene or SceneInfo()
    if scene.container is None:
        scene.container = find_container(img, geometry)
    inside = geometry.replace(container=scene.container).inside(img.shape)
    lv = fluid_levels(img, inside=inside)
    norm = normalise(img, lv)
    if scene.noise is None:
        scene.noise = image_noise(img, lv.dark)
    psf = config.psf_sigma_um or (scene.psf_sigma_um if scene.psf_sigma_um != (0.0, 0.0)
                                  else (2 * voxel_um[2], voxel_um[2]))
    scene.psf_sigma_um = tuple(psf)
    # seeds: dark discs, their cue-brightened centres filled in -- only holes smaller than a bead's section
    # (the container's glass can ring the whole field, and filling every hole then made the field one disc)
    # and only round ones: the gap enclosed by three touching discs (a concave triangle, solidity 0.6-0.7) is
    # fluid, and filling it put a false bead there that pulled its neighbours by 5-8 um
    mask = norm < 0.5
    holes, n_holes = ndi.label(ndi.binary_fill_holes(mask) & ~mask)
    if n_holes:
        from skimage.measure import regionprops

        area = np.bincount(holes.ravel(), minlength=n_holes + 1) * float(voxel_um[1] * voxel_um[2])
        small = area < 0.8 * math.pi * radius_um**2
        small[0] = False
        for reg in regionprops(holes):
            if small[reg.label] and reg.solidity < _CUE_SOLIDITY:
                small[reg.label] = False
        mask = mask | small[holes]
    dark = mask
    filled = np.where(dark, 0.0, 1.0).astype(np.float32)
    seeds, peak = seed_beads(filled, geometry, min_fraction=0.15, inside=inside)
    mode = "cold"
    if len(seeds) == 0:
        return TapResult(pd.DataFrame(columns=SECTION_COLUMNS), mode, scene=scene)
    r_app = np.clip(peak, 0.05 * radius_um, 0.999 * radius_um)
    h0 = np.sqrt(radius_um**2 - r_app**2)
    centres = np.column_stack([plane + h0, seeds[:, 0], seeds[:, 1]])
    radii = np.full(len(seeds), float(radius_um))
    # the plane's fit: one slice at the plane, no wall in the model (the glass is kept out by the centre test below)
    plane_geometry = Geometry(_section_voxel(voxel_um), (plane, origin_um[1], origin_um[2]), radius_um,
                              psf_sigma_um=psf)
    res = refine_stack(img[None], centres, radii, plane_geometry, n_sweeps=config.n_sweeps, n_iter=config.n_iter,
                       levels=None, noise=scene.noise, free=_FREE, inner_exclusion=_INNER)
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
    # a uniformly black bead's disc is not black at its centre where the bead's pole lies within the PSF's
    # axial extent of the plane: that fraction of the PSF, Phi(-(R - |h|) / sigma_z), sees fluid.  Only the
    # brightness above it is the cue (caps with |h| > 0.96 R read 0.2-0.36 with the cue switched off)
    from scipy.special import ndtr

    cue = cue - ndtr(-(radius_um - h_abs) / max(float(psf[0]), 1e-6))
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


def _wall_cost(overlap_um, sigma_um):
    """-log of the probability that hard spheres (or a sphere and the floor) do not overlap.

    A measured overlap ``overlap_um`` (> 0: the surfaces interpenetrate) with a Gaussian error
    ``sigma_um`` is consistent with a true overlap <= 0 with probability Phi(-overlap / sigma); the cost is
    ~0 for a clear gap, log 2 at contact and ~(overlap / sigma)^2 / 2 for a clear overlap.
    """
    from scipy.special import log_ndtr

    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(np.isfinite(sigma_um) & (sigma_um > 0), -overlap_um / sigma_um, 0.0)
    return np.maximum(-(log_ndtr(np.minimum(z, 0.0)) + math.log(2.0)), 0.0)


def _robust_total(keys, values):
    """Per key: median over its taps times the number of taps (one tap's outlier cannot flip a sum)."""
    df = pd.DataFrame({"k": keys, "v": values})
    g = df.groupby("k")["v"]
    tot = g.median() * g.size()
    return tot.index.to_numpy(), tot.to_numpy()


def _pair_evidence(pos, index, radius_um, tol_um):
    """Hard-sphere evidence between trajectories: arrays (a, b, llr), llr = log L(opposite sides) - log L(same side).

    In every tap, two beads whose discs are closer than 2R and whose heights are |h_a|, |h_b| are
    ``sqrt(s^2 + (|h_a| - |h_b|)^2)`` apart if on the same side and ``sqrt(s^2 + (|h_a| + |h_b|)^2)`` if on
    opposite sides; each distance below 2R is an overlap, costed by :func:`_wall_cost` with the distance's
    uncertainty propagated from the fits' (sigma_x, sigma_y, sigma_h) plus ``tol_um`` in quadrature.
    """
    from scipy.spatial import cKDTree

    rows_a, rows_b, rows_l = [], [], []
    for _, g in pos.groupby("tap"):
        if len(g) < 2:
            continue
        yx = g[["y_um", "x_um"]].to_numpy(float)
        ha = g["h_um"].abs().to_numpy(float)
        sxy2 = 0.5 * (g["sigma_x_um"].to_numpy(float) ** 2 + g["sigma_y_um"].to_numpy(float) ** 2)
        sh2 = g["_sigma_h"].to_numpy(float) ** 2
        ids = g["_node"].to_numpy()
        pairs = cKDTree(yx).query_pairs(2 * radius_um, output_type="ndarray")
        if not len(pairs):
            continue
        i, j = pairs[:, 0], pairs[:, 1]
        s = np.linalg.norm(yx[i] - yx[j], axis=1)
        cost = []
        for dh in (ha[i] - ha[j], ha[i] + ha[j]):       # same side, opposite sides
            d = np.hypot(s, dh)
            var = ((s / d) ** 2 * (sxy2[i] + sxy2[j]) + (dh / d) ** 2 * (sh2[i] + sh2[j]) + tol_um**2)
            cost.append(_wall_cost(2 * radius_um - d, np.sqrt(var)))
        llr = cost[0] - cost[1]
        good = np.isfinite(llr) & (ids[i] != ids[j])
        a, b = np.minimum(ids[i], ids[j])[good], np.maximum(ids[i], ids[j])[good]
        rows_a.append(a), rows_b.append(b), rows_l.append(llr[good])
    if not rows_a:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    a, b, l = np.concatenate(rows_a), np.concatenate(rows_b), np.concatenate(rows_l)
    n = max(len(index), 1)
    keys, tot = _robust_total(a * n + b, l)
    return keys // n, keys % n, tot


def _floor_evidence(pos, index, radius_um, plane_um, z_floor_um, tol_um):
    """Per trajectory: log L(above) - log L(below) from the floor (no centre below z_floor + R)."""
    ha = pos["h_um"].abs().to_numpy(float)
    sh = np.sqrt(pos["_sigma_h"].to_numpy(float) ** 2 + tol_um**2)
    below_overlap = (z_floor_um + radius_um) - (plane_um - ha)   # > 0: below the plane, the bead would cut the floor
    cost = _wall_cost(below_overlap, sh)
    ok = np.isfinite(cost)
    ids = pos["_node"].to_numpy()
    keys, tot = _robust_total(ids[ok], cost[ok])
    out = np.zeros(len(index))
    out[keys] = tot
    return out


def _segments(pos, split_um):
    """Node id of every row: its trajectory, cut wherever the bead may have crossed the plane.

    A cut is made (1) at every step of ``split_um`` or more, measured on the same side of the plane
    (the shortest move that explains it, ``sqrt(dx^2 + dy^2 + (|h_2| - |h_1|)^2)``): a jumping bead may
    land on either side; (2) at every other step where crossing would take a vertical move
    ``|h_1| + |h_2|`` no larger than the largest vertical move ``| |h_{k+1}| - |h_k| |`` the bead makes
    between its jumps: for this bead, such a crossing is an ordinary step.
    """
    order = np.lexsort((pos["tap"].to_numpy(), pos["particle"].to_numpy()))
    p = pos["particle"].to_numpy()[order]
    y, x = pos["y_um"].to_numpy(float)[order], pos["x_um"].to_numpy(float)[order]
    ha = pos["h_um"].abs().to_numpy(float)[order]
    new = np.ones(len(p), bool)
    if len(p) > 1:
        same = p[1:] == p[:-1]
        step = np.sqrt(np.diff(y) ** 2 + np.diff(x) ** 2 + np.diff(ha) ** 2)
        jump = ~(step < split_um)
        # crossing the plane between two rows takes a vertical move of |h_1| + |h_2|; where the bead makes
        # vertical moves that large elsewhere along its trajectory (between its jumps), it may have crossed
        dh = np.abs(np.diff(ha))
        key = np.cumsum(np.concatenate([[True], ~same | jump]))[1:]     # runs of ordinary steps
        ordinary = same & ~jump
        fastest = np.zeros(key.max() + 1)
        np.maximum.at(fastest, key[ordinary], dh[ordinary])
        cross = ordinary & (ha[1:] + ha[:-1] <= fastest[key])
        new[1:] = ~same | jump | cross
    node = np.empty(len(p), int)
    node[order] = np.cumsum(new) - 1
    return node


def _drift_evidence(pos, index):
    """Per trajectory: t-statistic of the shrinking of |h| (beads sink: |h| shrinks above the plane)."""
    out = np.zeros(len(index))
    for p, g in pos.groupby("_node"):
        if len(g) >= 3 and np.ptp(g["tap"]) > 0:
            t = g["tap"].to_numpy(float)
            h = g["h_um"].abs().to_numpy()
            A = np.column_stack([np.ones_like(t), t - t.mean()])
            coef, res, *_ = np.linalg.lstsq(A, h, rcond=None)
            dof = len(t) - 2
            s2 = float(res[0]) / dof if len(res) and dof > 0 else np.nan
            se = math.sqrt(s2 / np.sum((t - t.mean()) ** 2)) if np.isfinite(s2) and s2 > 0 else np.inf
            out[p] = -coef[1] / se if np.isfinite(se) and se > 0 else 0.0
    return out


def _best_signs(n, a, b, w, u):
    """Signs s (+-1) that maximise sum_e w_e s_a s_b + sum_i u_i s_i (a signed graph with a field).

    The field is an edge to a ground node fixed at +1.  Start: the maximum-weight spanning forest
    (Kruskal on |w|), each tree coloured along its edges' signs from the ground (or from an arbitrary
    root, +1); then, until nothing gains, flip single beads and whole subtrees of that forest (a
    subtree is a cluster held together by its strongest constraints; flipping the tree of a component
    the ground does not reach is its global bit, decided by the field alone).
    """
    g = n
    ea = np.concatenate([a, np.flatnonzero(u)]).astype(int)
    eb = np.concatenate([b, np.full(np.count_nonzero(u), g)]).astype(int)
    ew = np.concatenate([w, u[u != 0]]).astype(float)
    keep = ew != 0
    ea, eb, ew = ea[keep], eb[keep], ew[keep]
    # Kruskal, strongest first
    parent = list(range(n + 1))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    adj: dict[int, list[tuple[int, float]]] = {}
    for k in np.argsort(-np.abs(ew), kind="stable"):
        ra, rb = find(ea[k]), find(eb[k])
        if ra != rb:
            parent[ra] = rb
            adj.setdefault(int(ea[k]), []).append((int(eb[k]), ew[k]))
            adj.setdefault(int(eb[k]), []).append((int(ea[k]), ew[k]))
    s = np.zeros(n + 1)
    tin = np.zeros(n + 1, int)
    tout = np.zeros(n + 1, int)
    tree_parent = np.full(n + 1, -1)
    clock = 0
    for root in [g] + list(range(n)):
        if s[root] != 0:
            continue
        s[root] = 1.0
        stack = [(root, iter(adj.get(root, ())))]
        tin[root] = clock
        clock += 1
        while stack:
            v, it = stack[-1]
            for c, wc in it:
                if s[c] == 0:
                    s[c] = s[v] * (1.0 if wc > 0 else -1.0)
                    tree_parent[c] = v
                    tin[c] = clock
                    clock += 1
                    stack.append((c, iter(adj.get(c, ()))))
                    break
            else:
                tout[v] = clock
                stack.pop()
    eps = 1e-12 * (np.abs(ew).sum() + 1.0)
    # edges at each bead, for its local field
    inc = np.concatenate([ea, eb])
    other = np.concatenate([eb, ea])
    wts = np.concatenate([ew, ew])
    order = np.argsort(inc, kind="stable")
    inc, other, wts = inc[order], other[order], wts[order]
    start = np.searchsorted(inc, np.arange(n + 2))
    for _ in range(_MAX_PASSES):
        improved = False
        for i in range(n):                                    # single beads
            k0, k1 = start[i], start[i + 1]
            if k1 > k0 and -2.0 * s[i] * float(np.dot(wts[k0:k1], s[other[k0:k1]])) > eps:
                s[i] = -s[i]
                improved = True
        for c in range(n):                                    # clusters: every subtree of the forest
            inside = (tin >= tin[c]) & (tin < tout[c])
            inside[g] = False
            cross = inside[ea] != inside[eb]
            if -2.0 * float(np.sum(ew[cross] * s[ea[cross]] * s[eb[cross]])) > eps:
                s[inside] = -s[inside]
                improved = True
        if not improved:
            break
    return s[:n].astype(int)


def resolve_track_signs(positions: pd.DataFrame, radius_um: float, plane_um: float, *,
                        z_floor_um: float | None = None, tol_um: float = 1.0,
                        split_um: float | None = None) -> pd.DataFrame:
    """Signs of h for whole trajectories of a section sequence (positions already linked).

    A bead keeps its side of the plane along its trajectory.  Evidence, strongest first:

    1. the appearance cue of its taps (``sign_from == "cue"``): a bead with cue votes takes their sign;
    2. the container floor (``z_floor_um``): no centre lies below ``z_floor_um + R``, so a bead with
       ``|h| > plane_um - z_floor_um - R`` is above the plane;
    3. hard-sphere constraints with its neighbours in every tap it shares with them (two beads closer
       than 2R in the plane cannot be on the side that makes them overlap), which carry the decided
       signs through the neighbour graph;
    4. compaction drift (beads sink, so |h| shrinks above the plane): a tie-breaker, it decides only
       the one global bit of a group of beads that nothing above reaches.

    Floor and neighbours are weighed as log-likelihoods of the same hard-wall model
    (:func:`_wall_cost`) and the assignment violating the least of them is kept
    (:func:`_best_signs`); a wrong constraint from one noisy pair no longer throws a whole
    group back onto its drift.

    Parameters
    ----------
    positions : DataFrame
        Linked section positions: ``tap, particle, y_um, x_um, h_um`` (only |h| is used),
        ``sigma_x_um, sigma_y_um, sigma_z_um`` (uncertainties of x, y and |h|, µm; NaN: unknown),
        ``above`` and ``sign_from`` (rows with ``sign_from == "cue"`` vote with ``above``).
    radius_um : float
        Bead radius R, µm.
    plane_um : float
        Height of the section plane in the image frame, µm.
    z_floor_um : float, optional
        Height of the container floor in the same frame, µm; None: unknown (no floor evidence).
    tol_um : float
        Spread of the contact distance not in the fit uncertainties (bead size tolerance, model
        error), added in quadrature to every distance's uncertainty, µm.
    split_um : float, optional
        A trajectory is cut where it steps by this much or more between two of its rows (a
        jumping bead may land on the other side of the plane); the pieces get their signs
        independently.  Default 0.3 R (0.15 D, where jumps start), µm.

    Returns
    -------
    DataFrame
        A copy of ``positions`` with ``z_um``, ``h_um``, ``above`` and ``sign_from`` ("cue",
        "floor", "geometry", "drift" or "default") set per trajectory.
    """
    if not (math.isfinite(radius_um) and radius_um > 0):
        raise ValueError(f"radius_um={radius_um!r} must be a positive number of micrometres")
    if not (math.isfinite(tol_um) and tol_um > 0):
        raise ValueError(f"tol_um={tol_um!r} must be a positive number of micrometres")
    split_um = 0.3 * radius_um if split_um is None else split_um
    if not (math.isfinite(split_um) and split_um > 0):
        raise ValueError(f"split_um={split_um!r} must be a positive number of micrometres")
    if z_floor_um is not None and not math.isfinite(z_floor_um):
        raise ValueError(f"z_floor_um={z_floor_um!r} must be a finite height in micrometres or None")
    need = {"tap", "particle", "y_um", "x_um", "h_um", "above", "sign_from"}
    missing = need - set(positions.columns)
    if missing:
        raise ValueError(f"resolve_track_signs needs the columns {sorted(missing)} in positions")
    pos = positions.copy()
    for c in ("sigma_x_um", "sigma_y_um", "sigma_z_um"):
        if c not in pos.columns:
            pos[c] = np.nan
    if len(pos) == 0:
        return pos
    h_abs = pos["h_um"].abs().to_numpy(float)
    # the unit that keeps one side of the plane: a trajectory between its jumps
    row = _segments(pos, split_um)
    n = int(row.max()) + 1
    pos["_node"] = row
    # |h| = sqrt(R^2 - r^2): a length error tol on R or on the apparent radius r is tol R / |h| in |h|
    with np.errstate(divide="ignore"):
        geo = np.minimum(radius_um * tol_um / np.maximum(h_abs, 1e-9), radius_um)
    pos["_sigma_h"] = np.hypot(np.nan_to_num(pos["sigma_z_um"].to_numpy(float), nan=radius_um), geo)
    index = range(n)
    cue_vote = np.zeros(n)
    is_cue = (pos["sign_from"] == "cue").to_numpy()
    np.add.at(cue_vote, row[is_cue], np.where(pos["above"].to_numpy(bool)[is_cue], 1.0, -1.0))
    fixed = cue_vote != 0
    a, b, llr = _pair_evidence(pos, index, radius_um, tol_um)
    w = -0.5 * llr                                    # + favours the same side, - opposite sides
    floor_llr = (np.zeros(n) if z_floor_um is None
                 else _floor_evidence(pos, index, radius_um, plane_um, float(z_floor_um), tol_um))
    drift = _drift_evidence(pos, index)
    # a drift t-statistic is worth _DRIFT_WEIGHT of a log-likelihood unit: it only breaks ties
    u = 0.5 * floor_llr + _DRIFT_WEIGHT * drift
    # beads fixed by their cue act on their neighbours as a field
    s_fix = np.where(cue_vote > 0, 1.0, -1.0)
    u = u.copy()
    for x, y in ((a, b), (b, a)):
        m = fixed[x] & ~fixed[y]
        np.add.at(u, y[m], w[m] * s_fix[x[m]])
    free = np.flatnonzero(~fixed)
    sub = {int(k): m for m, k in enumerate(free)}
    m_edge = ~fixed[a] & ~fixed[b]
    sa = np.array([sub[int(k)] for k in a[m_edge]], int)
    sb = np.array([sub[int(k)] for k in b[m_edge]], int)
    s_free = _best_signs(len(free), sa, sb, w[m_edge], u[free])
    colour = s_fix.astype(int)
    colour[free] = s_free
    # where each sign came from: the cue, the bead's own floor evidence, else what its group of
    # significantly constrained neighbours (|log-likelihood ratio| >= 1) holds
    source = np.array(["default"] * n, dtype=object)
    source[fixed] = "cue"
    own_floor = ~fixed & (np.abs(floor_llr) >= 1.0) & (np.sign(floor_llr) == colour)
    source[own_floor] = "floor"
    strong = np.abs(llr) >= 1.0
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    _, lab = connected_components(coo_matrix((np.ones(int(strong.sum())), (a[strong], b[strong])), shape=(n, n)),
                                  directed=False)
    anchored = np.zeros(lab.max() + 1, bool)
    np.logical_or.at(anchored, lab, fixed | own_floor)
    drifted = np.zeros(lab.max() + 1, bool)
    np.logical_or.at(drifted, lab, drift != 0)
    rest = source == "default"
    source[rest & anchored[lab]] = "geometry"
    source[rest & ~anchored[lab] & drifted[lab]] = "drift"
    sgn = colour[row]
    pos["h_um"] = sgn * h_abs
    pos["z_um"] = plane_um + pos["h_um"]
    pos["above"] = sgn > 0
    pos["sign_from"] = source[row]
    return pos.drop(columns=["_node", "_sigma_h"])
