"""The scorer on hand-made found/truth tables whose every metric is worked out here, independently.

Pinned: recall, precision, F1 and the counts (beads cut by the border, visible < 0.5, are neither hits
nor false positives; visible = 0.5 is scored); RMSE, bias, 95th percentile and displacement RMSE over
non-contiguous taps; the matches table; the gate (0.5 R, strict) and the optimal matching; the
calibration quartiles (at least 8 finite positive sigmas, more than 2 per quartile); the pixel-locking
KS p-value of the fractional voxel positions per axis; the ISBI rows (border beads left out, periodic
copies, NaN rows, an id twice in a tap); single sections (the band edges, plane matching); the CRB rows;
the jump scores at the thresholds and for border beads.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pandas as pd
import pytest
from scipy.stats import ks_2samp

from tapjump.validation.score import match_tap, score

D = 600.0
R = 0.5 * D
GATE = 0.5 * R         # 150 um
VOX = (24.0, 12.0, 12.0)
ORG = (0.0, 0.0, 0.0)


def _val(s, name):
    return s.value(name)


def _metrics(s):
    return set(s.table["metric"])


def _check_units(s):
    """Lengths in um unless named D (the Score docstring): *_D in D; rmse, bias, p95 and crb in um; the rest
    (fractions, counts, p-values, ratios) without a unit."""
    assert list(s.table.columns) == ["metric", "value", "unit"]
    for name, unit in zip(s.table["metric"], s.table["unit"]):
        if name.endswith("_D"):
            want = "D"
        elif name.startswith(("rmse_", "bias_", "p95_abs_", "crb_")) and not name.startswith("rmse_over_crb"):
            want = "um"
        else:
            want = ""
        assert unit == want, (name, unit)


# ---- a hand table ------------------------------------------------------------------------------------

TAPS = [2, 5, 9]                         # not contiguous: consecutive images are frames, not taps
VISIBLE = {0: 1.0, 1: 1.0, 2: 1.0, 3: 0.5, 4: 0.3}    # bead 3 just scored, bead 4 cut by the border
#: found error (x, y, z) um of each (tap, bead) found; bead 2 is missed at tap 5
ERR = {
    (2, 0): (3, 0, -4), (2, 1): (-6, 8, 0), (2, 2): (0, 5, 12), (2, 3): (9, -12, 20), (2, 4): (100, 0, 0),
    (5, 0): (5, 0, 0), (5, 1): (-6, 0, 8), (5, 3): (1, 2, -2), (5, 4): (0, 90, 0),
    (9, 0): (3, 4, 0), (9, 1): (0, -3, -4), (9, 2): (-8, 6, 0), (9, 3): (7, -10, 16),
}


def _true_xyz(tap, bead):
    return np.array([1000.0 * bead, 500.0, 800.0 + 10.0 * TAPS.index(tap)])


def _hand_tables():
    truth = pd.DataFrame([{"tap": t, "particle": b, **dict(zip(("x_um", "y_um", "z_um"), _true_xyz(t, b))),
                           "visible": VISIBLE[b], "d_D": 0.001} for t in TAPS for b in VISIBLE])
    rows = [{"tap": t, "particle": 100 + b, **dict(zip(("x_um", "y_um", "z_um"), _true_xyz(t, b) + e))}
            for (t, b), e in ERR.items()]
    rows.append({"tap": 5, "particle": 999, "x_um": 20000.0, "y_um": 500.0, "z_um": 800.0})     # false
    # a second found bead near bead 1 at tap 9, farther than 101: bead 1 goes to 101, this one is false
    rows.append({"tap": 9, "particle": 998, **dict(zip(("x_um", "y_um", "z_um"), _true_xyz(9, 1) + (120, 0, 0)))})
    return truth, pd.DataFrame(rows)


def test_hand_table_detection_positions_and_displacements():
    truth, found = _hand_tables()
    s = score(found, truth, diameter_um=D, voxel_um=VOX, origin_um=ORG)
    # detection: TP 4 + 3 + 4 = 11 scored beads found, FN 1 (bead 2 at tap 5), FP 2 (999 and 998);
    # the two found beads on bead 4 (visible 0.3) count neither way
    assert _val(s, "n_truth_scored") == 12 and _val(s, "n_found") == 15
    assert _val(s, "recall") == pytest.approx(11 / 12) and _val(s, "precision") == pytest.approx(11 / 13)
    r, p = 11 / 12, 11 / 13
    assert _val(s, "f1") == pytest.approx(2 * r * p / (r + p))
    # positions: over the 11 scored pairs only (bead 4's large errors are left out)
    scored = [k for k in ERR if k[1] != 4]
    e = np.array([ERR[k] for k in scored], float)
    for k, ax in enumerate("xyz"):
        rmse = math.sqrt(sum(v * v for v in e[:, k]) / 11)
        assert _val(s, f"rmse_{ax}") == pytest.approx(rmse)
        assert _val(s, f"rmse_{ax}_D") == pytest.approx(rmse / D)
        assert _val(s, f"bias_{ax}") == pytest.approx(sum(e[:, k]) / 11)
        a = np.sort(np.abs(e[:, k]))           # 95th percentile, linear: position 0.95 * 10 = 9.5
        assert _val(s, f"p95_abs_{ax}") == pytest.approx(a[9] + 0.5 * (a[10] - a[9]))
    # displacements between consecutive images (frames 0-1 and 1-2) of beads 0, 1, 3; bead 2 is missing
    # from the middle image, so its taps 2 and 9 are not consecutive
    for k, ax in enumerate("xyz"):
        de = [ERR[(b, c)][k] - ERR[(a_, c)][k] for c in (0, 1, 3) for a_, b in ((2, 5), (5, 9))]
        assert _val(s, f"disp_rmse_{ax}_D") == pytest.approx(math.sqrt(sum(v * v for v in de) / 6) / D)
    # no sigmas given: no calibration rows
    assert not any(n.startswith("calib_") for n in _metrics(s))
    _check_units(s)


def test_hand_table_matches():
    truth, found = _hand_tables()
    m = score(found, truth, diameter_um=D, voxel_um=VOX, origin_um=ORG).matches
    assert len(m) == 13                                       # 11 scored pairs and bead 4 twice
    assert int(m["scored"].sum()) == 11 and set(m.loc[~m["scored"], "truth_particle"]) == {4}
    by = m.set_index(["tap", "truth_particle"])
    for (t, b), e in ERR.items():
        row = by.loc[(t, b)]
        assert row["particle"] == 100 + b
        assert (row["ex_um"], row["ey_um"], row["ez_um"]) == pytest.approx(e)
        assert (row["true_x_um"], row["true_y_um"], row["true_z_um"]) == pytest.approx(tuple(_true_xyz(t, b)))
        assert (row["x_um"], row["y_um"], row["z_um"]) == pytest.approx(tuple(_true_xyz(t, b) + e))
    assert m[["sigma_x_um", "sigma_y_um", "sigma_z_um"]].isna().all().all()


def test_hand_table_isbi_rows():
    """ISBI on the scored beads: d = the 11 error lengths + eps (bead 2 at tap 5) of 12 eps; the two found
    points on bead 4 are left out; 998 and 999 are one-point spurious tracks (2 eps)."""
    truth, found = _hand_tables()
    s = score(found, truth, diameter_um=D, voxel_um=VOX, origin_um=ORG)
    d = sum(math.sqrt(sum(v * v for v in e)) for k, e in ERR.items() if k[1] != 4) + GATE
    assert _val(s, "isbi_alpha") == pytest.approx(1 - d / (12 * GATE))
    assert _val(s, "isbi_beta") == pytest.approx((12 * GATE - d) / (12 * GATE + 2 * GATE))
    assert _val(s, "isbi_jaccard") == pytest.approx(11 / (11 + 1 + 2))
    assert _val(s, "isbi_jaccard_tracks") == pytest.approx(4 / 6)
    assert (_val(s, "isbi_tracks_truth"), _val(s, "isbi_tracks_found"), _val(s, "isbi_tracks_spurious")) == (4, 6, 2)


def test_the_index_of_the_positions_does_not_matter():
    """Positions concatenated without a fresh index (labels repeat), or indexed by a column they also hold:
    the same scores."""
    truth, found = _hand_tables()
    a = score(found, truth, diameter_um=D, voxel_um=VOX, origin_um=ORG).table
    parts = [found.iloc[:7], found.iloc[7:]]
    twice = pd.concat([p.reset_index(drop=True) for p in parts])             # labels 0.. repeat
    b = score(twice, truth, diameter_um=D, voxel_um=VOX, origin_um=ORG).table
    pd.testing.assert_frame_equal(a, b)
    c = score(found.set_index("tap", drop=False), truth, diameter_um=D, voxel_um=VOX, origin_um=ORG).table
    pd.testing.assert_frame_equal(a, c)


def test_nullable_float_coordinates_score_the_same():
    """pandas' nullable Float64 coordinates (as some parquet readers give them): the same table."""
    truth, found = _hand_tables()
    a = score(found, truth, diameter_um=D, voxel_um=VOX, origin_um=ORG).table
    nullable = {c: "Float64" for c in ("x_um", "y_um", "z_um")}
    b = score(found.astype(nullable), truth.astype(nullable), diameter_um=D, voxel_um=VOX, origin_um=ORG).table
    pd.testing.assert_frame_equal(a, b)


