"""The ISBI measures against a plain reference written from the challenge's definition, and small hand cases.

Pinned: alpha, beta, both Jaccard indices, the three distances, every count and the pairs themselves
(original track ids) on random small problems, against a brute force over every pairing of truth tracks
with found tracks or the dummy (Chenouard et al. 2014: gated distance min(|x - y|, eps), a missing point
costs eps, a pair no closer than the dummy is no pair); the strict gate (a point at exactly eps is no
true positive); taps missing from the found table; the optimal (not greedy) pairing; empty tables; the
id columns; the refusals of bad gates and NaN positions; :func:`track_distance` by hand.
"""

from __future__ import annotations

import math
from itertools import permutations

import numpy as np
import pandas as pd
import pytest

from tapjump.errors import ParameterError
from tapjump.validation.isbi import isbi_scores, track_distance

EPS = 150.0


def _table(points, col="particle"):
    """points: list of (track, tap, x) (y = z = 0) or (track, tap, x, y, z)."""
    rows = []
    for p in points:
        track, tap, x = p[:3]
        y, z = (p[3], p[4]) if len(p) == 5 else (0.0, 0.0)
        rows.append({"tap": tap, col: track, "x_um": float(x), "y_um": float(y), "z_um": float(z)})
    return pd.DataFrame(rows, columns=["tap", col, "x_um", "y_um", "z_um"])


# ---- the reference: the definition, written out --------------------------------------------------------

def _tracks_of(df, col="particle"):
    out = {}
    for r in df.itertuples(index=False):
        out.setdefault(getattr(r, col), {})[int(r.tap)] = np.array([r.x_um, r.y_um, r.z_um], float)
    return out


def _gated(a, b, eps):
    total = 0.0
    for tap in set(a) | set(b):
        total += min(float(np.sqrt(np.sum((a[tap] - b[tap]) ** 2))), eps) if tap in a and tap in b else eps
    return total


def _reference(truth, found, eps):
    T, F = _tracks_of(truth), _tracks_of(found)
    tids, fids = sorted(T), sorted(F)
    dummy = {a: eps * len(T[a]) for a in tids}
    dist = {(a, b): _gated(T[a], F[b], eps) for a in tids for b in fids}
    best, best_sets = math.inf, set()
    for perm in set(permutations(fids + [None] * len(tids), len(tids))):
        cost, real = 0.0, []
        for a, b in zip(tids, perm):
            if b is not None and dist[a, b] < dummy[a]:
                cost += dist[a, b]
                real.append((a, b))
            else:
                cost += dummy[a]
        if cost < best - 1e-9:
            best, best_sets = cost, {tuple(real)}
        elif cost <= best + 1e-9:
            best_sets.add(tuple(real))
    pairs = sorted(next(iter(best_sets)))
    tp = sum(int(np.sqrt(np.sum((T[a][t] - F[b][t]) ** 2)) < eps) for a, b in pairs for t in T[a] if t in F[b])
    n_t, n_f = sum(map(len, T.values())), sum(map(len, F.values()))
    used = {b for _, b in pairs}
    d0 = eps * n_t
    d_spur = eps * sum(len(F[b]) for b in fids if b not in used)
    n_spur = sum(b not in used for b in fids)
    return {"alpha": 1 - best / d0, "beta": (d0 - best) / (d0 + d_spur), "distance_um": best,
            "distance_dummy_um": d0, "distance_spurious_um": d_spur, "tp_points": tp, "fn_points": n_t - tp,
            "fp_points": n_f - tp, "jaccard_points": tp / (n_t + n_f - tp),
            "jaccard_tracks": len(pairs) / (len(tids) + n_spur), "n_truth_tracks": len(tids),
            "n_found_tracks": len(fids), "n_paired": len(pairs), "n_spurious": n_spur, "pairs": pairs,
            "unique": len(best_sets) == 1}


