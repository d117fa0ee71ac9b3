"""Stage 5 against an independent reference: a pure-Python jump classifier written from docs/jumps.md
(steps between consecutive images, layers from the lowest centre, per-layer median drift, trimmed layer
mean, relative and absolute candidates, Delaunay cage test from scipy's simplices, score and ranking),
applied to random multi-layer sequences with a missing tap, vanishing beads and shuffled rows; and the
Delaunay neighbour sets of small configurations whose triangulation is known by hand."""

from __future__ import annotations

import itertools
import math
import statistics

import numpy as np
import pandas as pd
import pytest

from tapjump.conventions import JUMP_COLUMNS
from tapjump.tracking.jumps import catalogue_jumps, delaunay_neighbours

D = 600.0


# ---------------------------------------------------------------------------------------------------------------
# the reference: plain Python, one bead at a time


def _edges(points):
    """Delaunay neighbour sets by row index, from the simplices (each simplex joins all its vertices)."""
    from scipy.spatial import Delaunay

    nb = {k: set() for k in range(len(points))}
    if len(points) < 5:
        return nb
    for simplex in Delaunay(np.asarray(points, float)).simplices:
        for a, b in itertools.combinations(simplex.tolist(), 2):
            nb[a].add(b)
            nb[b].add(a)
    return nb


def reference_catalogue(traj, diameter_um, jump_ratio=10.0, jump_min_D=0.15, layer_D=1.0, cage_min_change=2,
                        trim=5.0):
    """The rule of docs/jumps.md, bead by bead: a list of dicts, highest score first."""
    recs = traj.to_dict("records")
    z_min = min(r["z_um"] for r in recs)
    by_particle, by_frame = {}, {}
    for r in recs:
        by_particle.setdefault(int(r["particle"]), []).append(r)
        by_frame.setdefault(int(r["frame"]), []).append(r)
    steps = []
    for p, rs in by_particle.items():
        rs = sorted(rs, key=lambda r: r["frame"])
        for a, b in itertools.pairwise(rs):
            if b["frame"] - a["frame"] != 1:
                continue
            s = {"tap": int(b["tap"]), "frame": int(b["frame"]), "particle": p,
                 "x_um": b["x_um"], "y_um": b["y_um"], "z_um": b["z_um"],
                 "x_before_um": a["x_um"], "y_before_um": a["y_um"], "z_before_um": a["z_um"]}
            for ax in "xyz":
                s[f"d{ax}_um"] = b[f"{ax}_um"] - a[f"{ax}_um"]
            s["layer"] = math.floor((a["z_um"] - z_min) / (layer_D * diameter_um))
            steps.append(s)
    groups = {}
    for s in steps:
        groups.setdefault((s["tap"], s["layer"]), []).append(s)
    for members in groups.values():
        med = {ax: statistics.median(s[f"d{ax}_um"] for s in members) for ax in "xyz"}
        for s in members:
            s["d_res"] = math.sqrt(sum((s[f"d{ax}_um"] - med[ax]) ** 2 for ax in "xyz"))
        med_res = statistics.median(s["d_res"] for s in members)
        typical = [s["d_res"] for s in members if s["d_res"] <= trim * med_res]
        mean = math.fsum(typical) / len(typical)
        for s in members:
            s["layer_mean_d_um"] = mean
            s["ratio"] = s["d_res"] / mean
    cages = {}
    for f, rs in by_frame.items():
        nb = _edges([[r["x_um"], r["y_um"], r["z_um"]] for r in rs])
        ids = [int(r["particle"]) for r in rs]
        cages[f] = {ids[k]: {ids[j] for j in nb[k]} for k in range(len(rs))}
    out = []
    for s in steps:
        s["d_um"] = math.sqrt(s["dx_um"] ** 2 + s["dy_um"] ** 2 + s["dz_um"] ** 2)
        s["d_D"] = s["d_um"] / diameter_um
        relative = s["ratio"] > jump_ratio and s["d_res"] > jump_min_D * diameter_um
        if not (relative or s["d_D"] >= 0.25):
            continue
        before, after = cages[s["frame"] - 1][s["particle"]], cages[s["frame"]][s["particle"]]
        s["neighbours_lost"], s["neighbours_gained"] = len(before - after), len(after - before)
        change = s["neighbours_lost"] + s["neighbours_gained"]
        s["candidate_change"] = change
        if change >= cage_min_change or s["d_D"] >= 0.25:
            s["downward"] = s["dz_um"] < 0
            s["score"] = s["ratio"] * (1 + 0.1 * change)
            out.append(s)
    return sorted(out, key=lambda s: -s["score"])