def test_a_found_row_without_a_centre_is_no_detection_and_truth_needs_every_centre():
    from tapjump.errors import ParameterError

    truth, found = _hand_tables()
    a = score(found, truth, diameter_um=D, voxel_um=VOX, origin_um=ORG)
    extra = pd.DataFrame({"tap": [2], "particle": [777], "x_um": [0.0], "y_um": [500.0], "z_um": [np.nan]})
    b = score(pd.concat([found, extra], ignore_index=True), truth, diameter_um=D, voxel_um=VOX, origin_um=ORG)
    for name in ("recall", "precision", "f1", "rmse_x", "rmse_z", "isbi_alpha", "isbi_beta"):
        assert _val(b, name) == _val(a, name), name       # a NaN row at a tap with truth: neither hit nor false
    t = truth.copy()
    t.loc[t.index[-1], "x_um"] = np.inf
    with pytest.raises(ParameterError, match=r"truth: 1 rows with a non-finite x_um/y_um/z_um \(the first at tap 9\)"):
        score(found, t, diameter_um=D, voxel_um=VOX, origin_um=ORG)


# ---- the gate and the matching ------------------------------------------------------------------------

def _one_tap_truth(xs, visible=1.0):
    return pd.DataFrame({"tap": 0, "particle": np.arange(len(xs)), "x_um": np.asarray(xs, float), "y_um": 0.0,
                         "z_um": 0.0, "visible": visible, "d_D": np.nan})


