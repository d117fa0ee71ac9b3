"""Score tracker output against the renderer's exact truth.

Matching is per tap by optimal assignment (Hungarian) with a gate of 0.5 R.
Detection is scored on the beads whose centre lies inside the imaged volume
with at least half of the bead visible (``visible >= 0.5``); found beads
matched to other truth beads (cut by the border) are neither hits nor false
positives.  Jumps follow docs/contracts.md (:mod:`tapjump.conventions`): a truth jump is a net displacement of at
least 0.25 D between consecutive images; truth displacements between 0.15 D
and 0.25 D are ambiguous and count neither as missed nor as false.
Whole trajectories are scored with the ISBI measures (:mod:`tapjump.validation.isbi`,
same gate) and, given the image model, localisation against the Cramer-Rao
bound of an isolated bead (:mod:`tapjump.validation.crb`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from tapjump.conventions import AMBIGUOUS_D, JUMP_D
from tapjump.errors import ParameterError

from .crb import crb_centre
from .isbi import isbi_scores

__all__ = ["match_tap", "score", "Score"]

AXES = ("x", "y", "z")


def match_tap(found: pd.DataFrame, truth: pd.DataFrame, gate_um: float,
              columns=("x_um", "y_um", "z_um")) -> tuple[np.ndarray, np.ndarray]:
    """Optimal one-to-one matching of found to true centres within ``gate_um``; returns index pairs.

    ``columns`` are the coordinates compared (single sections match on ``x_um, y_um``: a wrong sign of
    h moves z by 2|h| and is scored as a sign error, not as a missed bead)."""
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial import cKDTree

    if len(found) == 0 or len(truth) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    a = found[list(columns)].to_numpy(float)
    b = truth[list(columns)].to_numpy(float)
    tree = cKDTree(b)
    pairs = tree.query_ball_point(a, gate_um)
    rows, cols, dist = [], [], []
    for i, js in enumerate(pairs):
        for j in js:
            rows.append(i)
            cols.append(j)
            dist.append(np.linalg.norm(a[i] - b[j]))
    if not rows:
        return np.zeros(0, int), np.zeros(0, int)
    big = 10.0 * gate_um
    cost = np.full((len(a), len(b)), big)
    cost[rows, cols] = dist
    r, c = linear_sum_assignment(cost)
    ok = cost[r, c] < gate_um
    return r[ok], c[ok]


@dataclass
class Score:
    """Scores of one tracked sequence against its truth (lengths in µm unless named D)."""

    table: pd.DataFrame        # one row per metric: name, value, unit
    matches: pd.DataFrame      # matched pairs with errors and reported sigmas

    def value(self, name: str) -> float:
        return float(self.table.set_index("metric").loc[name, "value"])


def _ks_pixel_locking(found_frac, true_frac):
    import warnings

    from scipy.stats import ks_2samp

    if len(found_frac) < 5:
        return math.nan, math.nan
    with warnings.catch_warnings():
        # scipy falls back to the asymptotic p-value when the exact one does not converge, and says so:
        # the fallback is the answer wanted here (the warning would raise under pytest's warnings-as-errors)
        warnings.filterwarnings("ignore", "ks_2samp: Exact calculation unsuccessful", RuntimeWarning)
        res = ks_2samp(found_frac, true_frac)
    return float(res.statistic), float(res.pvalue)


def score(positions: pd.DataFrame, truth: pd.DataFrame, *, diameter_um: float, voxel_um, origin_um,
          jumps: pd.DataFrame | None = None, jump_D: float = JUMP_D, ambiguous_D: float = AMBIGUOUS_D,
          render_params=None, shape=None) -> Score:
    """Compare tracked positions (and the jump catalogue) with the truth table.

    Parameters
    ----------
    positions : DataFrame
        Tracker output (``tap, particle, x_um, y_um, z_um, sigma_*_um``).
    truth : DataFrame
        ``truth.parquet`` of a rendered sequence.
    diameter_um : float
        Bead diameter D.
    voxel_um, origin_um : tuple of 3 float
        Grid of the images (for the pixel-locking test).
    jumps : DataFrame, optional
        The jump catalogue; scored if given.
    jump_D, ambiguous_D : float
        Truth jump threshold and start of the ambiguous band, D.
    render_params : tapjump.simulation.render.RenderParams, optional
        The image model of the sequence (its ``render.json``); adds the
        Cramer-Rao bound of an isolated bead's centre ``crb_{z,y,x}_um`` (see
        :func:`tapjump.validation.crb.crb_centre`) and ``rmse_over_crb_{z,y,x}``.
    shape : tuple of 3 int, optional
        Image shape (Z, Y, X) of a stack: adds the scores against the distance of
        each true centre to the nearest face of the volume (:func:`add_face_scores`).

    Notes
    -----
    Metrics (``Score.table``): recall, precision, f1, n_truth_scored,
    n_found; rmse/bias/p95 per axis (um, and rmse in D); disp_rmse per axis
    (D); calib per axis and sigma quartile; ks_pixel_lock per axis (p);
    isbi_alpha, isbi_beta, isbi_jaccard (points), isbi_jaccard_tracks,
    isbi_tracks_truth/found/spurious (whole trajectories, gate 0.5 R, see
    :mod:`tapjump.validation.isbi`); crb and rmse_over_crb with ``render_params``;
    jump scores with ``jumps``; ``face_{out,0_05,05_1,whole}_{n,calib,rmse_D}`` and
    n_over_5sigma with ``shape``.  Single sections (``h_um`` in the positions,
    ``above`` in the truth) are matched on (x, y) and add section_n_band,
    section_abs_h_rmse_D, section_h_rmse_D and section_sign_right for the
    beads with |h| in [0.1 R, 0.9 R].

    Returns
    -------
    Score
    """
    R = 0.5 * diameter_um
    positions = positions.reset_index(drop=True)
    section = "h_um" in positions.columns and "above" in truth.columns
    cols = ("x_um", "y_um") if section else ("x_um", "y_um", "z_um")
    bad = ~np.isfinite(truth[list(cols)].to_numpy(float)).all(axis=1)
    if bad.any():
        raise ParameterError(f"truth: {int(bad.sum())} rows with a non-finite {'/'.join(cols)} (the first at tap "
                             f"{int(truth['tap'].to_numpy()[bad][0])}); a truth table needs every centre; drop or fix those rows")
    # a found row without a finite centre is no detection: neither matched nor false (as in the ISBI tables)
    finite_found = np.isfinite(positions[list(cols)].to_numpy(float)).all(axis=1)
    rows = []
    scored_truth = truth["visible"] >= 0.5
    tp = fn = fp = 0
    unscored_found = []   # index labels of found rows matched to truth beads that are not scored
    for tap, tr in truth.groupby("tap"):
        fo = positions[(positions["tap"] == tap).to_numpy() & finite_found]
        fi, ti = match_tap(fo, tr, 0.5 * R, cols)
        matched_t = np.zeros(len(tr), bool)
        matched_t[ti] = True
        matched_f = np.zeros(len(fo), bool)
        matched_f[fi] = True
        sc = scored_truth.loc[tr.index].to_numpy()
        tp += int((matched_t & sc).sum())
        fn += int((~matched_t & sc).sum())
        fp += int((~matched_f).sum())
        unscored_found.extend(fo.index[fi[~sc[ti]]].tolist())
        for a, b in zip(fi, ti):
            f, t = fo.iloc[a], tr.iloc[b]
            row = {"tap": tap, "particle": int(f["particle"]), "truth_particle": int(t["particle"]),
                   "scored": bool(sc[b])}
            for ax in AXES:
                row[f"e{ax}_um"] = float(f[f"{ax}_um"] - t[f"{ax}_um"])
                row[f"sigma_{ax}_um"] = float(f.get(f"sigma_{ax}_um", np.nan))
                row[f"true_{ax}_um"] = float(t[f"{ax}_um"])
                row[f"{ax}_um"] = float(f[f"{ax}_um"])
            if section:
                row["h_um"] = float(f["h_um"])
                row["true_h_um"] = float(t["z_um"] - (f["z_um"] - f["h_um"]))   # the plane: z - h of the found row
            rows.append(row)
    m = pd.DataFrame(rows)
    out = []

    def add(name, value, unit=""):
        out.append({"metric": name, "value": float(value), "unit": unit})

    recall = tp / (tp + fn) if tp + fn else math.nan
    precision = tp / (tp + fp) if tp + fp else math.nan
    add("recall", recall)
    add("precision", precision)
    add("f1", 2 * recall * precision / (recall + precision) if recall + precision else math.nan)
    add("n_truth_scored", tp + fn)
    add("n_found", len(positions))
    ms = m[m["scored"]] if len(m) else m
    for ax in AXES:
        e = ms[f"e{ax}_um"].to_numpy() if len(ms) else np.array([])
        add(f"rmse_{ax}", np.sqrt(np.mean(e**2)) if len(e) else math.nan, "um")
        add(f"rmse_{ax}_D", np.sqrt(np.mean(e**2)) / diameter_um if len(e) else math.nan, "D")
        add(f"bias_{ax}", np.mean(e) if len(e) else math.nan, "um")
        add(f"p95_abs_{ax}", np.percentile(np.abs(e), 95) if len(e) else math.nan, "um")
    # displacement error between consecutive taps (same true particle, matched in both)
    if len(ms):
        d = ms.sort_values(["truth_particle", "tap"])
        taps = np.sort(truth["tap"].unique())
        d["frame"] = np.searchsorted(taps, d["tap"].to_numpy())
        same = (d["truth_particle"].to_numpy()[1:] == d["truth_particle"].to_numpy()[:-1]) & \
               (np.diff(d["frame"].to_numpy()) == 1)
        for ax in AXES:
            e = d[f"e{ax}_um"].to_numpy()
            de = (e[1:] - e[:-1])[same]
            add(f"disp_rmse_{ax}_D", np.sqrt(np.mean(de**2)) / diameter_um if len(de) else math.nan, "D")
        # uncertainty calibration: spread of error / sigma in each quartile of sigma
        for ax in AXES:
            s = ms[f"sigma_{ax}_um"].to_numpy()
            e = ms[f"e{ax}_um"].to_numpy()
            okk = np.isfinite(s) & (s > 0)
            if okk.sum() >= 8:
                q = np.quantile(s[okk], [0, 0.25, 0.5, 0.75, 1.0])
                for k in range(4):
                    sel = okk & (s >= q[k]) & (s <= q[k + 1])
                    add(f"calib_{ax}_q{k + 1}", np.std(e[sel] / s[sel]) if sel.sum() > 2 else math.nan)
        # pixel locking: fractional voxel positions of found vs true centres
        for k, ax in enumerate(("z", "y", "x")):
            vox, org = voxel_um[k], origin_um[k]
            ff = ((ms[f"{ax}_um"].to_numpy() - org) / vox) % 1.0
            tf = ((ms[f"true_{ax}_um"].to_numpy() - org) / vox) % 1.0
            stat, p = _ks_pixel_locking(ff, tf)
            add(f"ks_pixel_lock_{ax}_p", p)
    if section and len(ms):
        add_section_scores(add, ms, R, diameter_um)
    add_isbi_scores(add, positions, truth[scored_truth], unscored_found, 0.5 * R)
    if render_params is not None and not section:   # the bound is computed for stacks
        add_crb(add, render_params, ms)
    if shape is not None and not section and len(m):
        add_face_scores(add, m, R, voxel_um, origin_um, shape, diameter_um)
    if jumps is not None:
        add_jump_scores(add, positions, truth, jumps, m, jump_D, ambiguous_D)
    return Score(pd.DataFrame(out), m)


def add_section_scores(add, ms, R, diameter_um):
    """Single sections: height and sign of the beads with |h| in [0.1 R, 0.9 R] (the band of docs/sections.md)."""
    h, ht = ms["h_um"].to_numpy(), ms["true_h_um"].to_numpy()
    band = (np.abs(ht) >= 0.1 * R) & (np.abs(ht) <= 0.9 * R)
    add("section_n_band", int(band.sum()))
    if band.any():
        e_abs = np.abs(h[band]) - np.abs(ht[band])
        add("section_abs_h_rmse_D", np.sqrt(np.mean(e_abs**2)) / diameter_um, "D")
        add("section_h_rmse_D", np.sqrt(np.mean((h[band] - ht[band]) ** 2)) / diameter_um, "D")
        add("section_sign_right", float(np.mean(np.sign(h[band]) == np.sign(ht[band]))))


def add_isbi_scores(add, positions, scored_truth, unscored_found, gate_um):
    """ISBI alpha, beta and Jaccard (points and tracks) of whole trajectories, gate ``gate_um``.

    Truth tracks are the scored truth beads (one track per particle and
    periodic copy); found positions matched in their tap to a bead that is
    not scored are left out, as in recall and precision.
    """

    t = scored_truth
    key = t["particle"].to_numpy(np.int64)
    if "copy" in t.columns:
        key = key * 1000 + t["copy"].to_numpy(np.int64)
    t = pd.DataFrame({"tap": t["tap"].to_numpy(), "particle": key, "x_um": t["x_um"].to_numpy(float),
                      "y_um": t["y_um"].to_numpy(float), "z_um": t["z_um"].to_numpy(float)})
    f = positions.drop(index=unscored_found)
    f = f[np.isfinite(f[["x_um", "y_um", "z_um"]].to_numpy(float)).all(axis=1)][["tap", "particle", "x_um", "y_um",
                                                                                  "z_um"]].copy()
    dup = f.duplicated(["tap", "particle"]).to_numpy()
    if dup.any():   # one id twice in a tap (a linking fault): each extra row is a track of its own
        top = int(f["particle"].max()) + 1 if len(f) else 0
        f.loc[dup, "particle"] = top + np.arange(int(dup.sum()))
    s = isbi_scores(t, f, gate_um=gate_um)
    add("isbi_alpha", s.alpha)
    add("isbi_beta", s.beta)
    add("isbi_jaccard", s.jaccard_points)
    add("isbi_jaccard_tracks", s.jaccard_tracks)
    add("isbi_tracks_truth", s.n_truth_tracks)
    add("isbi_tracks_found", s.n_found_tracks)
    add("isbi_tracks_spurious", s.n_spurious)


#: bins of :func:`add_face_scores`: distance of the true centre to the nearest face, in R (< 0: outside)
FACE_BINS = (("out", -np.inf, 0.0), ("0_05", 0.0, 0.5), ("05_1", 0.5, 1.0), ("whole", 1.0, np.inf))


def face_distance_R(centres_zyx, R, voxel_um, origin_um, shape) -> np.ndarray:
    """Signed distance of each centre to the nearest face of the imaged box, in R (negative outside).

    The box is the tracker's (:meth:`tapjump.tracking.geometry.Geometry.bounds`): half a voxel beyond the
    first and last voxel centres of every axis.
    """
    from tapjump.tracking.geometry import Geometry

    c = np.asarray(centres_zyx, float).reshape(-1, 3)
    lo, hi = Geometry(voxel_um, origin_um).bounds(shape)
    return np.minimum(c - lo, hi - c).min(axis=1) / R


def add_face_scores(add, m, R, voxel_um, origin_um, shape, diameter_um):
    """Accuracy and calibration against the distance of the true centre to the nearest face.

    Every matched bead counts here, the beads cut by a face (and those whose centre lies outside the
    volume, which detection does not score) included: ``face_{bin}_n``, ``face_{bin}_calib`` (the root mean square
    of error / sigma over the three axes together: 1 when the reported sigmas are right, bias included),
    ``face_{bin}_rmse_D`` (over the three axes) for the bins of :data:`FACE_BINS`, and
    ``n_over_5sigma``, the matched beads with an error above 5 sigma along some axis.
    """
    t = m[["true_z_um", "true_y_um", "true_x_um"]].to_numpy(float)
    d = face_distance_R(t, R, voxel_um, origin_um, shape)
    e = m[["ez_um", "ey_um", "ex_um"]].to_numpy(float)
    sg = m[["sigma_z_um", "sigma_y_um", "sigma_x_um"]].to_numpy(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        nrm = np.where(np.isfinite(sg) & (sg > 0), e / sg, np.nan)
    for name, a, b in FACE_BINS:
        sel = (d >= a) & (d < b)
        add(f"face_{name}_n", int(sel.sum()))
        z = nrm[sel].ravel()
        z = z[np.isfinite(z)]
        add(f"face_{name}_calib", float(np.sqrt(np.mean(z**2))) if len(z) > 2 else math.nan)
        add(f"face_{name}_rmse_D", float(np.sqrt(np.mean(e[sel] ** 2))) / diameter_um if sel.any() else math.nan,
            "D")
    add("n_over_5sigma", int(np.sum(np.nan_to_num(np.abs(nrm), nan=0.0).max(axis=1) > 5.0)))


def add_crb(add, render_params, ms):
    """Cramer-Rao bound of an isolated bead's centre under the render model, and the RMSE over it."""

    crb = crb_centre(render_params)
    for k, ax in enumerate(("z", "y", "x")):
        add(f"crb_{ax}_um", crb[k], "um")
    for k, ax in enumerate(("z", "y", "x")):
        e = ms[f"e{ax}_um"].to_numpy() if len(ms) else np.array([])
        add(f"rmse_over_crb_{ax}", np.sqrt(np.mean(e**2)) / crb[k] if len(e) and crb[k] > 0 else math.nan)