def _random_case(rng):
    """Truth tracks close together; found tracks are noisy pieces of them (points dropped, ids cut and
    joined, offsets near the gate) plus a random stray: many partial pairs, near misses and conflicts."""
    truth, pieces = [], []
    for k in range(int(rng.integers(1, 5))):
        taps = np.sort(rng.choice(6, size=rng.integers(2, 7), replace=False))
        start = rng.uniform(0, 250, 3)
        pts = [(3 + 7 * k, int(tap), *(start + rng.normal(0, 25, 3) * tap)) for tap in taps]
        truth += pts
        cut = int(rng.integers(0, len(pts) + 1))
        pieces += [pts[:cut], pts[cut:]]
    found, fid = [], 100
    order = rng.permutation(len(pieces))
    for a, b in zip(order[0::2], order[1::2] if len(order) > 1 else order[:0]):
        for piece in (pieces[a], pieces[b]) if rng.random() < 0.5 else (pieces[a],):
            for _, tap, *xyz in piece:
                if rng.random() < 0.85 and all(r[0] != fid or r[1] != tap for r in found):
                    found.append((fid, tap, *(np.array(xyz) + rng.normal(0, 55, 3))))
        fid += 3
    for tap in np.sort(rng.choice(6, size=rng.integers(1, 4), replace=False)):   # a stray track
        found.append((fid, int(tap), *rng.uniform(0, 400, 3)))
    return _table(truth), _table(found)


@pytest.mark.parametrize("seed", range(40))
def test_random_small_problems_match_the_brute_force_definition(seed):
    rng = np.random.default_rng(seed)
    truth, found = _random_case(rng)
    # shuffled rows and a non-default index must not matter
    found = found.sample(frac=1.0, random_state=seed).set_axis(np.arange(len(found)) * 3 + 11)
    s = isbi_scores(truth, found, gate_um=EPS)
    ref = _reference(truth, found, EPS)
    for name in ("alpha", "beta", "distance_um", "distance_dummy_um", "distance_spurious_um", "jaccard_points",
                 "jaccard_tracks"):
        assert getattr(s, name) == pytest.approx(ref[name], abs=1e-9), name
    for name in ("n_truth_tracks", "n_found_tracks"):
        assert getattr(s, name) == ref[name], name
    if ref["unique"]:   # co-optimal pairings may differ in the pairs they make (none of these seeds has one)
        assert sorted(zip(s.pairs.truth_track, s.pairs.found_track)) == ref["pairs"]
        for name in ("n_paired", "n_spurious", "tp_points", "fn_points", "fp_points"):
            assert getattr(s, name) == ref[name], name
    assert s.beta <= s.alpha + 1e-12


def test_the_random_problems_are_not_trivial():
    """The seeds above do exercise partial pairs, spurious tracks and unpaired truth (else the check is weak)."""
    seen = {"unpaired": 0, "spurious": 0, "partial": 0, "unique": 0}
    for seed in range(40):
        truth, found = _random_case(np.random.default_rng(seed))
        ref = _reference(truth, found, EPS)
        seen["unique"] += ref["unique"]
        seen["unpaired"] += ref["n_paired"] < ref["n_truth_tracks"]
        seen["spurious"] += ref["n_spurious"] > 0
        seen["partial"] += 0 < ref["alpha"] < 1
    assert seen["unique"] == 40 and min(seen.values()) >= 5, seen


def test_a_point_exactly_at_the_gate_is_no_true_positive():
    """At distance eps the gated distance is eps, the cost of a missing point: not a hit, not a gain."""
    truth = _table([(0, 0, 0.0), (0, 1, 0.0)])
    found = _table([(5, 0, 0.0), (5, 1, EPS)])       # exact at tap 0, exactly eps away at tap 1
    s = isbi_scores(truth, found, gate_um=EPS)
    assert (s.tp_points, s.fn_points, s.fp_points) == (1, 1, 1)
    assert s.distance_um == EPS and s.alpha == 0.5 and s.n_paired == 1
    # a track only ever exactly eps away is as far as the dummy: no pair, a spurious track
    s = isbi_scores(truth, _table([(5, 0, EPS), (5, 1, EPS)]), gate_um=EPS)
    assert s.n_paired == 0 and s.n_spurious == 1 and s.alpha == 0.0 and s.tp_points == 0


