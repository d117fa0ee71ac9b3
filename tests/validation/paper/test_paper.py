"""``tapjump paper``: the statistics on known cases, and the quick version end to end against its run data."""

from __future__ import annotations

import json
import math
import os
import shutil

import numpy as np
import pandas as pd
import pytest

from tapjump.errors import ParameterError
from tapjump.validation.paper.config import MODES, PaperConfig, run_dir, run_status
from tapjump.validation.paper.run import paper, run_simulations
from tapjump.validation.paper.stats import difference_se, mean_se, verdict
from tapjump.validation.paper.report import final_phi, gaussian_fit


# ---------------------------------------------------------------------------------------------- known cases
def test_mean_se_known_values():
    m, se = mean_se([1.0, 2.0, 3.0, 4.0])
    assert m == 2.5
    # s = sqrt(((1.5^2 + 0.5^2) * 2) / 3) = sqrt(5/3); se = s / 2
    assert se == pytest.approx(math.sqrt(5.0 / 3.0) / 2.0, rel=1e-12)
    m1, se1 = mean_se([0.58])
    assert m1 == 0.58 and math.isnan(se1)
    assert all(math.isnan(v) for v in mean_se([]))


def test_difference_se_adds_in_quadrature():
    d, se = difference_se([0.58, 0.59, 0.60], [0.57, 0.57, 0.57])
    assert d == pytest.approx(0.02, abs=1e-12)
    assert se == pytest.approx(0.01 / math.sqrt(3.0), rel=1e-9)  # s = 0.01, second sample exact
    d, se = difference_se([1.0, 3.0], [0.0, 2.0])
    assert d == 1.0 and se == pytest.approx(math.hypot(1.0, 1.0), rel=1e-12)
    assert math.isnan(difference_se([1.0], [0.0, 2.0])[1])


def test_verdict_two_standard_errors():
    assert verdict(0.0019, 0.001, +1) == "the data do not show it"
    assert verdict(0.0021, 0.001, +1) == "agrees"
    assert verdict(-0.0021, 0.001, +1) == "contradicts"
    assert verdict(-0.0021, 0.001, -1) == "agrees"
    assert verdict(0.01, math.nan, +1).startswith("cannot tell")


def test_log_helpers_on_known_values():
    from tapjump.validation.paper.stats import dex, geometric_ratio, log_taps, loglog_slope

    assert log_taps(100, n=3).tolist() == [1, 10, 100] and log_taps(1).tolist() == [1]
    assert dex([10.0, 1.0, 0.0], [1.0, 10.0, 5.0]) == pytest.approx(1.0)        # the 0 entry is left out
    assert geometric_ratio([4.0, 1.0], [1.0, 1.0]) == pytest.approx(2.0)
    t = np.arange(1, 50)
    assert loglog_slope(t, 3 * t ** 0.67) == pytest.approx(0.67)
    assert math.isnan(dex([0.0], [1.0])) and math.isnan(loglog_slope([1.0], [1.0]))


def test_final_phi_is_mean_of_last_fraction():
    phi = np.arange(101, dtype=float)  # T = 100, last 1% = taps 99, 100
    assert final_phi(phi, 0.01) == 99.5
    assert final_phi(phi, 0.1) == pytest.approx(np.mean(np.arange(90, 101)))


def test_gaussian_fit_recovers_a_gaussian_and_sees_laplace_tails():
    rng = np.random.default_rng(3)
    g = gaussian_fit(rng.normal(0.01, 0.003, 200_000))
    assert g["sigma"] == pytest.approx(0.003, rel=0.02)
    assert g["mu"] == pytest.approx(0.01, abs=5e-5)
    assert 0.8 < g["tail3_ratio"] < 1.25
    assert abs(g["kurtosis_excess"]) < 0.1
    lap = gaussian_fit(rng.laplace(0.0, 0.003, 200_000))
    assert lap["tail3_ratio"] > 3  # heavy tails against the fitted core
    assert lap["kurtosis_excess"] == pytest.approx(3.0, abs=0.3)
    assert math.isnan(gaussian_fit(np.zeros(5))["sigma"])


