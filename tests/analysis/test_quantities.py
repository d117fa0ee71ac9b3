"""Each analysis quantity against a known answer on synthetic positions (no images)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import trackpy as tp
from analysis_helpers import D, lattice, random_walk, table

from tapjump.errors import ParameterError
from tapjump.analysis import jumpstats
from tapjump.analysis import msd
from tapjump.analysis import vanhove
from tapjump.analysis import voronoi
from tapjump.analysis.io import trajectories


def test_msd_of_a_random_walk_is_3_sigma2_t_within_sampling_error():
    n, sig = 2000, 2.0
    pos = table(random_walk(n=n, taps=30, sigma_um=sig))
    m = msd.msd(pos, diameter_um=D)
    expect = 3 * sig ** 2 * m["lag"]
    # per lag the mean of n*3 squared Gaussian components: relative sd sqrt(2 / (3 n))
    tol = 4 * np.sqrt(2 / (3 * n))
    assert np.all(np.abs(m["msd_um2"] / expect - 1) < tol)
    for ax in "xyz":
        assert np.all(np.abs(m[f"msd_{ax}_um2"] / (sig ** 2 * m["lag"]) - 1) < 4 * np.sqrt(2 / n))
    np.testing.assert_allclose(m["msd_D2"], m["msd_um2"] / D ** 2)
    fit = msd.fit_exponent(m, [(1, 29), (2, 4), (40, 80)])
    assert fit["alpha"].iloc[0] == pytest.approx(1.0, abs=0.03)
    assert np.isnan(fit["alpha"].iloc[2]) and "fewer than 3 lags" in fit["note"].iloc[2]


def test_msd_over_all_origins_equals_trackpy_emsd():
    pos = table(random_walk(n=60, taps=12, seed=3))
    traj = trajectories(pos)
    e = tp.emsd(traj, mpp=1, fps=1, max_lagtime=11, pos_columns=["x", "y", "z"])
    m = msd.msd(pos, diameter_um=D, origin="all")
    np.testing.assert_allclose(m["msd_um2"].to_numpy(), e.to_numpy(), rtol=1e-8)   # trackpy subtracts large coordinates
    # trackpy's van Hove accepts the same table
    wide = traj.set_index(["frame", "particle"])["x"].unstack()
    vh = tp.vanhove(wide, lagtime=1, bins=15)           # (ensemble=True warns under pandas 3: trackpy's own call)
    assert vh.shape == (15, 60) and np.isfinite(vh.to_numpy()).all()
    disp = vanhove.displacements(pos, diameter_um=D)
    assert len(disp) == 60 * 11
    # our per-tap x displacements give trackpy's van Hove: its bins, and each bead's density in them
    edges = np.histogram_bin_edges(disp["dx_um"], bins=15)
    np.testing.assert_allclose(vh.index.to_numpy(), edges[:-1], rtol=1e-12)
    for pid, g in disp.groupby("particle"):
        ours = np.histogram(g["dx_um"], bins=edges, density=True)[0]
        np.testing.assert_allclose(vh[pid].to_numpy(), ours, rtol=1e-9, atol=1e-12)


def test_layer_drift_is_recovered_and_removed():
    rng = np.random.default_rng(1)
    n, T, sig = 1500, 20, 1.0
    xyz = random_walk(n=n, taps=T, sigma_um=sig, seed=1)
    xyz[..., 2] = rng.uniform(0, 2 * D - 1, n)[None, :]       # two layers, heights fixed
    xyz[..., 2] += rng.normal(0, sig, (T, n)).cumsum(0) * 0.01
    upper = xyz[0, :, 2] >= D
    v = np.where(upper, 8.0, -3.0)                               # µm per tap along x, per layer
    xyz[..., 0] += np.arange(T)[:, None] * v[None, :]
    pos = table(xyz)
    dr = msd.layer_drift(pos, diameter_um=D, layer_D=1.0, z0_um=0.0)
    assert dr.groupby("layer")["drift_x_um"].median().to_numpy() == pytest.approx([-3.0, 8.0], abs=0.15)
    raw = msd.msd(pos, diameter_um=D)
    cor = msd.msd(pos, diameter_um=D, drift="layer", layer_D=1.0, z0_um=0.0)
    lag = cor["lag"].to_numpy()
    assert raw["msd_x_um2"].iloc[-1] > 20 * lag[-1] * sig ** 2
    # the median drift per layer has its own error (~1.25 sigma/sqrt(n/2) per tap), small here
    assert np.all(np.abs(cor["msd_x_um2"] / (sig ** 2 * lag) - 1) < 0.12)
    with pytest.raises(ParameterError, match="drift="):
        msd.msd(pos, diameter_um=D, drift="bad")


def test_alpha2_is_zero_for_gaussian_and_one_for_laplace_displacements():
    rng = np.random.default_rng(2)
    n = 4000
    g = pd.DataFrame({"particle": np.arange(n), "dx_um": rng.normal(0, 3, n), "dy_um": rng.normal(0, 3, n),
                      "dz_um": rng.normal(0, 3, n)})
    for comp in ("x", "r"):
        a, err = vanhove.alpha2(g, component=comp, bootstrap=200)
        assert 0 < err < 0.1
        assert abs(a) < 4 * err
    lap = g.assign(dx_um=rng.laplace(0, 2, n))
    a, err = vanhove.alpha2(lap, component="x", bootstrap=200)
    assert a == pytest.approx(1.0, abs=4 * err) and err < 0.3
    assert abs(a) > 4 * err            # and it is told apart from a Gaussian


def test_van_hove_gaussian_fit_and_windows():
    pos = table(random_walk(n=800, taps=13, sigma_um=2.5, seed=4))
    disp = vanhove.displacements(pos, diameter_um=D)
    assert len(disp) == 800 * 12 and {"tap", "particle", "x_um", "y_um", "z_um", "d_D"} <= set(disp.columns)
    win = vanhove.windows(disp["tap"])
    assert win == {"early": (1, 4), "late": (9, 12)}
    assert vanhove.windows([5]) == {"early": (5, 5)}
    hist, fits = vanhove.van_hove(disp, win=win, bins=31, bootstrap=50)
    f = fits.set_index(["window", "component"])
    for w in ("early", "late"):
        for c in "xyz":
            assert f.loc[(w, c), "fit_sigma_um"] == pytest.approx(2.5, rel=0.05)
            assert abs(f.loc[(w, c), "alpha2"]) < 4 * f.loc[(w, c), "alpha2_err"]
    h = hist[(hist.window == "early") & (hist.component == "x")]
    assert (h["density"] * (h["hi_um"] - h["lo_um"])).sum() == pytest.approx(1.0, abs=0.01)


def test_threshold_jumps_counts_planted_jumps_and_reports_ambiguous():
    xyz = random_walk(n=300, taps=10, sigma_um=1.0, seed=5)
    xyz[4:, 7, 2] -= 0.4 * D          # a jump of 0.4 D down at tap 4
    xyz[6:, 9, 0] += 0.3 * D          # 0.3 D sideways at tap 6
    xyz[8:, 11, 1] += 0.2 * D         # ambiguous
    pos = table(xyz)
    cat, amb = jumpstats.threshold_jumps(pos, diameter_um=D)
    assert list(zip(cat.tap, cat.particle)) == [(4, 7), (6, 9)]
    assert bool(cat.downward.iloc[0]) and not bool(cat.downward.iloc[1])
    assert cat["z_before_um"].iloc[0] - cat["z_um"].iloc[0] == pytest.approx(0.4 * D, abs=10)
    assert list(zip(amb.tap, amb.particle)) == [(8, 11)]
    disp = vanhove.displacements(pos, diameter_um=D)
    per = jumpstats.per_tap(cat, disp)
    assert per["cumulative"].iloc[-1] == 2 and per.set_index("tap").loc[4, "n_jumps"] == 1
    s = jumpstats.summary(cat, per, early_taps=5, n_ambiguous=len(amb))
    assert s["n_jumps"] == 2 and s["n_early"] == 1 and s["fraction_early"] == 0.5 and s["n_ambiguous"] == 1
    assert s["rate"] == pytest.approx(2 / (300 * 9)) and s["early_complete"]
    assert not jumpstats.summary(cat, per)["early_complete"]       # 9 taps do not reach tap 250
    lengths, dirs = jumpstats.length_direction(cat)
    assert lengths["count"].sum() == 2 and dirs["count"].iloc[0] == 1 and dirs["count"].sum() == 2


def test_jump_definitions_count_falls_rolls_and_rises_apart():
    xyz = random_walk(n=300, taps=10, sigma_um=1.0, seed=5)
    xyz[4:, 7, 2] -= 0.4 * D          # a fall of 0.4 D at tap 4
    xyz[6:, 9, 0] += 0.3 * D          # a roll: 0.3 D sideways, 0.1 D down, at tap 6
    xyz[6:, 9, 2] -= 0.1 * D
    xyz[7:, 12, 2] += 0.5 * D         # 0.5 D upwards at tap 7: no definition takes it
    xyz[8:, 13, 1] += 0.5 * D         # 0.5 D sideways, 0.3 D down at tap 8
    xyz[8:, 13, 2] -= 0.3 * D
    disp = vanhove.displacements(table(xyz), diameter_um=D)
    t = jumpstats.by_definition(disp, diameter_um=D, early_taps=5).set_index("definition")
    assert set(t["region"]) == {"any"}                              # images give no free surface
    assert t.loc["d025", "count"] == 3 and t.loc["d025", "early"] == 1
    assert t.loc["d045", "count"] == 1                              # only the 0.58 D one
    assert t.loc["d025_down", "count"] == 1                         # only the fall
    assert t.loc["d025", "early_share"] == pytest.approx(1 / 3)


def test_rate_against_gamma_excludes_taps_under_lift_off():
    per = pd.DataFrame({"tap": np.arange(1, 9), "n_beads": 100, "n_jumps": [0, 5, 1, 2, 0, 4, 6, 0]})
    gamma = pd.DataFrame({"tap": np.arange(1, 9), "gamma": [0.8, 2.0, 2.1, 4.0, 0.9, 4.1, 6.0, 6.1]})
    tab, note = jumpstats.rate_vs_gamma(per, gamma, bins=2)
    assert note["n_excluded"] == 2 and note["excluded_taps"] == [1, 5]
    assert tab["n_taps"].sum() == 6 and tab["n_jumps"].sum() == 1 + 5 + 2 + 4 + 6
    assert tab["rate"].iloc[0] == pytest.approx((5 + 1 + 2) / 300)


@pytest.mark.parametrize("kind, phi", [("fcc", np.pi / (3 * np.sqrt(2))), ("sc", np.pi / 6 / 1.1 ** 3)])
def test_voronoi_packing_fraction_of_lattices(kind, phi):
    a = D * (np.sqrt(2) if kind == "fcc" else 1.1)
    pts = lattice(kind, n=6, spacing_um=a)
    rng = np.random.default_rng(0)
    pts = pts + rng.normal(0, 1e-3, pts.shape)          # break Qhull's degeneracy, not the volumes
    pos = table(pts[None])
    cells = voronoi.voronoi_cells(pos, diameter_um=D, edge_D=1.0)
    assert len(cells) > 50
    assert (cells["hull_distance_D"] >= 1.0).all()
    np.testing.assert_allclose(cells["phi_local"], phi, rtol=1e-4)
    s = voronoi.phi_summary(cells, diameter_um=D)
    assert s["phi"].iloc[0] == pytest.approx(phi, rel=1e-4)


def test_cage_breaks_only_where_a_bead_changed_neighbours():
    from packing_helpers import packing

    pts = packing(250, seed=1)
    T = 3
    xyz = np.repeat(pts[None], T, axis=0) + np.random.default_rng(0).normal(0, 0.01, (T, len(pts), 3))
    hd = voronoi._hull_distance(pts) / D
    inner = np.flatnonzero(hd > 1.5)
    a, b = inner[0], inner[np.argmax(np.linalg.norm(pts[inner] - pts[inner[0]], axis=1))]
    xyz[2, a], xyz[2, b] = pts[b].copy(), pts[a].copy()      # two far-apart beads swap places at tap 2
    beads, per = voronoi.neighbour_changes(table(xyz), diameter_um=D)
    assert list(per["tap"]) == [1, 2]
    assert per["n_broken"].iloc[0] == 0
    broken = set(beads[(beads.tap == 2) & beads.broken].particle)
    assert {a, b} <= broken
    # their old and new neighbours see them leave and arrive; nobody else changes
    assert per["n_broken"].iloc[1] == len(broken) and len(broken) < 40