def test_taps_absent_from_the_found_table():
    """Found has nothing at taps 0 and 2 (the first and a middle tap of the truth): those points cost eps each."""
    truth = _table([(1, t, 10.0 * t) for t in range(4)] + [(2, t, 1000.0) for t in range(4)])
    found = _table([(8, t, 10.0 * t) for t in (1, 3)] + [(9, t, 1000.0) for t in (1, 3)])
    s = isbi_scores(truth, found, gate_um=EPS)
    assert s.distance_um == pytest.approx(4 * EPS) and s.alpha == pytest.approx(0.5) and s.beta == pytest.approx(0.5)
    assert (s.tp_points, s.fn_points, s.fp_points) == (4, 4, 0) and s.n_paired == 2
    # no tap in common at all: nothing is close, everything is missed and spurious
    s = isbi_scores(truth, found.assign(tap=found["tap"] + 10), gate_um=EPS)
    assert s.alpha == 0.0 and s.n_paired == 0 and s.n_spurious == 2 and s.jaccard_points == 0.0


def test_a_tap_where_nothing_is_close_comes_before_the_close_ones():
    """Tap 0 has found points, all far; taps 1-2 are exact: d = 2 eps (tap 0 of two tracks) of 6 eps."""
    truth = _table([(1, t, 0.0) for t in range(3)] + [(2, t, 1000.0) for t in range(3)])
    found = _table([(1, 0, 5000.0), (2, 0, 7000.0)] + [(1, t, 0.0) for t in (1, 2)] + [(2, t, 1000.0) for t in (1, 2)])
    s = isbi_scores(truth, found, gate_um=EPS)
    assert s.distance_um == pytest.approx(2 * EPS) and s.alpha == pytest.approx(2 / 3)
    assert (s.tp_points, s.fn_points, s.fp_points) == (4, 2, 2)


@pytest.mark.parametrize("scale", [1.0, 1 / 3000])
def test_the_pairing_is_optimal_not_greedy(scale):
    """Truth A (x = 0) and B (x = 1000), taps 0-3.  Found F1 is at A at tap 0 and at B at taps 1-3; F2 is at B
    at tap 0 and far away afterwards.  Candidates: A-F1 = 3 eps, B-F1 = eps, B-F2 = 3 eps (dummies 4 eps).
    The best pairing is B-F1 with A left to the dummy: d = 5 eps of 8, F2 spurious (4 eps).
    alpha = 3/8, beta = 3/12; TP 3 (B-F1 at taps 1-3), FN 5, FP 5; tracks: 1 / (1 + 1 + 1).
    The measures are scale-free: the same with every length (gate included) 3000 times smaller."""
    truth = _table([(0, t, 0.0) for t in range(4)] + [(1, t, 1000.0 * scale) for t in range(4)])
    found = _table([(11, 0, 0.0)] + [(11, t, 1000.0 * scale) for t in (1, 2, 3)] + [(12, 0, 1000.0 * scale)]
                   + [(12, t, 5000.0 * t * scale) for t in (1, 2, 3)])
    eps = EPS * scale
    s = isbi_scores(truth, found, gate_um=eps)
    assert s.distance_um == pytest.approx(5 * eps) and s.distance_dummy_um == pytest.approx(8 * eps)
    assert s.distance_spurious_um == pytest.approx(4 * eps)
    assert s.alpha == pytest.approx(3 / 8) and s.beta == pytest.approx(0.25)
    assert (s.tp_points, s.fn_points, s.fp_points) == (3, 5, 5)
    assert s.jaccard_points == pytest.approx(3 / 13) and s.jaccard_tracks == pytest.approx(1 / 3)
    assert (s.n_paired, s.n_spurious, s.n_truth_tracks, s.n_found_tracks) == (1, 1, 2, 2)
    assert list(zip(s.pairs.truth_track, s.pairs.found_track)) == [(1, 11)]


def test_point_jaccard_of_a_partial_track():
    """Truth 3 points; found 2, one on it and one beyond the gate: TP 1, FN 2, FP 1 -> 1/4; d = 0 + eps + eps."""
    truth = _table([(0, t, 0.0) for t in range(3)])
    found = _table([(1, 0, 0.0), (1, 1, 400.0)])
    s = isbi_scores(truth, found, gate_um=EPS)
    assert (s.tp_points, s.fn_points, s.fp_points) == (1, 2, 1) and s.jaccard_points == 0.25
    assert s.distance_um == pytest.approx(2 * EPS) and s.alpha == pytest.approx(1 / 3)