def reference_candidates(traj, diameter_um, **kw):
    """Every candidate (cage test off) with its neighbour change."""
    return reference_catalogue(traj, diameter_um, **dict(kw, cage_min_change=0))


# ---------------------------------------------------------------------------------------------------------------
# random sequences


def _sequence(seed, n_side=6, n_layers=3):
    """Layers of jittered beads over four images (taps 0, 1, 3, 4: tap 2 was not imaged), each layer drifting
    on its own, the top one flowing; a few jumpers of 0.16-0.4 D per tap; some beads missing from some images."""
    rng = np.random.default_rng(seed)
    xy = np.array([(i, j) for i in range(n_side) for j in range(n_side)], float) * 1.02 * D
    layers = []
    for k in range(n_layers):
        z = (0.5 + 0.95 * k) * D + rng.uniform(-0.04, 0.04, len(xy)) * D
        layers.append(np.c_[xy + rng.uniform(-0.05, 0.05, xy.shape) * D + 0.5 * D * (k % 2), z])
    pos = np.vstack(layers)
    layer_of = np.repeat(np.arange(n_layers), len(xy))
    n = len(pos)
    taps = [0, 1, 3, 4]
    rows = []
    present = np.ones((len(taps), n), bool)
    for f in range(len(taps)):
        if f > 0:
            drift = rng.normal(0, 0.01, (n_layers, 3)) * D
            pos = pos + drift[layer_of] + rng.normal(0, 0.004, pos.shape) * D
            top = np.flatnonzero(layer_of == n_layers - 1)       # the free surface flows, each bead its own way
            u = rng.normal(size=(len(top), 3))
            pos[top] += (rng.uniform(0.06, 0.12, len(top)) * D)[:, None] * u / np.linalg.norm(u, axis=1)[:, None]
            for k in rng.choice(n, 10, replace=False):
                u = rng.normal(size=3)
                pos[k] += rng.uniform(0.16, 0.4) * D * u / np.linalg.norm(u)
            present[f, rng.choice(n, 4, replace=False)] = False
        for k in np.flatnonzero(present[f]):
            rows.append({"tap": taps[f], "frame": f, "particle": 100 + 3 * k,
                         "x_um": pos[k, 0], "y_um": pos[k, 1], "z_um": pos[k, 2]})
    traj = pd.DataFrame(rows)
    return traj.sample(frac=1.0, random_state=seed).reset_index(drop=True)   # rows in no particular order


def _check_against_reference(traj, **kw):
    got, reason = catalogue_jumps(traj, diameter_um=D, **kw)
    want = reference_catalogue(traj, D, **kw)
    assert reason == "" and len(want) > 0
    assert list(got.columns) == JUMP_COLUMNS
    assert isinstance(got.index, pd.RangeIndex) and got.index.start == 0
    assert got["layer"].dtype == np.int64
    exp = pd.DataFrame(want)[JUMP_COLUMNS]
    assert list(got["particle"]) == list(exp["particle"]) and list(got["tap"]) == list(exp["tap"])
    for c in JUMP_COLUMNS:
        if c in ("downward", "tap", "particle", "layer", "neighbours_lost", "neighbours_gained"):
            assert list(got[c]) == list(exp[c]), c
        else:
            np.testing.assert_allclose(got[c].to_numpy(float), exp[c].to_numpy(float), rtol=1e-9, atol=1e-9,
                                       err_msg=c)
    assert np.all(np.diff(got["score"].to_numpy(float)) <= 0)  # highest score first
    return got, want