def test_config_validation_and_round_trip():
    cfg = PaperConfig.quick_config()
    assert PaperConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ParameterError, match="seeds"):
        PaperConfig(seeds=0).validate()
    with pytest.raises(ParameterError, match="hist_taps"):
        PaperConfig(taps=100, hist_taps=(1, 250)).validate()
    full = PaperConfig()
    assert (full.n, full.taps, full.eps, full.seeds) == (4096, 10000, 0.05, 3)
    assert full.sim_config("inhibit", 2).inhibit_jumps and not full.sim_config("jumps", 2).inhibit_jumps


def test_compaction_runs_are_the_seeds_past_the_full_ones():
    full = PaperConfig()
    assert (full.compaction_seeds, full.compaction_taps, full.compaction_at) == (8, 1000, (50, 100, 250, 1000))
    assert full.all_seeds == 8 and [full.run_taps(s) for s in (0, 2, 3, 7)] == [10000, 10000, 1000, 1000]
    assert full.sim_config("jumps", 3).taps == 1000 and full.sim_config("inhibit", 2).taps == 10000
    assert PaperConfig(compaction_seeds=2).all_seeds == 3        # never fewer runs than the full ones
    for kw, match in ((dict(compaction_seeds=0), "compaction_seeds"), (dict(compaction_taps=10001), "compaction_taps"),
                      (dict(compaction_at=(50, 1001)), "compaction_at"), (dict(compaction_at=()), "compaction_at"),
                      (dict(compaction_window=0), "compaction_window")):
        with pytest.raises(ParameterError, match=match):
            PaperConfig(**kw).validate()


def test_cli_clips_the_compaction_taps_to_the_run_length(tmp_path, monkeypatch):
    import tapjump.validation.paper.run as runmod
    from tapjump.cli import main

    seen = {}
    monkeypatch.setattr(runmod, "paper", lambda cfg, out, **kw: seen.setdefault("cfg", cfg) and tmp_path / "r.md")
    assert main(["paper", "--taps", "200", "--compaction-seeds", "5", "--out", str(tmp_path / "p")]) == 0
    cfg = seen["cfg"]
    assert (cfg.taps, cfg.compaction_taps, cfg.compaction_at, cfg.compaction_seeds) == (200, 200, (50, 100), 5)
    cfg.validate()


def test_cli_registers_paper():
    from tapjump.cli import build_parser

    args = build_parser().parse_args(["paper", "--quick", "--out", "x", "--workers", "2"])
    assert args.quick and args.workers == 2 and args.func.__name__ == "_paper"