def test_one_truth_track_among_many_found():
    """The match is the last of four found tracks (ids 1-4, only 4 comes near)."""
    truth = _table([(0, t, 0.0) for t in range(3)])
    found = _table([(k, t, 1000.0 * k) for k in (1, 2, 3) for t in range(3)] + [(4, t, 10.0) for t in range(3)])
    s = isbi_scores(truth, found, gate_um=EPS)
    assert s.distance_um == pytest.approx(30.0) and s.n_paired == 1 and s.n_spurious == 3
    assert list(zip(s.pairs.truth_track, s.pairs.found_track)) == [(0, 4)]


def test_found_taps_beyond_the_truth():
    """A found point at tap 20, after every truth tap: a one-point spurious track."""
    truth = _table([(0, t, 0.0) for t in range(3)])
    found = _table([(5, t, 0.0) for t in range(3)] + [(6, 20, 0.0)])
    s = isbi_scores(truth, found, gate_um=EPS)
    assert s.alpha == 1.0 and s.beta == pytest.approx(3 / 4) and s.n_spurious == 1


def test_index_and_nullable_float_columns_do_not_matter():
    """Tables indexed by a column they also hold, and pandas' nullable Float64 coordinates (as some parquet
    readers give them): the same scores."""
    truth = _table([(0, t, 0.0) for t in range(3)] + [(1, t, 500.0) for t in range(3)])
    found = _table([(7, t, 20.0) for t in range(3)] + [(8, t, 530.0) for t in (0, 1)])
    want = isbi_scores(truth, found, gate_um=EPS)
    assert want.distance_um == pytest.approx(3 * 20.0 + 2 * 30.0 + EPS)
    s = isbi_scores(truth.set_index("tap", drop=False), found.set_index("tap", drop=False), gate_um=EPS)
    assert (s.distance_um, s.tp_points, s.n_paired) == (want.distance_um, want.tp_points, want.n_paired)
    nullable = {c: "Float64" for c in ("x_um", "y_um", "z_um")}
    s = isbi_scores(truth.astype(nullable), found.astype(nullable), gate_um=EPS)
    assert s.distance_um == pytest.approx(want.distance_um) and s.tp_points == want.tp_points
    assert track_distance(truth.astype(nullable).iloc[:3], found.astype(nullable).iloc[:3], EPS) == pytest.approx(60.0)


def test_point_jaccard_counts_the_spurious_points():
    """One exact 2-point track and a 2-point spurious one: TP 2, FN 0, FP 2 -> 2 / 4; beta = 2 / (2 + 2)."""
    truth = _table([(0, 0, 0.0), (0, 1, 0.0)])
    found = _table([(0, 0, 0.0), (0, 1, 0.0), (1, 0, 9000.0), (1, 1, 9000.0)])
    s = isbi_scores(truth, found, gate_um=EPS)
    assert s.jaccard_points == 0.5 and s.alpha == 1.0 and s.beta == 0.5 and s.jaccard_tracks == 0.5


def test_partial_distances_are_summed_per_point():
    """Offsets of 30 and 90 um at two taps, the third missing from found: d = 30 + 90 + eps of 3 eps."""
    truth = _table([(4, t, 0.0, 50.0, 70.0) for t in range(3)])
    found = _table([(9, 0, 0.0, 80.0, 70.0), (9, 1, 0.0, 50.0, -20.0)])    # 30 um in y, 90 um in z
    s = isbi_scores(truth, found, gate_um=EPS)
    assert s.distance_um == pytest.approx(30.0 + 90.0 + EPS)
    assert s.alpha == pytest.approx(1 - (120.0 + EPS) / (3 * EPS))
    assert (s.tp_points, s.fn_points, s.fp_points) == (2, 1, 0)
    assert track_distance(truth, found, EPS) == pytest.approx(120.0 + EPS)


def test_track_distance_by_hand():
    """Taps 0-3 of x, taps 1-4 of y: tap 0 and tap 4 cost the gate; tap 1 at 40 um; tap 2 beyond the gate; tap 3 exact."""
    x = _table([(0, 0, 0.0), (0, 1, 0.0), (0, 2, 0.0), (0, 3, 0.0)])
    y = _table([(1, 1, 0.0, 40.0, 0.0), (1, 2, 0.0, 0.0, 400.0), (1, 3, 0.0), (1, 4, 0.0)])
    assert track_distance(x, y, 100.0) == pytest.approx(100.0 + 40.0 + 100.0 + 0.0 + 100.0)
    assert track_distance(x, x, 100.0) == 0.0
    assert track_distance(x, y.iloc[:0], 100.0) == pytest.approx(400.0)