def _found_at(xs, y=0.0, z=0.0, first=100):
    return pd.DataFrame({"tap": 0, "particle": first + np.arange(len(xs)), "x_um": np.asarray(xs, float),
                         "y_um": y, "z_um": z})


def test_the_score_gate_is_half_a_radius():
    truth = _one_tap_truth([0.0, 2000.0])
    s = score(_found_at([GATE - 1.0, 2000.0 + GATE + 1.0]), truth, diameter_um=D, voxel_um=VOX, origin_um=ORG)
    assert _val(s, "recall") == 0.5 and _val(s, "precision") == 0.5
    # the same tables at twice the diameter: both inside the (doubled) gate
    s = score(_found_at([GATE - 1.0, 2000.0 + GATE + 1.0]), truth, diameter_um=2 * D, voxel_um=VOX, origin_um=ORG)
    assert _val(s, "recall") == 1.0 and _val(s, "rmse_x") == pytest.approx(math.sqrt(((GATE - 1) ** 2 + (GATE + 1) ** 2) / 2))
    assert _val(s, "rmse_x_D") == pytest.approx(_val(s, "rmse_x") / (2 * D))


def test_match_tap_gate_is_strict_and_the_assignment_optimal():
    t = pd.DataFrame({"x_um": [0.0, 100.0], "y_um": 0.0, "z_um": 0.0})
    # exactly at the gate: no match
    fi, ti = match_tap(pd.DataFrame({"x_um": [150.0], "y_um": 0.0, "z_um": 0.0}), t.iloc[:1], 150.0)
    assert len(fi) == 0 and len(ti) == 0
    # found a at 60 and b at 40: a-1 (40) + b-0 (40) = 80 beats a-0 (60) + b-1 (60)
    f = pd.DataFrame({"x_um": [60.0, 40.0], "y_um": 0.0, "z_um": 0.0})
    fi, ti = match_tap(f, t, 150.0)
    assert dict(zip(fi.tolist(), ti.tolist())) == {0: 1, 1: 0}
    # found a at 45, b at -90: nearest-first gives a-0 and leaves b unmatched (b is 190 from truth 1);
    # the optimal matching keeps both: a-1 (55) and b-0 (90)
    f = pd.DataFrame({"x_um": [45.0, -90.0], "y_um": 0.0, "z_um": 0.0})
    fi, ti = match_tap(f, t, 150.0)
    assert dict(zip(fi.tolist(), ti.tolist())) == {0: 1, 1: 0}
    # empty tables, and nothing within the gate
    for a, b in ((f.iloc[:0], t), (f, t.iloc[:0]), (f.assign(y_um=1000.0), t)):
        fi, ti = match_tap(a, b, 150.0)
        assert len(fi) == 0 and len(ti) == 0 and fi.dtype.kind == "i" and ti.dtype.kind == "i"


