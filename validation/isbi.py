"""The ISBI particle-tracking measures for whole trajectories (alpha, beta, Jaccard).

Chenouard et al., "Objective comparison of particle tracking methods",
Nat. Methods 11, 281 (2014).  Every ground-truth track is paired with one
estimated track or with a dummy (empty) track, by the optimal assignment that
minimises the summed track distance.  The distance between two tracks is the
sum over the taps where either exists of the gated Euclidean distance
``min(|x - y|, eps)``; a position missing from one of the two counts as
``eps``.  So a truth track of n points is at distance ``n eps`` from the
dummy, and a pair is only worth making when the tracks come within ``eps`` of
each other at some tap.  With d(X, Y*) the distance of the optimal pairing,
d(X, 0) = eps * (truth points) and d(Ybar, 0) = eps * (points of the
estimated tracks left unpaired, the spurious tracks):

* ``alpha = 1 - d(X, Y*) / d(X, 0)`` (0: nothing found, 1: perfect),
* ``beta = (d(X, 0) - d(X, Y*)) / (d(X, 0) + d(Ybar, 0))`` (alpha penalised
  for spurious tracks; beta <= alpha),
* Jaccard of the points, ``TP / (TP + FN + FP)``, TP the positions of paired
  tracks within ``eps`` of each other at the same tap, FN the other truth
  positions and FP the other estimated positions (spurious tracks included),
* Jaccard of the tracks, ``TP / (TP + FN + FP)`` with TP the truth tracks
  paired with an estimated one, FN those paired with the dummy and FP the
  estimated tracks left unpaired.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from tapjump.errors import ParameterError

__all__ = ["IsbiScores", "isbi_scores", "track_distance"]

_XYZ = ["x_um", "y_um", "z_um"]


@dataclass(frozen=True)
class IsbiScores:
    """ISBI measures of one tracking against its truth (see the module notes).

    Attributes
    ----------
    alpha, beta : float
        Track-pairing scores in [0, 1] (NaN without truth points).
    jaccard_points, jaccard_tracks : float
        Jaccard similarity of the positions and of the tracks.
    distance_um, distance_dummy_um, distance_spurious_um : float
        d(X, Y*), d(X, 0) and d(Ybar, 0), micrometres.
    n_truth_tracks, n_found_tracks, n_paired, n_spurious : int
        Track counts (paired: truth tracks paired with an estimated track).
    tp_points, fn_points, fp_points : int
        Position counts of the point Jaccard.
    pairs : pandas.DataFrame
        ``truth_track, found_track`` of the pairs made (dummies left out).
    """

    alpha: float
    beta: float
    jaccard_points: float
    jaccard_tracks: float
    distance_um: float
    distance_dummy_um: float
    distance_spurious_um: float
    n_truth_tracks: int
    n_found_tracks: int
    n_paired: int
    n_spurious: int
    tp_points: int
    fn_points: int
    fp_points: int
    pairs: pd.DataFrame


def _check(df: pd.DataFrame, name: str, track_col: str) -> pd.DataFrame:
    need = ["tap", track_col] + _XYZ
    missing = [c for c in need if c not in df.columns]
    if missing:
        raise ParameterError(f"the {name} table lacks columns {missing}; give tap, {track_col}, x_um, y_um, z_um")
    out = df[need].rename(columns={track_col: "track"}).reset_index(drop=True)
    if out.duplicated(["tap", "track"]).any():
        raise ParameterError(f"the {name} table has a track at two positions in one tap; give one row per "
                             "track and tap (periodic copies of one bead are separate tracks)")
    if not np.isfinite(out[_XYZ].to_numpy(float)).all():
        raise ParameterError(f"the {name} table has NaN or infinite positions; drop those rows first")
    return out


def _close_pairs(truth: pd.DataFrame, found: pd.DataFrame, gate_um: float) -> pd.DataFrame:
    """Every (truth point, found point) of one tap closer than the gate: tap, t_track, f_track, dist."""
    from scipy.spatial import cKDTree

    out = []
    fgroups = dict(tuple(found.groupby("tap", sort=False)))
    for tap, tg in truth.groupby("tap", sort=False):
        fg = fgroups.get(tap)
        if fg is None or len(fg) == 0:
            continue
        a = tg[_XYZ].to_numpy(float)
        b = fg[_XYZ].to_numpy(float)
        sd = cKDTree(a).sparse_distance_matrix(cKDTree(b), gate_um, output_type="ndarray")
        sd = sd[sd["v"] < gate_um]
        if len(sd) == 0:
            continue
        out.append(pd.DataFrame({"tap": tap, "t_track": tg["track"].to_numpy()[sd["i"]],
                                 "f_track": fg["track"].to_numpy()[sd["j"]], "dist": sd["v"]}))
    if out:
        return pd.concat(out, ignore_index=True)
    return pd.DataFrame({"tap": [], "t_track": [], "f_track": [], "dist": []})


def _common_taps(t_tap, t_inv, n_x, f_tap, f_inv, n_y, ci, cj) -> np.ndarray:
    """Number of taps where both truth track ci[k] and found track cj[k] have a position."""
    from scipy.sparse import csr_matrix

    taps, inv = np.unique(np.concatenate([t_tap, f_tap]), return_inverse=True)
    ti, fi = inv[:len(t_tap)], inv[len(t_tap):]
    T = csr_matrix((np.ones(len(ti)), (t_inv, ti)), shape=(n_x, len(taps)))
    F = csr_matrix((np.ones(len(fi)), (f_inv, fi)), shape=(max(n_y, 1), len(taps)))
    both = (T @ F.T).tocsr()
    return np.asarray(both[ci, cj]).ravel()


def _assign(n_x, n_y, ci, cj, pair_cost, dummy):
    """Optimal pairing of truth tracks with found tracks or their own dummy; returns (rows, cols, costs) of pairs.

    Only candidate pairs cheaper than the truth track's dummy can be in an
    optimal pairing; they split into connected groups (a truth and a found
    track in the same group when a chain of candidates links them), each
    solved on its own dense matrix of found tracks plus one dummy per row.
    """
    from scipy.optimize import linear_sum_assignment
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    keep = pair_cost < dummy[ci]
    ci, cj, pc = ci[keep], cj[keep], pair_cost[keep]
    empty = np.zeros(0, np.int64)
    if len(ci) == 0:
        return empty, empty, np.zeros(0)
    n = n_x + n_y
    graph = coo_matrix((np.ones(len(ci)), (ci, n_x + cj)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    edge_label = label[ci]
    order = np.argsort(edge_label, kind="stable")
    bounds = np.flatnonzero(np.diff(edge_label[order])) + 1
    out_r, out_c, out_cost = [], [], []
    for grp in np.split(order, bounds):
        r_ids, r_loc = np.unique(ci[grp], return_inverse=True)
        c_ids, c_loc = np.unique(cj[grp], return_inverse=True)
        nr, nc = len(r_ids), len(c_ids)
        big = float(dummy[r_ids].max()) * 4.0 + 1.0
        cost = np.full((nr, nc + nr), big)
        cost[:, nc:][np.arange(nr), np.arange(nr)] = dummy[r_ids]
        cost[r_loc, c_loc] = pc[grp]
        rr, cc = linear_sum_assignment(cost)
        real = cc < nc
        real[real] = cost[rr[real], cc[real]] < dummy[r_ids[rr[real]]]   # ties go to the dummy
        out_r.append(r_ids[rr[real]])
        out_c.append(c_ids[cc[real]])
        out_cost.append(cost[rr[real], cc[real]])
    return np.concatenate(out_r), np.concatenate(out_c), np.concatenate(out_cost)


def track_distance(x: pd.DataFrame, y: pd.DataFrame, gate_um: float) -> float:
    """Gated distance between two single tracks (``tap, x_um, y_um, z_um``), micrometres.

    The sum over the taps where either track exists of ``min(|x - y|, gate)``,
    a tap where only one exists counting ``gate``.
    """
    a = x.set_index("tap")[_XYZ]
    b = y.set_index("tap")[_XYZ]
    taps = a.index.union(b.index)
    total = 0.0
    for t in taps:
        if t in a.index and t in b.index:
            total += min(float(np.linalg.norm(a.loc[t].to_numpy(float) - b.loc[t].to_numpy(float))), gate_um)
        else:
            total += gate_um
    return total


def isbi_scores(truth: pd.DataFrame, found: pd.DataFrame, *, gate_um: float, truth_track: str = "particle",
                found_track: str = "particle") -> IsbiScores:
    """Pair whole trajectories optimally and compute alpha, beta and the Jaccard indices.

    Parameters
    ----------
    truth, found : pandas.DataFrame
        One row per track and tap: ``tap``, the track id column and
        ``x_um, y_um, z_um`` (micrometres).
    gate_um : float
        The gate eps, micrometres (tapjump scores with 0.5 R).
    truth_track, found_track : str
        Names of the track id columns.

    Returns
    -------
    IsbiScores

    Notes
    -----
    A pair's distance is ``eps |union of their taps| - sum (eps - |x_t - y_t|)``
    over the taps t where the two are within eps (a tap where they are
    farther apart, or where one is absent, costs eps either way), so only
    pairs that come within the gate somewhere are candidates; the others
    are never better than the dummy.  The assignment (scipy's
    ``linear_sum_assignment``) runs on the truth tracks against the found
    tracks plus one dummy per truth track, separately on each connected
    group of candidate pairs (the problem splits exactly; thousands of
    tracks stay cheap).
    """
    if not (math.isfinite(gate_um) and gate_um > 0):
        raise ParameterError(f"gate_um = {gate_um!r}: the gate must be a positive distance in um (0.5 R)")
    t = _check(truth, "truth", truth_track)
    f = _check(found, "found", found_track)
    eps = float(gate_um)
    t_ids, t_inv = np.unique(t["track"].to_numpy(), return_inverse=True)
    f_ids, f_inv = np.unique(f["track"].to_numpy(), return_inverse=True)
    nt = np.bincount(t_inv, minlength=len(t_ids)).astype(float)
    nf = np.bincount(f_inv, minlength=len(f_ids)).astype(float)
    n_x, n_y = len(t_ids), len(f_ids)
    d_dummy = eps * float(nt.sum())
    close = _close_pairs(t.assign(track=t_inv), f.assign(track=f_inv), eps)
    pairs_out = pd.DataFrame({"truth_track": t_ids[:0], "found_track": f_ids[:0]})
    if n_x == 0:
        return IsbiScores(math.nan, math.nan, 0.0 if len(f) else math.nan, 0.0 if n_y else math.nan,
                          0.0, 0.0, eps * float(nf.sum()), 0, n_y, 0, n_y, 0, 0, int(len(f)), pairs_out)
    ti = close["t_track"].to_numpy(np.int64)
    fi = close["f_track"].to_numpy(np.int64)
    ny1 = max(n_y, 1)
    ukey, kinv = np.unique(ti * ny1 + fi, return_inverse=True)
    gains = np.bincount(kinv, weights=eps - close["dist"].to_numpy(float))   # sum of (eps - dist) per pair
    hits = np.bincount(kinv).astype(np.int64)
    ci, cj = ukey // ny1, ukey % ny1
    common = _common_taps(t["tap"].to_numpy(), t_inv, n_x, f["tap"].to_numpy(), f_inv, n_y, ci, cj)
    dummy = eps * nt
    pair_cost = eps * (nt[ci] + nf[cj] - common) - gains
    paired_t, paired_f, paired_cost = _assign(n_x, n_y, ci, cj, pair_cost, dummy)
    unpaired = np.ones(n_x, bool)
    unpaired[paired_t] = False
    d_pair = float(paired_cost.sum() + dummy[unpaired].sum())
    lookup = dict(zip(zip(ci.tolist(), cj.tolist()), hits.tolist()))
    tp = int(sum(lookup.get((a, b), 0) for a, b in zip(paired_t.tolist(), paired_f.tolist())))
    spurious = np.ones(n_y, bool)
    spurious[paired_f] = False
    d_spur = eps * float(nf[spurious].sum())
    n_pts_t, n_pts_f = int(nt.sum()), int(nf.sum())
    fn, fp = n_pts_t - tp, n_pts_f - tp
    alpha = 1.0 - d_pair / d_dummy
    beta = (d_dummy - d_pair) / (d_dummy + d_spur)
    n_pair = int(len(paired_t))
    jac_t = n_pair / (n_pair + (n_x - n_pair) + int(spurious.sum()))
    jac_p = tp / (tp + fn + fp) if tp + fn + fp else math.nan
    pairs_out = pd.DataFrame({"truth_track": t_ids[paired_t], "found_track": f_ids[paired_f]})
    return IsbiScores(float(alpha), float(beta), float(jac_p), float(jac_t), d_pair, d_dummy, d_spur, n_x, n_y,
                      n_pair, int(spurious.sum()), tp, fn, fp, pairs_out)