def test_empty_tables():
    truth = _table([(0, 0, 0.0), (0, 1, 0.0), (1, 0, 500.0)])
    found = _table([(3, 0, 0.0), (3, 1, 5.0), (4, 1, 800.0)])
    # no truth: alpha and beta are undefined, every found point and track is spurious
    s = isbi_scores(truth.iloc[:0], found, gate_um=EPS)
    assert math.isnan(s.alpha) and math.isnan(s.beta)
    assert s.jaccard_points == 0.0 and s.jaccard_tracks == 0.0
    assert (s.distance_um, s.distance_dummy_um, s.distance_spurious_um) == (0.0, 0.0, 3 * EPS)
    assert (s.n_truth_tracks, s.n_found_tracks, s.n_paired, s.n_spurious) == (0, 2, 0, 2)
    assert (s.tp_points, s.fn_points, s.fp_points) == (0, 0, 3) and len(s.pairs) == 0
    assert list(s.pairs.columns) == ["truth_track", "found_track"]
    # nothing at all: nothing is defined
    s = isbi_scores(truth.iloc[:0], found.iloc[:0], gate_um=EPS)
    assert all(math.isnan(v) for v in (s.alpha, s.beta, s.jaccard_points, s.jaccard_tracks))
    assert s.distance_spurious_um == 0.0 and (s.n_found_tracks, s.n_spurious, s.fp_points) == (0, 0, 0)
    # nothing found: every truth point is missed
    s = isbi_scores(truth, found.iloc[:0], gate_um=EPS)
    assert s.alpha == 0.0 and s.beta == 0.0 and s.jaccard_points == 0.0 and s.jaccard_tracks == 0.0
    assert (s.distance_um, s.distance_dummy_um, s.distance_spurious_um) == (3 * EPS, 3 * EPS, 0.0)
    assert (s.tp_points, s.fn_points, s.fp_points, s.n_found_tracks) == (0, 3, 0, 0)


def test_track_id_columns_and_ids_are_kept():
    """Named id columns; the pairs report the tables' own ids (not their ranks)."""
    truth = _table([(70, t, 0.0) for t in range(2)] + [(30, t, 600.0) for t in range(2)], col="cell")
    found = _table([(5, t, 600.0) for t in range(2)] + [(2, t, 0.0) for t in range(2)], col="track_id")
    s = isbi_scores(truth, found, gate_um=EPS, truth_track="cell", found_track="track_id")
    assert s.alpha == 1.0 and dict(zip(s.pairs.truth_track, s.pairs.found_track)) == {70: 2, 30: 5}
    with pytest.raises(ParameterError, match="lacks columns"):
        isbi_scores(truth, found, gate_um=EPS)                        # no 'particle' column


@pytest.mark.parametrize("gate", [-1.0, math.inf, math.nan])
def test_gates_that_are_not_positive_distances_are_refused(gate):
    t = _table([(0, 0, 0.0)])
    with pytest.raises(ParameterError, match="gate"):
        isbi_scores(t, t, gate_um=gate)


def test_nan_positions_are_refused():
    t = _table([(0, 0, 0.0), (0, 1, 0.0)])
    bad = t.copy()
    bad.loc[1, "y_um"] = np.nan
    with pytest.raises(ParameterError, match="the found table has NaN or infinite"):
        isbi_scores(t, bad, gate_um=EPS)
    with pytest.raises(ParameterError, match="the truth table has NaN or infinite"):
        isbi_scores(bad.assign(y_um=bad["y_um"].fillna(np.inf)), t, gate_um=EPS)
    with pytest.raises(ParameterError, match="the found table has a track at two positions in one tap"):
        isbi_scores(t, pd.concat([t, t]), gate_um=EPS)
    # the same track and tap at two different positions is refused too (not only an exact copy of a row)
    moved = t.assign(x_um=t["x_um"] + 50.0)
    with pytest.raises(ParameterError, match="the truth table has a track at two positions in one tap"):
        isbi_scores(pd.concat([t, moved]), t, gate_um=EPS)
    with pytest.raises(ParameterError, match="the truth table lacks columns"):
        isbi_scores(t.drop(columns="x_um"), t, gate_um=EPS)
    with pytest.raises(ParameterError, match="the found table lacks columns"):
        isbi_scores(t, t.drop(columns="tap"), gate_um=EPS)