def test_match_tap_columns():
    """Matched on (x, y) only, a z 500 um off still matches; on (x, y, z) it does not."""
    t = pd.DataFrame({"x_um": [0.0], "y_um": [0.0], "z_um": [0.0]})
    f = pd.DataFrame({"x_um": [10.0], "y_um": [0.0], "z_um": [500.0]})
    assert len(match_tap(f, t, 150.0)[0]) == 0
    fi, ti = match_tap(f, t, 150.0, columns=("x_um", "y_um"))
    assert list(fi) == [0] and list(ti) == [0]


def test_visible_one_half_is_scored_and_border_beads_are_neither_hit_nor_false():
    truth = _one_tap_truth([0.0, 1000.0, 2000.0, 3000.0]).assign(visible=[0.5, 0.4999, 1.0, 0.2])
    found = _found_at([0.0, 1000.0, 2000.0, 9000.0])     # beads 0, 1, 2 found, one false; bead 3 missed
    s = score(found, truth, diameter_um=D, voxel_um=VOX, origin_um=ORG)
    # scored: beads 0 and 2 (TP 2), none missed; the found bead on bead 1 is neither; 9000 is false
    assert _val(s, "n_truth_scored") == 2 and _val(s, "recall") == 1.0 and _val(s, "precision") == pytest.approx(2 / 3)


def test_nothing_matched():
    truth = _one_tap_truth([0.0, 1000.0])
    s = score(_found_at([5000.0, 7000.0]), truth, diameter_um=D, voxel_um=VOX, origin_um=ORG)
    assert _val(s, "recall") == 0.0 and _val(s, "precision") == 0.0 and math.isnan(_val(s, "f1"))
    for ax in "xyz":
        for name in (f"rmse_{ax}", f"rmse_{ax}_D", f"bias_{ax}", f"p95_abs_{ax}"):
            assert math.isnan(_val(s, name))
    assert not any(n.startswith(("disp_", "ks_", "calib_")) for n in _metrics(s))
    assert len(s.matches) == 0 and _val(s, "isbi_alpha") == 0.0 and _val(s, "isbi_tracks_spurious") == 2
    # no scored truth and nothing found: recall and precision undefined
    s = score(_found_at([]), truth.assign(visible=0.1), diameter_um=D, voxel_um=VOX, origin_um=ORG)
    assert math.isnan(_val(s, "recall")) and math.isnan(_val(s, "precision")) and math.isnan(_val(s, "f1"))
    assert _val(s, "n_truth_scored") == 0 and _val(s, "n_found") == 0


def test_matches_only_of_border_beads():
    """Every match is of a bead cut by the border: the error rows are NaN, no displacement rows."""
    truth = _one_tap_truth([0.0, 1000.0], visible=0.2)
    s = score(_found_at([3.0, 1004.0]), truth, diameter_um=D, voxel_um=VOX, origin_um=ORG)
    assert len(s.matches) == 2 and not s.matches["scored"].any()
    assert math.isnan(_val(s, "rmse_x")) and math.isnan(_val(s, "recall")) and math.isnan(_val(s, "precision"))
    assert _val(s, "n_found") == 2 and not any(n.startswith("disp_") for n in _metrics(s))


# ---- calibration and pixel locking ---------------------------------------------------------------------