def add_jump_scores(add, positions, truth, jumps, matches, jump_D, ambiguous_D):
    """Jump recall and precision; a found jump matches a truth jump of the same bead at the same tap."""
    tj = truth[truth["d_D"] >= jump_D]
    amb = truth[(truth["d_D"] >= ambiguous_D) & (truth["d_D"] < jump_D)]
    key = {(int(r.tap), int(r.particle)): int(r.truth_particle) for r in matches.itertuples()}
    found_truth = set()
    false = 0
    for r in jumps.itertuples():
        tpart = key.get((int(r.tap), int(r.particle)))
        if tpart is None:
            false += 1
            continue
        if ((tj["tap"] == r.tap) & (tj["particle"] == tpart)).any():
            found_truth.add((int(r.tap), tpart))
        elif ((amb["tap"] == r.tap) & (amb["particle"] == tpart)).any():
            continue  # ambiguous: neither found nor false
        else:
            false += 1
    scored = tj[tj["visible"] >= 0.5]
    n_true = len(scored)
    hit = sum((int(t), int(p)) in found_truth for t, p in zip(scored["tap"], scored["particle"]))
    add("jumps_true", n_true)
    add("jumps_found", len(jumps))
    add("jump_recall", hit / n_true if n_true else math.nan)
    add("jump_precision", len(found_truth) / (len(found_truth) + false) if (len(found_truth) + false) else math.nan)
    add("jumps_false", false)