@pytest.mark.parametrize("seed", [10, 11])
def test_catalogue_equals_the_reference_with_default_thresholds(seed):
    traj = _sequence(seed)
    got, want = _check_against_reference(traj)
    cand = reference_candidates(traj, D)
    # the data exercise every branch: jumps found only relatively, found only by the 0.25 D rule,
    # and sub-quarter candidates the cage test turned away
    assert any(s["d_D"] < 0.25 for s in want) and any(s["d_D"] >= 0.25 and s["ratio"] <= 10 for s in want)
    assert any(s["d_D"] < 0.25 and s["candidate_change"] < 2 for s in cand)
    assert set(got["tap"]) <= {1, 3, 4} and 3 in set(got["tap"])   # the step over the missing tap counts at 3
    assert got["layer"].nunique() > 1


@pytest.mark.parametrize("kw", [{"jump_ratio": 6.0, "jump_min_D": 0.1}, {"layer_D": 0.7, "trim": 2.5},
                                {"cage_min_change": 4}, {"cage_min_change": 1, "layer_D": 2.0}])
def test_catalogue_equals_the_reference_with_other_thresholds(kw):
    _check_against_reference(_sequence(13), **kw)


def test_the_cage_threshold_counts_a_change_of_exactly_cage_min_change():
    """A sub-quarter candidate with exactly two neighbour changes is a jump with the default (2) and not with 3."""
    traj = _sequence(11)
    cand = reference_candidates(traj, D)
    at_two = {(s["tap"], s["particle"]) for s in cand if s["d_D"] < 0.25 and s["candidate_change"] == 2}
    assert at_two                                              # the boundary is in the data
    default, _ = catalogue_jumps(traj, diameter_um=D)
    three, _ = catalogue_jumps(traj, diameter_um=D, cage_min_change=3)
    assert at_two <= set(zip(default["tap"], default["particle"]))
    assert not at_two & set(zip(three["tap"], three["particle"]))


# ---------------------------------------------------------------------------------------------------------------
# Delaunay neighbours


def _bipyramid(h):
    """An equilateral triangle on the unit circle (z = 0) and apexes at z = +h and -h."""
    t = np.deg2rad([90.0, 210.0, 330.0])
    return np.array([[np.cos(a), np.sin(a), 0.0] for a in t] + [[0.0, 0.0, h], [0.0, 0.0, -h]])


def test_delaunay_neighbours_of_a_tall_bipyramid():
    """h > 1: the apexes lie outside each other's tetrahedron's circumsphere, two tetrahedra share the
    triangle, and the apexes are not neighbours (every other pair is)."""
    ids = np.array([10, 20, 30, 40, 50])
    nb = delaunay_neighbours(_bipyramid(1.5), ids)
    assert nb == {10: {20, 30, 40, 50}, 20: {10, 30, 40, 50}, 30: {10, 20, 40, 50}, 40: {10, 20, 30},
                  50: {10, 20, 30}}
    assert all(type(k) is int and all(type(v) is int for v in s) for k, s in nb.items())


def test_delaunay_neighbours_of_a_flat_bipyramid():
    """h < 1: three tetrahedra around the apex-apex edge; all five beads are mutual neighbours."""
    ids = np.array([7, 3, 5, 1, 9])
    nb = delaunay_neighbours(_bipyramid(0.6), ids)
    assert nb == {i: set(ids.tolist()) - {i} for i in ids.tolist()}


def test_delaunay_neighbours_of_fewer_than_five_beads_are_empty():
    pts = _bipyramid(1.5)[:4]
    assert delaunay_neighbours(pts, np.array([4, 5, 6, 7])) == {4: set(), 5: set(), 6: set(), 7: set()}
    assert delaunay_neighbours(np.zeros((0, 3)), np.array([], int)) == {}


def test_delaunay_neighbours_equal_the_simplex_edges_of_a_random_cloud():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 1, (40, 3))
    ids = rng.permutation(1000)[:40]
    nb = delaunay_neighbours(pts, ids)
    ref = _edges(pts)
    assert nb == {int(ids[k]): {int(ids[j]) for j in ref[k]} for k in range(40)}
