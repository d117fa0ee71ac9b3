"""The ISBI track measures (alpha, beta, Jaccard) on exact truth and on perturbations with hand-computed answers."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tapjump.errors import ParameterError
from tapjump.validation.isbi import isbi_scores, track_distance

EPS = 150.0   # the gate, um (0.5 R for D = 600 um)


def _tracks(n_tracks=2, taps=3, sep=1000.0):
    """Straight tracks far apart (sep >> eps), moving 5 um per tap."""
    rows = []
    for p in range(n_tracks):
        for t in range(taps):
            rows.append({"tap": t, "particle": p, "x_um": p * sep + 5.0 * t, "y_um": 100.0, "z_um": 300.0})
    return pd.DataFrame(rows)


def test_exact_truth_is_perfect():
    t = _tracks(5, 6)
    f = t.assign(particle=t["particle"] + 100)
    s = isbi_scores(t, f, gate_um=EPS)
    assert s.alpha == 1.0 and s.beta == 1.0 and s.jaccard_points == 1.0 and s.jaccard_tracks == 1.0
    assert s.n_paired == 5 and s.n_spurious == 0
    assert dict(zip(s.pairs.truth_track, s.pairs.found_track)) == {p: p + 100 for p in range(5)}


def test_constant_offset_costs_its_fraction_of_the_gate():
    t = _tracks(3, 4)
    f = t.assign(x_um=t["x_um"] + 30.0)       # 30 um = eps / 5 at every point
    s = isbi_scores(t, f, gate_um=EPS)
    assert s.alpha == pytest.approx(1 - 30.0 / EPS) and s.beta == pytest.approx(s.alpha)
    assert s.jaccard_points == 1.0


def test_a_dropped_detection():
    """2 tracks x 3 taps, one found point missing: d = eps of 6 eps -> alpha = beta = JSC = 5/6."""
    t = _tracks(2, 3)
    f = t.drop(index=4)          # track 1 at tap 1
    s = isbi_scores(t, f, gate_um=EPS)
    assert s.alpha == pytest.approx(5 / 6) and s.beta == pytest.approx(5 / 6)
    assert s.jaccard_points == pytest.approx(5 / 6) and s.jaccard_tracks == 1.0
    assert (s.tp_points, s.fn_points, s.fp_points) == (5, 1, 0)


def test_a_swapped_identity():
    """Found track 10 follows A for taps 0-2 and B at tap 3 (11 the reverse).

    d(A, 10) = 0 + 0 + 0 + eps (tap 3: both present, farther than the gate), the same for B:
    d = 2 eps of 8 eps, alpha = beta = 3/4; points: TP 6, FN 2, FP 2 -> JSC 0.6.
    """
    t = _tracks(2, 4)
    f = t.copy()
    f["particle"] = np.where(f["particle"] == 0, 10, 11)
    last = f["tap"] == 3
    f.loc[last, "particle"] = np.where(f.loc[last, "particle"] == 10, 11, 10)
    s = isbi_scores(t, f, gate_um=EPS)
    assert s.alpha == pytest.approx(0.75) and s.beta == pytest.approx(0.75)
    assert s.jaccard_points == pytest.approx(0.6) and s.jaccard_tracks == 1.0
    assert dict(zip(s.pairs.truth_track, s.pairs.found_track)) == {0: 10, 1: 11}


def test_a_spurious_track():
    """Exact tracks plus a 3-point track far from any truth: alpha 1, beta = 6 / (6 + 3), JSC 6/9, tracks 2/3."""
    t = _tracks(2, 3)
    extra = _tracks(1, 3).assign(particle=99, x_um=lambda d: d["x_um"] + 5e4)
    s = isbi_scores(t, pd.concat([t, extra], ignore_index=True), gate_um=EPS)
    assert s.alpha == 1.0
    assert s.beta == pytest.approx(6 / 9) and s.jaccard_points == pytest.approx(6 / 9)
    assert s.jaccard_tracks == pytest.approx(2 / 3) and s.n_spurious == 1
    assert s.distance_spurious_um == pytest.approx(3 * EPS)


def test_nothing_found_and_a_far_track_pair_with_the_dummy():
    t = _tracks(2, 3)
    s = isbi_scores(t, t.iloc[:0], gate_um=EPS)
    assert s.alpha == 0.0 and s.beta == 0.0 and s.jaccard_points == 0.0 and s.n_paired == 0
    far = t.assign(y_um=t["y_um"] + 2 * EPS)
    s = isbi_scores(t, far, gate_um=EPS)
    assert s.alpha == 0.0 and s.n_paired == 0 and s.n_spurious == 2
    assert s.beta == 0.0 and s.jaccard_tracks == 0.0


def test_pair_distance_matches_the_direct_definition():
    """The candidate-pair shortcut against the plain sum over the union of taps, on random tracks."""
    rng = np.random.default_rng(4)
    rows = []
    for p in range(5):
        taps = np.sort(rng.choice(10, size=rng.integers(3, 10), replace=False))
        base = rng.uniform(0, 400, 3)
        for tap in taps:
            x, y, z = base + rng.normal(0, 60, 3)
            rows.append({"tap": int(tap), "particle": p, "x_um": x, "y_um": y, "z_um": z})
    t = pd.DataFrame(rows)
    f = t.sample(frac=0.8, random_state=1).assign(x_um=lambda d: d["x_um"] + rng.normal(0, 50, len(d)))
    f["particle"] = rng.integers(0, 4, len(f))
    f = f.drop_duplicates(["tap", "particle"])
    s = isbi_scores(t, f, gate_um=EPS)
    direct = 0.0
    pairs = dict(zip(s.pairs.truth_track, s.pairs.found_track))
    for p, g in t.groupby("particle"):
        direct += track_distance(g, f[f.particle == pairs[p]], EPS) if p in pairs else EPS * len(g)
    assert s.distance_um == pytest.approx(direct)
    # and no other pairing is better: brute force over the permutations of the (small) problem
    from itertools import permutations

    tids, fids = sorted(t.particle.unique()), sorted(f.particle.unique())
    dist = {(a, b): track_distance(t[t.particle == a], f[f.particle == b], EPS) for a in tids for b in fids}
    dist.update({(a, None): EPS * int((t.particle == a).sum()) for a in tids})
    best = min(sum(dist[a, b] for a, b in zip(tids, perm))
               for perm in set(permutations(fids + [None] * len(tids), len(tids))))
    assert s.distance_um == pytest.approx(best)

def test_bad_tables_are_refused():
    t = _tracks(1, 2)
    with pytest.raises(ParameterError, match="gate"):
        isbi_scores(t, t, gate_um=0.0)
    with pytest.raises(ParameterError, match="two positions in one tap"):
        isbi_scores(pd.concat([t, t]), t, gate_um=EPS)
    with pytest.raises(ParameterError, match="lacks columns"):
        isbi_scores(t.drop(columns="z_um"), t, gate_um=EPS)


def test_thousands_of_tracks_split_into_small_problems():
    """3000 tracks x 10 taps, 1 % of the points dropped and 30 ids swapped: the counts come out exact (the
    per-group pairing keeps this to about a second; speed is a benchmark's business, not asserted here)."""
    rng = np.random.default_rng(9)
    n, taps = 3000, 10
    base = np.stack(np.meshgrid(np.arange(15), np.arange(20), np.arange(10), indexing="ij"), -1).reshape(-1, 3) * 700.0
    tap = np.repeat(np.arange(taps), n)
    pos = np.tile(base, (taps, 1)) + rng.normal(0, 3, (n * taps, 3))
    t = pd.DataFrame({"tap": tap, "particle": np.tile(np.arange(n), taps), "x_um": pos[:, 0], "y_um": pos[:, 1],
                      "z_um": pos[:, 2]})
    f = t.copy()
    drop = rng.choice(len(f), size=300, replace=False)
    f = f.drop(index=drop)
    # swap the ids of 30 pairs of tracks at the last tap (tracks whose last point is kept)
    last = f[f["tap"] == taps - 1]
    ids = rng.permutation(last["particle"].to_numpy())[:60]
    swap = dict(zip(ids[:30], ids[30:])) | dict(zip(ids[30:], ids[:30]))
    sel = (f["tap"] == taps - 1) & f["particle"].isin(ids)
    f.loc[sel, "particle"] = f.loc[sel, "particle"].map(swap)
    s = isbi_scores(t, f, gate_um=EPS)
    total = n * taps                       # each drop and each swapped track costs one eps
    assert s.alpha == pytest.approx(1 - 360 / total) and s.beta == pytest.approx(s.alpha)
    assert (s.tp_points, s.fn_points, s.fp_points) == (total - 360, 360, 60)
    assert s.n_paired == n and s.n_spurious == 0