def test_calibration_quartiles_by_hand():
    """x: sigmas 1..12 (and one 0, one NaN: left out), quartile edges 1, 3.75, 6.5, 9.25, 12 -> 3 beads each, with
    error/sigma (-a, 0, a), a = 1, 2, 3, 4 -> spread a sqrt(2/3).  z: 8 sigmas -> rows, 2 beads a quartile -> NaN.
    y: 7 sigmas -> no rows."""
    n = 14
    truth = _one_tap_truth(1000.0 * np.arange(n))
    sx = np.r_[np.arange(1.0, 13.0), 0.0, np.nan]
    ratio = np.r_[np.tile([-1.0, 0.0, 1.0], 4) * np.repeat([1.0, 2.0, 3.0, 4.0], 3), 0.7, 0.3]
    ex = np.where(np.isfinite(sx), ratio * np.nan_to_num(sx), 5.0)
    found = _found_at(truth["x_um"] + ex).assign(
        sigma_x_um=sx, sigma_y_um=np.r_[np.arange(1.0, 8.0), np.full(7, np.nan)],
        sigma_z_um=np.r_[np.arange(1.0, 9.0), np.full(6, np.nan)])
    s = score(found, truth, diameter_um=D, voxel_um=VOX, origin_um=ORG)
    _check_units(s)
    for q, a in enumerate([1.0, 2.0, 3.0, 4.0], start=1):
        assert _val(s, f"calib_x_q{q}") == pytest.approx(a * math.sqrt(2 / 3))
        assert math.isnan(_val(s, f"calib_z_q{q}"))
        assert f"calib_y_q{q}" not in _metrics(s)


def _frac(v, org, vox):
    return np.array([((x - org) / vox) % 1.0 for x in v])


def test_pixel_locking_p_values_per_axis():
    """The KS p-value of the fractional voxel positions, found against true, each axis with its own voxel
    and origin (z, y, x order of voxel_um and origin_um)."""
    rng = np.random.default_rng(11)
    n = 30
    xyz = np.stack([2000.0 * np.arange(n), rng.uniform(0, 500, n), rng.uniform(0, 500, n)], 1) + rng.uniform(0, 50, (n, 3))
    truth = pd.DataFrame({"tap": 0, "particle": np.arange(n), "x_um": xyz[:, 0], "y_um": xyz[:, 1], "z_um": xyz[:, 2],
                          "visible": 1.0, "d_D": np.nan})
    err = rng.normal(0, 4, (n, 3))
    found = pd.DataFrame({"tap": 0, "particle": np.arange(n) + 50, "x_um": xyz[:, 0] + err[:, 0],
                          "y_um": xyz[:, 1] + err[:, 1], "z_um": xyz[:, 2] + err[:, 2]})
    vox, org = (20.0, 11.0, 7.0), (3.0, -5.0, 1.5)
    s = score(found, truth, diameter_um=D, voxel_um=vox, origin_um=org)
    for k, ax in enumerate("zyx"):
        col = f"{ax}_um"
        want = ks_2samp(_frac(found[col], org[k], vox[k]), _frac(truth[col], org[k], vox[k])).pvalue
        assert _val(s, f"ks_pixel_lock_{ax}_p") == pytest.approx(want, rel=1e-12)
    # and the fractions are the voxel's: with every found centre snapped to a voxel centre the test sees it
    snapped = found.assign(y_um=org[1] + vox[1] * (np.floor((found["y_um"] - org[1]) / vox[1]) + 0.5))
    s = score(snapped, truth, diameter_um=D, voxel_um=vox, origin_um=org)
    assert _val(s, "ks_pixel_lock_y_p") < 1e-3 and _val(s, "ks_pixel_lock_x_p") == pytest.approx(
        ks_2samp(_frac(found["x_um"], org[2], vox[2]), _frac(truth["x_um"], org[2], vox[2])).pvalue, rel=1e-12)


def test_pixel_locking_needs_five_beads_and_takes_the_asymptotic_fallback():
    """5 beads, one found x just above its true x: the ECDFs differ by 1/5, where scipy's exact p fails (and
    warns); the scorer takes the asymptotic p.  4 beads: no test (NaN)."""
    truth = _one_tap_truth(1000.0 * np.arange(5) + np.array([1.0, 4.0, 7.0, 9.0, 10.5]))
    found = _found_at(truth["x_um"] + np.array([0.0, 0.0, 1e-3, 0.0, 0.0]))
    s = score(found, truth, diameter_um=D, voxel_um=VOX, origin_um=ORG)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        want = ks_2samp(_frac(found["x_um"], 0.0, 12.0), _frac(truth["x_um"], 0.0, 12.0)).pvalue
    assert _val(s, "ks_pixel_lock_x_p") == pytest.approx(want) and want > 0.5
    assert _val(s, "ks_pixel_lock_y_p") == 1.0 and _val(s, "ks_pixel_lock_z_p") == 1.0
    s = score(found.iloc[:4], truth.iloc[:4], diameter_um=D, voxel_um=VOX, origin_um=ORG)
    assert math.isnan(_val(s, "ks_pixel_lock_x_p"))


