"""Acceptance of the analysis: every quantity from the tracker's output against the same quantity from truth.

One small simulated packing (96 beads, the model of ``tapjump simulate``) is rendered with the
realistic preset (coarse voxels to keep the test short) and tracked; the analysis then runs on
the tracker's folder and on the rendered folder's ``truth.parquet``.  Tracker particles are
relabelled with the truth particle they match (optimal assignment within 0.5 R per tap, the
majority over taps), and each quantity is computed by the same function on the same beads.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import trackpy as tp
from analysis_helpers import relabel_to_truth

from tapjump.analysis import AnalysisConfig, analyze, load_experiment
from tapjump.analysis import jumpstats
from tapjump.analysis import msd
from tapjump.analysis import vanhove
from tapjump.analysis import voronoi

D = 600.0
VOX = (48.0, 24.0, 24.0)

# simulating, rendering and tracking the sequence takes about 30 s on 2 cores (the module ~45 s)
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    from tapjump.simulation.render import RenderParams, render_sequence
    from tapjump.simulation.simulator.run import simulate
    from tapjump.simulation.simulator.tap import SimConfig

    from tapjump.acquisition import open_sequence
    from tapjump.tracking import TrackConfig, track

    root = tmp_path_factory.mktemp("analysis_e2e")
    # the scene is pinned to the deterministic tap map (noise 0): this seed's
    # 8 taps then hold the jumps the jump-statistics assertions need
    run = simulate(SimConfig(n=96, box=8.0, taps=8, eps=0.08, seed=4, noise=0.0, checkpoint_every=100),
                   root / "run", progress=False)
    p = RenderParams.preset("realistic", container_diameter_um=None, voxel_um=VOX)
    seq_dir = render_sequence(run, root / "seq", params=p)
    track(open_sequence(seq_dir), root / "trk", config=TrackConfig(psf_sigma_um=(p.psf_sigma_z_um, p.psf_sigma_xy_um)),
          progress=False)
    return root


@pytest.fixture(scope="module")
def pair(tracked):
    trk = load_experiment(tracked / "trk")
    tru = load_experiment(tracked / "seq")
    found, truth = relabel_to_truth(trk.positions, tru.positions, gate_um=0.25 * D)
    return trk, tru, found, truth


def test_inputs_are_read_with_their_images(pair, tracked):
    trk, tru, found, truth = pair
    assert trk.kind == "tracked" and tru.kind == "truth" and trk.diameter_um == D
    assert trk.sequence_path == tracked / "seq" and tru.sequence_path == tracked / "seq"
    assert list(trk.taps) == list(range(9)) and trk.catalogue is not None
    # most beads are found and matched at every tap
    assert found.groupby("tap").size().min() >= 0.7 * tru.positions.groupby("tap").size().min()
    assert len(found) == len(truth)


def test_msd_matches_truth_within_5_percent_at_the_longest_lag(pair):
    _, _, found, truth = pair
    for drift in ("raw", "layer"):
        a = msd.msd(found, diameter_um=D, drift=drift)
        b = msd.msd(truth, diameter_um=D, drift=drift)
        assert a["lag"].iloc[-1] == b["lag"].iloc[-1] == 8
        rel = abs(a["msd_um2"].iloc[-1] / b["msd_um2"].iloc[-1] - 1)
        assert rel < 0.05, (drift, rel)
        assert a["n"].iloc[-1] == b["n"].iloc[-1] >= 50
        # the motion is well above the localisation error: lag-1 MSD of order 10^2 um^2
        assert b["msd_um2"].iloc[0] > 50


def test_alpha2_matches_truth_within_sampling_error(pair):
    _, _, found, truth = pair
    da = vanhove.displacements(found, diameter_um=D, drift="layer")
    db = vanhove.displacements(truth, diameter_um=D, drift="layer")
    win = vanhove.windows(db["tap"])
    assert win == vanhove.windows(da["tap"]) and set(win) == {"early", "late"}
    _, fa = vanhove.van_hove(da, win=win, bootstrap=200)
    _, fb = vanhove.van_hove(db, win=win, bootstrap=200)
    m = fa.merge(fb, on=["window", "component"], suffixes=("_trk", "_true"))
    err = np.hypot(m["alpha2_err_trk"], m["alpha2_err_true"])
    assert (err > 0).all()
    assert (np.abs(m["alpha2_trk"] - m["alpha2_true"]) <= err).all(), m[["window", "component", "alpha2_trk",
                                                                         "alpha2_true", "alpha2_err_true"]]
    # the spread of the displacements agrees too (the motion is far above the localisation error; the
    # Gaussian *core* is not compared: the floor layer does not move at all in the model, a spike at 0
    # that the tracker's ~0.3 um displacement noise widens)
    np.testing.assert_allclose(m["std_um_trk"], m["std_um_true"], rtol=0.05)


def test_jump_counts_match_truth_within_sampling_error(pair):
    trk, tru, found, truth = pair
    ja, _ = jumpstats.threshold_jumps(found, diameter_um=D)
    jb, _ = jumpstats.threshold_jumps(truth, diameter_um=D)
    assert len(jb) >= 3                              # the test has jumps to count
    assert abs(len(ja) - len(jb)) <= np.sqrt(len(jb))
    # the tracker's own catalogue against the true jumps it is scored on (tapjump.validation.score: at least half
    # of the bead inside the imaged volume): equal within the Poisson error
    t = tru.positions
    n_true = int((t["jumped"] & (t["visible"] >= 0.5)).sum())
    cat = trk.catalogue[trk.catalogue["d_D"] >= 0.25]
    assert abs(len(cat) - n_true) <= np.sqrt(n_true)
    # per tap, and the downward direction of every jump
    pa = jumpstats.per_tap(ja, vanhove.displacements(found, diameter_um=D))
    pb = jumpstats.per_tap(jb, vanhove.displacements(truth, diameter_um=D))
    assert np.abs(pa["cumulative"] - pb["cumulative"]).max() <= np.sqrt(len(jb))


def test_voronoi_phi_and_cage_breaks_match_truth(pair):
    _, _, found, truth = pair
    ca = voronoi.voronoi_cells(found, diameter_um=D)
    cb = voronoi.voronoi_cells(truth, diameter_um=D)
    pa, pb = voronoi.phi_summary(ca, diameter_um=D), voronoi.phi_summary(cb, diameter_um=D)
    m = pa.merge(pb, on="tap", suffixes=("_trk", "_true"))
    assert len(m) == 9 and (m["n_cells_true"] >= 10).all()
    assert 0.45 < m["phi_true"].mean() < 0.65
    assert (np.abs(m["phi_trk"] - m["phi_true"]) < 2 * m["phi_err_true"]).all()
    _, ka = voronoi.neighbour_changes(found, diameter_um=D)
    _, kb = voronoi.neighbour_changes(truth, diameter_um=D)
    na, nb = ka["n_broken"].sum(), kb["n_broken"].sum()
    assert nb > 0 and abs(na - nb) <= 2 * np.sqrt(nb)


def test_analyze_writes_every_table_figure_and_the_report(tracked):
    res = analyze(tracked / "trk", config=AnalysisConfig(bootstrap=50), progress=False)
    out = res.out
    assert out == tracked / "trk" / "analysis"
    for name in ("msd", "msd_fits", "vanhove", "vanhove_fits", "jumps", "jumps_per_tap", "voronoi_cells", "phi_tap",
                 "cage_tap", "trajectories", "displacements", "jump_definitions"):
        assert (out / f"{name}.parquet").is_file() and (out / f"{name}.csv").is_file()
    defs = pd.read_parquet(out / "jump_definitions.parquet").set_index("definition")
    raw = res.tables["displacements"]
    raw = raw[raw["drift"] == "raw"]
    assert defs.loc["d025", "count"] == int(((raw["d_D"] >= 0.25) & (raw["dz_um"] < 0)).sum())
    assert "| size | direction | count | early | early_share |" in (out / "report.md").read_text()
    for png in ("msd.png", "vanhove.png", "jumps.png", "voronoi.png", "gallery/contact_sheet.png"):
        assert (out / png).stat().st_size > 10_000
    gal = pd.read_parquet(out / "gallery.parquet")
    assert len(gal) == len(res.tables["jumps"]) >= 1 and all((out / "gallery" / f).is_file() for f in gal["png"])
    side = json.loads((out / "analysis.json").read_text())
    assert AnalysisConfig.from_dict(side["config"]) == AnalysisConfig(bootstrap=50)
    assert side["input"]["kind"] == "tracked" and side["summary"]["jumps"]["n_jumps"] == len(res.tables["jumps"])
    text = (out / "report.md").read_text()
    assert "![MSD](msd.png)" in text and "gallery/contact_sheet.png" in text and '"bootstrap": 50' in text
    assert "no tap intensity Gamma" in text
    # per-bead tables carry the common keys, and trackpy reads the written trajectories
    for name in ("voronoi_cells", "displacements", "jumps", "cage"):
        assert {"tap", "particle", "x_um", "y_um", "z_um"} <= set(pd.read_parquet(out / f"{name}.parquet").columns)
    # nothing is left behind under a temporary name
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".analysis")]


# trackpy 0.7 calls DataFrame.sum(1) (emsd with gaps) and rename(inplace=True) (compute_drift), which
# pandas 3 flags for pandas 4: only those warnings raised from trackpy's own code are let through
@pytest.mark.filterwarnings("ignore::pandas.errors.Pandas4Warning:trackpy")
def test_trackpy_reads_the_written_trajectories(tracked):
    res = analyze(tracked / "trk", tracked / "an_tp", config=AnalysisConfig(bootstrap=0), progress=False,
                  gallery=False)
    traj = pd.read_parquet(res.out / "trajectories.parquet")
    assert traj.groupby("particle").size().min() < 9          # beads come and go: gaps trackpy must handle
    e = tp.emsd(traj, mpp=1, fps=1, max_lagtime=8, pos_columns=["x", "y", "z"])
    ours = msd.msd(res.experiment.positions, diameter_um=D, origin="all")
    # with gaps trackpy weights each bead by its "independent measurements", we weight every displacement
    # alike: close, not equal; on the beads seen at every tap the two are the same average
    np.testing.assert_allclose(e.to_numpy(), ours["msd_um2"].to_numpy(), rtol=0.1)
    full = traj.groupby("particle").filter(lambda g: len(g) == 9)
    e = tp.emsd(full, mpp=1, fps=1, max_lagtime=8, pos_columns=["x", "y", "z"])
    ours = msd.msd(full[["tap", "particle", "x_um", "y_um", "z_um"]], diameter_um=D, origin="all")
    np.testing.assert_allclose(e.to_numpy(), ours["msd_um2"].to_numpy(), rtol=1e-9)
    # trackpy's drift (mean step of the beads seen in consecutive frames, summed) from our displacements
    drift = tp.compute_drift(traj, pos_columns=["x", "y", "z"])
    steps = vanhove.displacements(res.experiment.positions, diameter_um=D).groupby("tap")[["dx_um", "dy_um",
                                                                                           "dz_um"]].mean().cumsum()
    np.testing.assert_allclose(drift[["x", "y", "z"]].to_numpy(), steps.to_numpy(), rtol=1e-9, atol=1e-9)


def test_cli_analyze_on_the_truth_with_gamma_from_a_taplog(tracked, tmp_path, capsys):
    from tapjump.acquisition.taplog import G_N

    from tapjump.cli import main

    # an accelerometer trace: 8 half-sine taps, the 3rd and 6th under lift-off (Gamma 0.7)
    fs, period, tau = 5000.0, 0.2, 5e-3
    gam = np.array([4.0, 5.0, 0.7, 6.0, 4.5, 0.7, 5.5, 6.5])
    t = np.arange(0.0, 0.1 + len(gam) * period + 0.1, 1 / fs)
    a = np.full(t.size, G_N) + np.random.default_rng(0).normal(0, 0.01 * G_N, t.size)
    for k, g in enumerate(gam):
        u = t - (0.1 + k * period)
        m = (u >= 0) & (u <= tau)
        a[m] -= g * G_N * np.sin(np.pi * u[m] / tau)
    log = tmp_path / "accel.csv"
    pd.DataFrame({"time_s": t, "accel_ms2": a}).to_csv(log, index=False)
    rc = main(["analyze", str(tracked / "seq"), "--out", str(tmp_path / "an"), "--taplog", str(log), "-q",
               "--set", "bootstrap=20", "--set", "gamma_bins=3", "--no-gallery"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "taps at or under the lift-off threshold" in text and "[3, 6]" in text
    g = pd.read_parquet(tmp_path / "an" / "jump_gamma.parquet")
    assert g["n_taps"].sum() == 6 and g["gamma_mean"].min() > 1
    side = json.loads((tmp_path / "an" / "analysis.json").read_text())
    assert side["input"]["kind"] == "truth" and side["summary"]["jump_gamma_note"]["excluded_taps"] == [3, 6]


def test_msd_exponent_jump_lengths_directions_and_rate_against_gamma_match_truth(pair):
    _, _, found, truth = pair
    fa = msd.fit_exponent(msd.msd(found, diameter_um=D, drift="layer"), [(1, 8)]).iloc[0]
    fb = msd.fit_exponent(msd.msd(truth, diameter_um=D, drift="layer"), [(1, 8)]).iloc[0]
    assert abs(fa["alpha"] - fb["alpha"]) < 0.02 < fb["alpha_err"]        # far inside the fit's own error
    ja, _ = jumpstats.threshold_jumps(found, diameter_um=D)
    jb, _ = jumpstats.threshold_jumps(truth, diameter_um=D)
    m = ja.merge(jb, on=["tap", "particle"], suffixes=("_trk", "_true"))
    assert len(m) == len(jb)
    vis = truth.set_index(["tap", "particle"])["visible"].reindex(pd.MultiIndex.from_frame(m[["tap", "particle"]]))
    whole = vis.to_numpy() >= 0.99
    assert whole.sum() >= 2
    # lengths to 3 µm for beads wholly inside the volume; a bead cut by the border (0.6 visible) to 0.05 D
    np.testing.assert_allclose(m["d_D_trk"][whole], m["d_D_true"][whole], atol=0.005)
    np.testing.assert_allclose(m["d_D_trk"], m["d_D_true"], atol=0.05)
    np.testing.assert_array_equal(m["downward_trk"], m["downward_true"])
    la, da = jumpstats.length_direction(ja)
    lb, db = jumpstats.length_direction(jb)
    np.testing.assert_array_equal(da["count"], db["count"])
    # a made-up Gamma per tap, taps 4 and 7 under lift-off: same rates within their Poisson errors
    gamma = pd.DataFrame({"tap": np.arange(1, 9), "gamma": [3.0, 3.5, 4.0, 0.8, 4.5, 5.0, 0.9, 6.0]})
    ra, na = jumpstats.rate_vs_gamma(jumpstats.per_tap(ja, vanhove.displacements(found, diameter_um=D)), gamma,
                                     bins=2)
    rb, nb = jumpstats.rate_vs_gamma(jumpstats.per_tap(jb, vanhove.displacements(truth, diameter_um=D)), gamma,
                                     bins=2)
    assert na["excluded_taps"] == nb["excluded_taps"] == [4, 7]
    assert (np.abs(ra["rate"] - rb["rate"]) <= np.hypot(ra["rate_err"], rb["rate_err"])).all()
