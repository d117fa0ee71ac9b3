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
    """Two workers share the four runs (dask's default batching would hand them all to one worker)."""
    out = quick
    ran = json.loads((out / "results.json").read_text())["simulated_this_call"]
    assert len(ran) == 4 and all(r["after"] == "done" for r in ran)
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
    assert "**Missing runs (not used in any number below):** jumps_seed2 (missing, 0 of 40 taps), " \
           "inhibit_seed2 (missing, 0 of 40 taps)" in report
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
