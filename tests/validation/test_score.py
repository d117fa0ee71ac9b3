"""The scorer on exact and perturbed truth, with known answers."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tapjump.validation.score import match_tap, score

D = 600.0


def _truth(n=40, taps=3, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.uniform(0, 6000, (n, 3))
    rows = []
    for t in range(taps):
        pos = base + rng.normal(0, 2, base.shape) * t
        for p in range(n):
            rows.append({"tap": t, "particle": p, "x_um": pos[p, 0], "y_um": pos[p, 1], "z_um": pos[p, 2],
                         "r_um": 300.0, "visible": 1.0, "d_D": np.nan if t == 0 else 0.003, "jumped": False})
    return pd.DataFrame(rows)


def _as_found(truth, offset=(0.0, 0.0, 0.0), sigma=1.0):
    f = truth.copy()
    for ax, o in zip("xyz", offset):
        f[f"{ax}_um"] = f[f"{ax}_um"] + o
        f[f"sigma_{ax}_um"] = sigma
    f["particle"] = f["particle"] + 1000
    return f


def test_exact_truth_scores_perfectly():
    t = _truth()
    s = score(_as_found(t), t, diameter_um=D, voxel_um=(24, 12, 12), origin_um=(0, 0, 0))
    assert s.value("recall") == 1 and s.value("precision") == 1 and s.value("f1") == 1
    for ax in "xyz":
        assert s.value(f"rmse_{ax}") == pytest.approx(0, abs=1e-9)
        assert s.value(f"disp_rmse_{ax}_D") == pytest.approx(0, abs=1e-12)


def test_known_offsets_missing_and_false_beads():
    t = _truth(n=40, taps=2)
    f = _as_found(t, offset=(0.6, -1.2, 2.4))
    f = f.drop(f.index[:4])                                     # 4 missed
    extra = f.iloc[:3].copy()
    extra["x_um"] += 1e5                                        # 3 false, far from anything
    f = pd.concat([f, extra])
    s = score(f, t, diameter_um=D, voxel_um=(24, 12, 12), origin_um=(0, 0, 0))
    assert s.value("recall") == pytest.approx(76 / 80)
    assert s.value("precision") == pytest.approx(76 / 79)
    assert s.value("rmse_x") == pytest.approx(0.6) and s.value("bias_y") == pytest.approx(-1.2)
    assert s.value("rmse_z_D") == pytest.approx(2.4 / D)
    assert s.value("disp_rmse_x_D") == pytest.approx(0, abs=1e-12)   # a constant offset cancels in displacements


def test_calibration_and_pixel_locking():
    rng = np.random.default_rng(3)
    t = _truth(n=400, taps=1)
    f = _as_found(t)
    sig = rng.uniform(0.5, 2.0, len(f))
    for ax in "xyz":
        f[f"sigma_{ax}_um"] = sig
        f[f"{ax}_um"] = t[f"{ax}_um"] + rng.normal(0, 1, len(f)) * sig
    s = score(f, t, diameter_um=D, voxel_um=(24, 12, 12), origin_um=(0, 0, 0))
    for q in range(1, 5):
        assert 0.77 < s.value(f"calib_x_q{q}") < 1.3
    assert s.value("ks_pixel_lock_x_p") > 0.01
    # snapping every centre to the voxel grid is pixel locking: the KS test must see it
    locked = f.copy()
    locked["x_um"] = np.round(locked["x_um"] / 12) * 12
    assert score(locked, t, diameter_um=D, voxel_um=(24, 12, 12), origin_um=(0, 0, 0)).value("ks_pixel_lock_x_p") < 1e-6


def test_jump_recall_precision_with_ambiguous_excluded():
    t = _truth(n=20, taps=2)
    t.loc[(t.tap == 1) & (t.particle == 3), "d_D"] = 0.4     # a true jump
    t.loc[(t.tap == 1) & (t.particle == 5), "d_D"] = 0.2     # ambiguous
    f = _as_found(t)
    jumps = pd.DataFrame({"tap": [1, 1, 1], "particle": [1003, 1005, 1007]})   # hit, ambiguous, false
    s = score(f, t, diameter_um=D, voxel_um=(24, 12, 12), origin_um=(0, 0, 0), jumps=jumps)
    assert s.value("jumps_true") == 1 and s.value("jump_recall") == 1.0
    assert s.value("jump_precision") == pytest.approx(0.5) and s.value("jumps_false") == 1


def test_match_respects_the_gate():
    a = pd.DataFrame({"x_um": [0.0, 1000.0], "y_um": [0.0, 0.0], "z_um": [0.0, 0.0]})
    b = pd.DataFrame({"x_um": [100.0, 1200.0], "y_um": [0.0, 0.0], "z_um": [0.0, 0.0]})
    fi, ti = match_tap(a, b, 150.0)
    assert list(fi) == [0] and list(ti) == [0]


def test_isbi_measures_in_the_score_table():
    """Exact truth scores 1; swapping two ids at the last of 3 taps costs one eps per track: alpha = 1 - 2/30."""
    t = _truth(n=10, taps=3)
    f = _as_found(t)
    s = score(f, t, diameter_um=D, voxel_um=(24, 12, 12), origin_um=(0, 0, 0))
    for name in ("isbi_alpha", "isbi_beta", "isbi_jaccard", "isbi_jaccard_tracks"):
        assert s.value(name) == 1.0
    assert s.value("isbi_tracks_truth") == 10 and s.value("isbi_tracks_spurious") == 0
    # swap the ids of found beads 0 and 1 at the last tap: each of the 2 tracks loses 1 point of 3
    sw = f.copy()
    last = sw["tap"] == 2
    a, b = last & (sw["particle"] == 1000), last & (sw["particle"] == 1001)
    sw.loc[a, "particle"], sw.loc[b, "particle"] = 1001, 1000
    s = score(sw, t, diameter_um=D, voxel_um=(24, 12, 12), origin_um=(0, 0, 0))
    assert s.value("isbi_alpha") == pytest.approx(1 - 2 / 30)          # 2 eps of 30 eps
    assert s.value("isbi_jaccard") == pytest.approx(28 / 32)           # TP 28, FN 2, FP 2
    assert s.value("recall") == 1.0                                    # per-tap matching does not see identities


def test_isbi_leaves_out_border_beads_and_counts_spurious_tracks():
    t = _truth(n=10, taps=2)
    t.loc[t["particle"] == 0, "visible"] = 0.3                          # cut by the border: not scored
    f = _as_found(t)
    extra = f[f["particle"] == 1005].assign(particle=9999, x_um=lambda d: d["x_um"] + 1e5)
    s = score(pd.concat([f, extra]), t, diameter_um=D, voxel_um=(24, 12, 12), origin_um=(0, 0, 0))
    assert s.value("isbi_tracks_truth") == 9 and s.value("isbi_tracks_spurious") == 1
    assert s.value("isbi_alpha") == 1.0 and s.value("isbi_beta") == pytest.approx(18 / 20)


def test_crb_rows_with_the_render_model():
    from tapjump.simulation.render import RenderParams

    from tapjump.validation.crb import crb_centre

    p = RenderParams.preset("realistic", diameter_um=240.0)
    t = _truth(n=20, taps=1)
    f = _as_found(t, offset=(0.5, 0.0, 0.0))
    s = score(f, t, diameter_um=240.0, voxel_um=(24, 12, 12), origin_um=(0, 0, 0), render_params=p)
    crb = crb_centre(p)
    assert s.value("crb_z_um") == pytest.approx(crb[0]) and s.value("crb_x_um") == pytest.approx(crb[2])
    assert s.value("rmse_over_crb_x") == pytest.approx(0.5 / crb[2])
    assert "crb_x_um" not in set(score(f, t, diameter_um=240.0, voxel_um=(24, 12, 12), origin_um=(0, 0, 0))
                                 .table["metric"])


def test_single_sections_are_matched_in_the_plane_and_score_height_and_sign():
    """Four discs cut by the plane at z = 500 um: one with the wrong sign of h, one with |h| 3 um off,
    one outside the [0.1 R, 0.9 R] band; matched on (x, y), so the wrong sign is no missed bead."""
    R, plane = 300.0, 500.0
    h_true = np.array([150.0, -200.0, 100.0, 290.0])
    truth = pd.DataFrame({"tap": 0, "particle": np.arange(4), "x_um": [0.0, 700.0, 1400.0, 2100.0], "y_um": 0.0,
                          "z_um": plane + h_true, "visible": 1.0, "d_D": np.nan, "above": h_true > 0})
    h_found = np.array([150.0, 200.0, 103.0, 290.0])          # bead 1: wrong sign; bead 2: |h| 3 um off
    found = pd.DataFrame({"tap": 0, "particle": np.arange(4), "x_um": truth.x_um, "y_um": 0.0,
                          "z_um": plane + h_found, "h_um": h_found, "sigma_x_um": 1.0, "sigma_y_um": 1.0,
                          "sigma_z_um": 1.0})
    t = score(found, truth, diameter_um=2 * R, voxel_um=(np.nan, 6.0, 6.0), origin_um=(plane, 0.0, 0.0)).table
    v = t.set_index("metric")["value"]
    assert v["recall"] == 1.0 and v["precision"] == 1.0
    assert v["section_n_band"] == 3                             # 290 um = 0.97 R is outside the band
    assert v["section_sign_right"] == pytest.approx(2 / 3)
    assert v["section_abs_h_rmse_D"] == pytest.approx(np.sqrt(9.0 / 3) / 600.0)
    assert v["section_h_rmse_D"] == pytest.approx(np.sqrt((400.0**2 + 9.0) / 3) / 600.0)


def test_face_scores_bin_beads_by_the_distance_of_their_centre_to_the_nearest_face():
    # a 100 x 250 x 250 stack of 24 x 12 x 12 um voxels: the box spans [-12, 2388] in z, [-6, 2994] in y and x
    shape, vox, org, R = (100, 250, 250), (24.0, 12.0, 12.0), (0.0, 0.0, 0.0), 0.5 * D
    mid = 1494.0
    # distance to the top face (z = 2388) in R: outside, in [0, 0.5), in [0.5, 1), whole (the middle)
    dist_R = {"out": [-0.6, -0.2], "0_05": [0.1, 0.3, 0.45], "05_1": [0.7], "whole": [1.6, 2.0, 3.0, 3.5]}
    rows = []
    for name, ds in dist_R.items():
        for d in ds:
            rows.append({"tap": 0, "particle": len(rows), "x_um": mid + 900 * (len(rows) % 2), "y_um": mid,
                         "z_um": 2388.0 - d * R, "r_um": R, "visible": 1.0 if d > 0 else 0.2, "d_D": np.nan,
                         "jumped": False})
    t = pd.DataFrame(rows)
    # x = 2394 lies 2 R from the far x face, y and the other z face farther: the top face is the nearest below 2 R
    f = _as_found(t, sigma=2.0)
    e = np.where(t["z_um"] > 2388.0 - R, 6.0, 2.0)          # cut or outside: 3 sigma; whole: 1 sigma
    f["z_um"] = t["z_um"] + e
    f.loc[0, "x_um"] += 11.0                                  # one error of 5.5 sigma (outside bead)
    s = score(f, t, diameter_um=D, voxel_um=vox, origin_um=org, shape=shape)
    assert [s.value(f"face_{b}_n") for b in ("out", "0_05", "05_1", "whole")] == [2, 3, 1, 4]
    # whole beads: error/sigma 1 in z, 0 in x and y -> rms over the three axes sqrt(1/3)
    assert s.value("face_whole_calib") == pytest.approx(np.sqrt(1 / 3))
    assert s.value("face_0_05_calib") == pytest.approx(np.sqrt(3.0))     # 3 sigma in z only
    assert s.value("face_out_calib") == pytest.approx(np.sqrt((9 * 2 + 5.5**2) / 6))
    assert s.value("face_whole_rmse_D") == pytest.approx(np.sqrt(4 / 3) / D)
    assert s.value("n_over_5sigma") == 1
    assert s.value("face_05_1_calib") == pytest.approx(np.sqrt(3.0))
    # without the shape there are no face scores
    assert "face_out_n" not in set(score(f, t, diameter_um=D, voxel_um=vox, origin_um=org).table["metric"])