# ---------------------------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    from tapjump.cli import main

    out = tmp_path_factory.mktemp("paper") / "quick"
    assert main(["paper", "--quick", "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    return out


def _phi(out, mode, seed) -> pd.DataFrame:
    return pd.read_csv(run_dir(out, mode, seed) / "phi.csv")


def test_quick_writes_every_output(quick):
    out = quick
    # the segment's tracker is given the renderer's PSF (estimating it would take minutes)
    render = json.loads((out / "segment" / "images" / "render.json").read_text())
    tracker = json.loads((out / "segment" / "track" / "tapjump.json").read_text())["settings"]["config"]
    assert tracker["psf_sigma_um"] == [render["psf_sigma_z_um"], render["psf_sigma_xy_um"]]
    for name in ("report.md", "paper.json", "results.json", "phi_table.csv"):
        assert (out / name).is_file()
    for fig in ("phi", "dx_hist", "trajectory", "jumps", "msd"):
        png = out / "figures" / f"{fig}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "paper.json").read_text()) == PaperConfig.quick_config().to_dict()
    for mode in MODES:
        for seed in range(2):
            assert run_status(run_dir(out, mode, seed), PaperConfig.quick_config().sim_config(mode, seed)) == \
                ("done", 40)


def test_runs_ran_in_parallel(quick):
    """Two workers share the six runs (dask's default batching would hand them all to one worker)."""
    out = quick
    ran = json.loads((out / "results.json").read_text())["simulated_this_call"]
    assert len(ran) == 6 and all(r["after"] == "done" for r in ran)  # 2 full + 1 compaction seed per mode
    pids = {r["pid"] for r in ran}
    assert len(pids) == 2 and os.getpid() not in pids      # two worker processes, neither this one


def test_phi_table_equals_phi_csv(quick):
    out = quick
    table = pd.read_csv(out / "phi_table.csv")
    report = (out / "report.md").read_text()
    assert sorted(table["tap"].unique()) == [0, 1, 10, 40]
    for mode in MODES:
        per_seed = [_phi(out, mode, s).set_index("tap")["phi_bulk"] for s in range(2)]
        for t in (0, 1, 10, 40):
            row = table[(table["mode"] == mode) & (table["tap"] == t)].iloc[0]
            vals = [p[t] for p in per_seed]
            assert row["seed0"] == vals[0] and row["seed1"] == vals[1]
            assert row["mean"] == pytest.approx(np.mean(vals), abs=1e-15)
            assert row["se"] == pytest.approx(abs(vals[0] - vals[1]) / 2.0, rel=1e-9)  # n = 2: se = |a - b| / 2
    line = next(li for li in report.splitlines() if li.startswith("| 40 |"))
    for mode in MODES:
        vals = [_phi(out, mode, s).set_index("tap")["phi_bulk"][40] for s in range(2)]
        assert f"{np.mean(vals):.5f} +- {abs(vals[0] - vals[1]) / 2:.5f}" in line


def test_final_phi_difference_and_its_wording(quick):
    out = quick
    # 40 taps: the last 1% is round(0.4) -> at least 1 tap, i.e. taps 39..40
    fin = {m: [_phi(out, m, s)["phi_bulk"].to_numpy()[39:].mean() for s in range(2)] for m in MODES}
    d = np.mean(fin["jumps"]) - np.mean(fin["inhibit"])
    se = math.hypot(abs(fin["jumps"][0] - fin["jumps"][1]) / 2, abs(fin["inhibit"][0] - fin["inhibit"][1]) / 2)
    report = (out / "report.md").read_text()
    assert f"**Final Phi, with jumps minus inhibited: {d:.4f} +- {se:.4f}**" in report
    res = json.loads((out / "results.json").read_text())
    assert res["summary"]["final_phi_diff"]["diff"] == pytest.approx(d, abs=1e-14)
    assert res["summary"]["final_phi_diff"]["se"] == pytest.approx(se, rel=1e-9)
    if abs(d) < 2 * se:
        assert "**the data do not show**" in report
    else:
        assert "the data do not show" not in report.split("**Final Phi")[1].split("\n")[0]


def test_jump_counts_equal_phi_csv(quick):
    out = quick
    res = json.loads((out / "results.json").read_text())
    for mode in MODES:
        tot = [int(_phi(out, mode, s)["jumps_025"].sum()) for s in range(2)]
        assert res["summary"]["modes"][mode]["jumps_total_per_seed"] == tot
        early = [int(_phi(out, mode, s).query("tap <= 10")["jumps_025"].sum()) for s in range(2)]
        assert res["summary"]["modes"][mode]["jumps_early"][0] == pytest.approx(np.mean(early))
    # the statement table is in the report, one row per statement
    report = (out / "report.md").read_text()
    assert "| statement (PRL) | paper | measured here | verdict |" in report
    assert len(res["paper_table"]) >= 15


def test_jump_regions_add_up_to_the_jump_count(quick):
    out = quick
    res = json.loads((out / "results.json").read_text())
    for mode in MODES:
        M = res["summary"]["modes"][mode]
        g = M["jump_regions"]
        total = sum(g[name]["total"][0] for name in ("floor", "near floor", "bulk", "surface"))
        assert total == pytest.approx(M["jumps_total"][0], abs=1e-9)  # every jump has one region
        assert g["top layer"]["total"][0] <= g["surface"]["total"][0]
        falls, down = [], []
        for s in range(2):
            j = pd.read_parquet(run_dir(out, mode, s) / "jumps.parquet")
            j = j[(j["tap"] >= 1) & (j["tap"] <= 40) & (j["d_D"] >= 0.25) & (j["dz_D"] < 0)]
            falls.append(int((j["dz_D"] <= -0.25).sum()))
            down.append(float((-j["dz_D"] > np.sqrt(np.maximum(j["d_D"] ** 2 - j["dz_D"] ** 2, 0))).mean())
                        if len(j) else np.nan)
        assert M["falls"][0] == pytest.approx(np.mean(falls))
        if np.all(np.isfinite(down)):
            assert M["mostly_down_fraction"][0] == pytest.approx(np.mean(down))
    report = (out / "report.md").read_text()
    assert "| mode | bulk slab | surface (top 6 R) |" in report
    assert "| ... as the fall of a bead into a hole below it |" in report


def test_segment_rendered_and_tracked(quick):
    out = quick
    seg = json.loads((out / "results.json").read_text())["segment"]
    assert seg is not None and seg["preset"] == "realistic"
    assert len(seg["taps"]) == 3 and seg["n_beads"] > 5
    assert seg["score"]["recall"] > 0.8  # the tracker finds the beads of the rendered images
    truth = pd.read_parquet(out / "segment" / "images" / "truth.parquet")
    jump = seg["jump"]
    row = truth[(truth["tap"] == jump["tap"]) & (truth["particle"] == jump["sphere"])]
    assert len(row) and row["d_D"].max() == pytest.approx(jump["d_D"], rel=1e-6)  # the chosen jump is imaged


def test_rerun_skips_finished_runs(quick):
    out = quick
    stamps = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/phi.csv")}
    table = run_simulations(PaperConfig.quick_config(), out, workers=2, progress=False)
    assert (table["before"] == "done").all() and (table["seconds"] == 0).all()
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps


def test_report_from_finished_runs_names_the_missing(quick, tmp_path):
    out = quick
    copy = tmp_path / "copy"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("segment"))
    cfg = PaperConfig.quick_config(seeds=3)
    report = paper(cfg, copy, simulate=False, segment=False, progress=False).read_text()
    # seed 2 ran only the 20 compaction taps; as a full run it is unfinished, and named so
    assert "**Missing runs (not used in any number below):** jumps_seed2 (partial, 20 of 40 taps), " \
           "inhibit_seed2 (partial, 20 of 40 taps)" in report
    assert "Used: with jumps seeds [0, 1], inhibited seeds [0, 1]." in report


def test_foreign_run_is_refused(quick, tmp_path):
    out = quick
    p = tmp_path / "runs" / "jumps_seed0"
    shutil.copytree(run_dir(out, "jumps", 0), p)
    meta = json.loads((p / "run.json").read_text())
    meta["config"]["eps"] = 0.1
    (p / "run.json").write_text(json.dumps(meta))
    with pytest.raises(ParameterError, match="other parameters"):
        run_simulations(PaperConfig.quick_config(), tmp_path, workers=1, progress=False)


def test_segment_retracked_after_a_tracker_change(quick, tmp_path):
    from tapjump.validation.paper.segment import render_and_track

    out = quick
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    saved = copy / "segment" / "track" / "tapjump.json"
    manifest = json.loads(saved.read_text())
    cfg = manifest["settings"]["config"]
    cfg["search_range_D"] = cfg["search_range_D"] + 0.01  # as if the tracker's defaults had changed
    saved.write_text(json.dumps(manifest))
    images = sorted((copy / "segment" / "images").glob("*.tif"))
    before = [(p.name, p.stat().st_ino, p.stat().st_mtime_ns) for p in images]
    info = render_and_track(PaperConfig.quick_config(), copy, run_dir(copy, "jumps", 0), progress=False)
    assert json.loads(saved.read_text())["settings"]["config"]["search_range_D"] == \
        pytest.approx(cfg["search_range_D"] - 0.01)
    assert info["score"]["recall"] > 0.8                    # the taps were tracked again ...
    after = [(p.name, p.stat().st_ino, p.stat().st_mtime_ns)
             for p in sorted((copy / "segment" / "images").glob("*.tif"))]
    assert images and after == before                       # ... from the same image files, not rendered again


# ---------------------------------------------------------------------------------------------- the paper's readings
def _by_hand(out, mode, seed, T=40):
    """Every definition's count, recomputed from jumps.parquet and phi.csv with plain pandas."""
    j = pd.read_parquet(run_dir(out, mode, seed) / "jumps.parquet")
    phi = _phi(out, mode, seed)
    prev = phi[["tap", "bulk_lo_R", "bulk_hi_R"]].assign(tap=phi["tap"] + 1)   # the pile before each tap
    j = j.merge(prev, on="tap", how="left")
    j = j[(j["tap"] >= 1) & (j["tap"] <= T) & (j["dz_D"] < 0)]
    where = np.select([j["z_before"] < j["bulk_lo_R"], j["z_before"] > j["bulk_hi_R"]], ["floor", "surface"], "bulk")
    fall = -j["dz_D"] > np.sqrt(j["d_D"] ** 2 - j["dz_D"] ** 2)
    rules = {"d025": j["d_D"] >= 0.25, "d045": j["d_D"] >= 0.45, "d025_down": (j["d_D"] >= 0.25) & fall,
             "surface_d025": (j["d_D"] >= 0.25) & (where == "surface"),
             "floor_d025": (j["d_D"] >= 0.25) & (where == "floor"),
             "bulk_d025": (j["d_D"] >= 0.25) & (where == "bulk"),
             "bulk_d045": (j["d_D"] >= 0.45) & (where == "bulk"),
             "bulk_drop040": (j["dz_D"] <= -0.40) & (where == "bulk"),
             "bulk_fall025": (j["d_D"] >= 0.25) & fall & (where == "bulk")}
    return {k: (int(m.sum()), int((m & (j["tap"] <= 10)).sum())) for k, m in rules.items()}


def test_jump_definitions_equal_the_run_tables_recomputed_by_hand(quick):
    from tapjump.simulation import load_run

    out = quick
    table = pd.read_csv(out / "jump_definitions.csv").set_index("definition")
    assert table["paper"].sum() == 1 and table.loc["bulk_fall025", "paper"]
    for mode in MODES:
        hand = [_by_hand(out, mode, s) for s in range(2)]
        for name in table.index:
            counts = [h[name][0] for h in hand]
            assert table.loc[name, f"{mode}_per_seed"] == " ".join(map(str, counts))
            assert table.loc[name, f"{mode}_count"] == pytest.approx(np.mean(counts))
            shares = [e / c for c, e in (h[name] for h in hand) if c]
            if len(shares) == 2:
                assert table.loc[name, f"{mode}_early_share"] == pytest.approx(np.mean(shares))
        # the simulator's own count is the first definition
        assert hand[0]["d025"][0] == int(_phi(out, mode, 0)["jumps_025"].sum())
        # the run reader reports the same table
        by_run = load_run(run_dir(out, mode, 1)).jumps_by_definition(early_taps=10).set_index("definition")
        assert {k: (int(r["count"]), int(r["early"])) for k, r in by_run.iterrows()} == hand[1]
    report = (out / "report.md").read_text()
    assert "The paper's reading, chosen from its words before its count was looked at: " \
           "**d >= 0.25 D; dz < 0, more down than sideways; bulk**" in report
    assert (out / "figures" / "jump_definitions.png").read_bytes()[:4] == b"\x89PNG"


def test_compaction_table_equals_phi_csv_recomputed_by_hand(quick):
    out = quick
    comp = pd.read_csv(out / "compaction.csv").set_index("tap")
    assert comp.index.tolist() == [5, 10, 20] and (comp["n_pairs"] == 3).all()   # seeds 0, 1 full, seed 2 short
    assert run_status(run_dir(out, "inhibit", 2), PaperConfig.quick_config().sim_config("inhibit", 2)) == ("done", 20)
    for t in (5, 10, 20):
        gain = {m: [] for m in MODES}
        for m in MODES:
            for s in range(3):
                p = _phi(out, m, s).set_index("tap")["phi_bulk"]
                gain[m].append(p.loc[t - 2:t].mean() - p.loc[0])      # window 3 taps
        for m in MODES:
            assert comp.loc[t, m] == pytest.approx(np.mean(gain[m]), abs=1e-15)
            assert comp.loc[t, f"{m}_se"] == pytest.approx(np.std(gain[m], ddof=1) / np.sqrt(3), rel=1e-9)
        diff = np.subtract(gain["jumps"], gain["inhibit"])
        assert comp.loc[t, "paired_diff"] == pytest.approx(diff.mean(), abs=1e-15)
        assert comp.loc[t, "paired_diff_se"] == pytest.approx(diff.std(ddof=1) / np.sqrt(3), rel=1e-9)
    for s in range(3):   # pairs start from the same packing
        assert _phi(out, "jumps", s)["phi_bulk"][0] == _phi(out, "inhibit", s)["phi_bulk"][0]
    assert "every pair starts from the same Phi_0" in (out / "report.md").read_text()


def test_msd_readings_equal_the_positions_recomputed_by_hand(quick):
    """At the last tap, each reading of seed 0 from positions.zarr, and alpha from the bulk beads' steps."""
    import zarr

    from tapjump.simulation.simulator.randomwalk import random_walk
    from tapjump.validation.paper.analysis import analyse_run

    out = quick
    cfg = PaperConfig.quick_config()
    a = analyse_run(cfg, run_dir(out, "jumps", 0), out / "analysis")
    g = zarr.open_group(str(run_dir(out, "jumps", 0) / "positions.zarr"), mode="r")
    L = json.loads((run_dir(out, "jumps", 0) / "run.json").read_text())["config"]["box"]
    r = g["positions"][:].copy()
    r[..., :2] += L * g["images"][:]
    r /= 2.0                                                          # R -> D
    phi = _phi(out, "jumps", 0)
    bulk = (2 * r[0, :, 2] >= phi["bulk_lo_R"][0]) & (2 * r[0, :, 2] <= phi["bulk_hi_R"][0])
    dr = r[40] - r[0]
    assert a["msd_bulk"][40] == pytest.approx((dr[bulk] ** 2).sum(axis=1).mean(), rel=1e-12)
    assert a["msd_bulk_lateral"][40] == pytest.approx((dr[bulk, :2] ** 2).sum(axis=1).mean(), rel=1e-12)
    h = phi["h_surface_R"]
    dz = r[40, bulk, 2] - r[0, bulk, 2] * h[40] / h[0]
    assert a["msd_bulk_affine"][40] == pytest.approx(((dr[bulk, :2] ** 2).sum(axis=1) + dz ** 2).mean(), rel=1e-12)
    layer = np.floor(2 * r[0, :, 2] / 2.0).astype(int)
    rel = np.array([dr[i] - dr[layer == layer[i]].mean(axis=0) for i in np.flatnonzero(bulk)])
    assert a["msd_bulk_layer"][40] == pytest.approx((rel ** 2).sum(axis=1).mean(), rel=1e-10)
    steps = np.linalg.norm(np.diff(r[:, bulk], axis=0), axis=2).mean(axis=1)  # taps 1..40
    p = phi["phi_bulk"].to_numpy()
    alpha = steps.mean() / ((1 / p[1:] - 1) ** (1 / 3)).mean()
    assert a["alpha_bulk_D"] == pytest.approx(alpha, rel=1e-12)
    msd, lat = random_walk(p, alpha, walkers=cfg.walkers, seed=0, phi_max=p[-2:].mean(), lateral=True)
    assert np.allclose(a["msd_rw_bulk"], msd, rtol=1e-12) and np.allclose(a["msd_rw_bulk_lateral"], lat, rtol=1e-12)
    readings = pd.read_csv(out / "msd_readings.csv")
    assert set(readings["reading"]) == {"raw_all", "raw_bulk", "affine_bulk", "layer_bulk", "lateral_bulk"}
    row = readings[(readings["reading"] == "lateral_bulk") & (readings["mode"] == "jumps")].iloc[0]
    b = analyse_run(cfg, run_dir(out, "jumps", 1), out / "analysis")
    assert row["msd_final"] == pytest.approx((a["msd_bulk_lateral"][40] + b["msd_bulk_lateral"][40]) / 2, rel=1e-12)


def test_uncorrelated_ratio_is_the_msd_over_the_summed_squared_steps(quick):
    from tapjump.validation.paper.analysis import analyse_run

    out = quick
    cfg = PaperConfig.quick_config()
    runs = [analyse_run(cfg, run_dir(out, "inhibit", s), out / "analysis") for s in range(2)]
    readings = pd.read_csv(out / "msd_readings.csv").set_index(["reading", "mode"])
    for key, sim, d2 in (("raw_all", "msd", "disp2_all"), ("raw_bulk", "msd_bulk", "disp2_bulk")):
        want = np.mean([a[sim][40] / a[d2][1:].sum() for a in runs])
        assert readings.loc[(key, "inhibit"), "uncorrelated_ratio"] == pytest.approx(want, rel=1e-12)
    assert np.isnan(readings.loc[("lateral_bulk", "inhibit"), "uncorrelated_ratio"])
    # a walk's steps are its per-tap displacements: the squared steps of seed 0 from positions.zarr
    import zarr

    g = zarr.open_group(str(run_dir(out, "inhibit", 0) / "positions.zarr"), mode="r")
    L = json.loads((run_dir(out, "inhibit", 0) / "run.json").read_text())["config"]["box"]
    r = g["positions"][:].copy()
    r[..., :2] += L * g["images"][:]
    d2 = (np.diff(r / 2.0, axis=0) ** 2).sum(axis=2).mean(axis=1)
    np.testing.assert_allclose(runs[0]["disp2_all"][1:], d2, rtol=1e-10)