# ---- ISBI rows: copies, NaN rows, duplicate ids -------------------------------------------------------------

def _two_tap_truth(n=4, copies=False):
    rows = []
    for t in (0, 1):
        for b in range(n):
            rows.append({"tap": t, "particle": b // 2 if copies else b, "copy": b % 2 if copies else 0,
                         "x_um": 1000.0 * b, "y_um": 0.0, "z_um": 5.0 * t, "visible": 1.0, "d_D": 0.001})
    return pd.DataFrame(rows)


def _exact_found(truth):
    return truth[["tap", "x_um", "y_um", "z_um"]].assign(particle=np.tile(np.arange(len(truth) // 2), 2) + 100)


def test_isbi_periodic_copies_are_separate_tracks():
    """Particles 0 and 1000, each with two periodic copies: four truth tracks, all found exactly."""
    truth = _two_tap_truth(4, copies=True)
    truth["particle"] *= 1000
    s = score(_exact_found(truth), truth, diameter_um=D, voxel_um=VOX, origin_um=ORG)
    assert _val(s, "isbi_tracks_truth") == 4 and _val(s, "isbi_alpha") == 1.0 and _val(s, "isbi_beta") == 1.0


def test_isbi_drops_rows_with_a_nan_coordinate():
    """A found row with no z (at tap 7, which has no truth: the per-tap matching never sees it) is left out of
    the ISBI tables; a finite row there is a spurious one-point track."""
    truth = _two_tap_truth(4)
    found = _exact_found(truth)
    nan_row = pd.DataFrame({"tap": [7], "particle": [555], "x_um": [0.0], "y_um": [0.0], "z_um": [np.nan]})
    s = score(pd.concat([found, nan_row], ignore_index=True), truth, diameter_um=D, voxel_um=VOX, origin_um=ORG)
    assert _val(s, "isbi_tracks_found") == 4 and _val(s, "isbi_alpha") == 1.0 and _val(s, "isbi_beta") == 1.0
    assert _val(s, "n_found") == 9
    s = score(pd.concat([found, nan_row.assign(z_um=0.0)], ignore_index=True), truth, diameter_um=D, voxel_um=VOX,
              origin_um=ORG)
    assert _val(s, "isbi_tracks_found") == 5 and _val(s, "isbi_beta") == pytest.approx(8 / 9)


def test_isbi_an_id_twice_in_a_tap_makes_extra_tracks():
    """Ids 0 and 1 each appear a second time at tap 1, far from any bead: two extra one-point tracks."""
    truth = _two_tap_truth(4)
    found = _exact_found(truth).assign(particle=lambda d: d["particle"] - 100)        # ids 0-3
    extra = pd.DataFrame({"tap": 1, "particle": [0, 1], "x_um": [50000.0, 60000.0], "y_um": 0.0, "z_um": 0.0})
    s = score(pd.concat([found, extra], ignore_index=True), truth, diameter_um=D, voxel_um=VOX, origin_um=ORG)
    assert _val(s, "isbi_tracks_found") == 6 and _val(s, "isbi_tracks_spurious") == 2
    assert _val(s, "isbi_alpha") == 1.0 and _val(s, "isbi_beta") == pytest.approx(8 / 10)


# ---- single sections -----------------------------------------------------------------------------------

def _section(h_true, h_found, plane=500.0):
    n = len(h_true)
    truth = pd.DataFrame({"tap": 0, "particle": np.arange(n), "x_um": 1000.0 * np.arange(n), "y_um": 0.0,
                          "z_um": plane + np.asarray(h_true, float), "visible": 1.0, "d_D": np.nan,
                          "above": np.asarray(h_true) > 0})
    found = pd.DataFrame({"tap": 0, "particle": np.arange(n), "x_um": truth["x_um"], "y_um": 0.0,
                          "z_um": plane + np.asarray(h_found, float), "h_um": np.asarray(h_found, float)})
    return truth, found


def test_section_band_edges_are_in_the_band():
    """|h| = 0.1 R = 30 and 0.9 R = 270 are in the band, 29 and 271 are not; -100 found as +100 is a wrong sign."""
    truth, found = _section([30.0, -270.0, 29.0, 271.0, -100.0, 200.0], [30.0, -270.0, 29.0, 271.0, 100.0, 180.0])
    s = score(found, truth, diameter_um=D, voxel_um=(np.nan, 6.0, 6.0), origin_um=(500.0, 0.0, 0.0))
    _check_units(s)
    v = s.table.set_index("metric")["value"]
    assert v["section_n_band"] == 4
    assert v["section_sign_right"] == pytest.approx(3 / 4)
    assert v["section_abs_h_rmse_D"] == pytest.approx(math.sqrt(20.0 ** 2 / 4) / D)
    assert v["section_h_rmse_D"] == pytest.approx(math.sqrt((200.0 ** 2 + 20.0 ** 2) / 4) / D)
    assert "crb_x_um" not in v.index


def test_section_rows_need_beads_in_the_band():
    truth, found = _section([10.0, 290.0], [10.0, 290.0])
    v = score(found, truth, diameter_um=D, voxel_um=(np.nan, 6.0, 6.0), origin_um=(500.0, 0.0, 0.0)).table
    v = v.set_index("metric")["value"]
    assert v["section_n_band"] == 0 and "section_sign_right" not in v.index and "section_h_rmse_D" not in v.index
    # nothing matched in a section: no section rows at all
    far = found.assign(x_um=found["x_um"] + 5000.0)
    v = score(far, truth, diameter_um=D, voxel_um=(np.nan, 6.0, 6.0), origin_um=(500.0, 0.0, 0.0)).table
    assert not any(n.startswith("section_") for n in v["metric"]) and v.set_index("metric").loc["recall", "value"] == 0


def test_a_height_column_without_section_truth_is_a_stack():
    """Positions with h_um but a truth without 'above': matched in 3-D (a z 400 um off is no match)."""
    truth, found = _section([100.0, 50.0], [100.0, 50.0])
    found.loc[0, "z_um"] += 400.0
    s = score(found, truth.drop(columns="above"), diameter_um=D, voxel_um=VOX, origin_um=ORG)
    assert _val(s, "recall") == 0.5 and not any(n.startswith("section_") for n in _metrics(s))


def test_section_truth_with_stack_positions_is_a_stack():
    """A truth with 'above' but positions without h_um: a stack, matched in 3-D, no section rows."""
    truth, found = _section([100.0, 50.0], [100.0, 50.0])
    found = found.drop(columns="h_um")
    found.loc[0, "z_um"] += 400.0
    s = score(found, truth, diameter_um=D, voxel_um=VOX, origin_um=ORG)
    assert _val(s, "recall") == 0.5 and not any(n.startswith("section_") for n in _metrics(s))
    assert "h_um" not in s.matches.columns


def test_render_params_are_ignored_for_sections():
    """The bound is computed for stacks only: with a section the image model is not even looked at."""
    truth, found = _section([100.0, 50.0], [100.0, 50.0])
    s = score(found, truth, diameter_um=D, voxel_um=(np.nan, 6.0, 6.0), origin_um=(500.0, 0.0, 0.0),
              render_params=object())
    assert not any(n.startswith(("crb_", "rmse_over_crb")) for n in _metrics(s))


# ---- CRB rows ------------------------------------------------------------------------------------------------

def _small_params(**kw):
    from tapjump.simulation.render import RenderParams

    return RenderParams.preset("realistic", diameter_um=120.0, attenuation_length_um=None, lateral_amplitude=0.0,
                               **kw)


def test_crb_rows_per_axis():
    from tapjump.validation.crb import crb_centre

    p = _small_params()
    crb = crb_centre(p)
    truth = _one_tap_truth([0.0, 1000.0])
    found = _found_at([0.5, 1000.5], y=0.25, z=-1.0)
    s = score(found, truth, diameter_um=120.0, voxel_um=VOX, origin_um=ORG, render_params=p)
    _check_units(s)
    for k, (ax, e) in enumerate(zip("zyx", (1.0, 0.25, 0.5))):
        assert _val(s, f"crb_{ax}_um") == pytest.approx(crb[k])
        assert _val(s, f"rmse_over_crb_{ax}") == pytest.approx(e / crb[k])
    assert s.table.set_index("metric").loc["crb_y_um", "unit"] == "um"
    # nothing matched: the bound, but no ratio
    s = score(_found_at([5000.0]), truth, diameter_um=120.0, voxel_um=VOX, origin_um=ORG, render_params=p)
    assert _val(s, "crb_x_um") == pytest.approx(crb[2]) and math.isnan(_val(s, "rmse_over_crb_x"))


def test_crb_rows_of_noiseless_images():
    """No noise: the bound is 0 and the RMSE over it undefined (NaN, not a division by zero)."""
    truth = _one_tap_truth([0.0])
    s = score(_found_at([0.5]), truth, diameter_um=120.0, voxel_um=VOX, origin_um=ORG,
              render_params=_small_params(noise=False))
    for ax in "zyx":
        assert _val(s, f"crb_{ax}_um") == 0.0 and math.isnan(_val(s, f"rmse_over_crb_{ax}"))


# ---- jumps -------------------------------------------------------------------------------------------------------

def _jump_truth():
    """Beads 0-7 at taps 0 and 1; the tap-1 displacements d_D set per bead; bead 4 cut by the border, bead 7
    just scored (visible 0.5)."""
    d = {0: 0.25, 1: 0.15, 2: 0.1499, 3: 0.6, 4: 0.3, 5: 0.0, 6: 0.2, 7: 0.4}
    rows = []
    for t in (0, 1):
        for b in range(8):
            rows.append({"tap": t, "particle": b, "x_um": 1000.0 * b, "y_um": 0.0, "z_um": 0.0,
                         "visible": {4: 0.2, 7: 0.5}.get(b, 1.0), "d_D": d[b] if t == 1 else np.nan})
    return pd.DataFrame(rows)


def test_jump_scores_at_the_thresholds():
    """Truth jumps (>= 0.25 D): beads 0 (exactly 0.25), 3, 7, and 4 (cut by the border, not scored).
    Catalogue: 0 (hit), 1 (0.15: ambiguous), 2 (0.1499: false), 4 (a real jump of a border bead: right, not
    counted in recall), 6 (0.2: ambiguous), 900 (no bead: false), 0 at tap 0 (no jump then: false).
    recall = 1 of 3 scored; precision = 2 right / (2 + 3 false)."""
    truth = _jump_truth()
    found = truth[["tap", "x_um", "y_um", "z_um"]].assign(particle=truth["particle"] + 100)
    jumps = pd.DataFrame({"tap": [1, 1, 1, 1, 1, 1, 0], "particle": [100, 101, 102, 104, 106, 900, 100]})
    s = score(found, truth, diameter_um=D, voxel_um=VOX, origin_um=ORG, jumps=jumps)
    _check_units(s)
    assert _val(s, "jumps_true") == 3 and _val(s, "jumps_found") == 7
    assert _val(s, "jump_recall") == pytest.approx(1 / 3)
    assert _val(s, "jump_precision") == pytest.approx(2 / 5) and _val(s, "jumps_false") == 3


def test_jump_thresholds_are_parameters():
    """With jump_D = 0.35 and ambiguous_D = 0.1: truth jumps 3 (0.6) and 7 (0.4); 0 (0.25) is ambiguous, 2 (0.1499)
    too; 5 (0.0) reported is false.  Catalogue 0, 2, 3, 5 -> recall 1/2, precision 1 / (1 + 1)."""
    truth = _jump_truth()
    found = truth[["tap", "x_um", "y_um", "z_um"]].assign(particle=truth["particle"] + 100)
    jumps = pd.DataFrame({"tap": 1, "particle": [100, 102, 103, 105]})
    s = score(found, truth, diameter_um=D, voxel_um=VOX, origin_um=ORG, jumps=jumps, jump_D=0.35, ambiguous_D=0.1)
    assert _val(s, "jumps_true") == 2 and _val(s, "jump_recall") == 0.5
    assert _val(s, "jump_precision") == 0.5 and _val(s, "jumps_false") == 1


def test_jump_scores_without_jumps():
    truth = _jump_truth().assign(d_D=0.01)
    found = truth[["tap", "x_um", "y_um", "z_um"]].assign(particle=truth["particle"] + 100)
    s = score(found, truth, diameter_um=D, voxel_um=VOX, origin_um=ORG, jumps=pd.DataFrame({"tap": [], "particle": []}))
    assert _val(s, "jumps_true") == 0 and _val(s, "jumps_found") == 0 and _val(s, "jumps_false") == 0
    assert math.isnan(_val(s, "jump_recall")) and math.isnan(_val(s, "jump_precision"))
    assert "jump_recall" not in _metrics(score(found, truth, diameter_um=D, voxel_um=VOX, origin_um=ORG))
