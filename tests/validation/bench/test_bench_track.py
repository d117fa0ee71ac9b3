"""`tapjump bench track` and `tapjump bench` (no name) end to end on a tiny rendered scene.

One module-scoped run of ``tapjump bench --minimal --repeats 1`` renders the
``quick`` scene, tracks it with one tracker setting and trackpy, and writes the
report; the tests check the table against an independent scoring of the same
positions, the trackpy row, the Pareto PNG, the report, and that a second run
resumes from the saved rows.
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pandas as pd
import pytest

from tapjump.cli import main
from tapjump.errors import ParameterError


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "report"
    assert main(["bench", "--minimal", "--repeats", "1", "--report-out", str(out)]) == 0
    return out


def _scene(report):
    from tapjump.acquisition import open_sequence
    from tapjump.simulation.render import RenderParams

    sp = report / "track" / "scenes" / "quick"
    return open_sequence(sp), pd.read_parquet(sp / "truth.parquet"), RenderParams.load(sp / "render.json")


def _score(positions, seq, truth, params):
    from tapjump.validation.score import score

    return score(positions, truth, diameter_um=seq.diameter_um or 600.0, voxel_um=seq.voxel_um,
                 origin_um=seq.origin_um, render_params=params)


def _independent_scores(positions, truth, diameter_um):
    """Recall, precision and centre RMSE per axis (D), scored here in plain numpy, not by validation.score.

    The rules of docs/validation.md and validation/score.py: per tap, a found bead matches the true bead
    nearest to it if that is closer than the gate of 0.5 R (true beads are at least D apart, so at most one
    is that close), one found bead per true bead (the nearest keeps it).  Scored are the true beads with at
    least half of their volume imaged (``visible >= 0.5``); a found bead matched to an unscored (cut) one is
    neither a hit nor a false positive; a found bead matched to none is a false positive.
    """
    xyz = ["x_um", "y_um", "z_um"]
    gate = 0.25 * diameter_um
    hits = false = n_scored = n_cut = 0
    errors = []
    for tap, tr in truth.groupby("tap"):
        t = tr[xyz].to_numpy(float)
        scored = tr["visible"].to_numpy(float) >= 0.5
        n_scored += int(scored.sum())
        f = positions.loc[positions["tap"] == tap, xyz].to_numpy(float)
        if len(f) == 0:
            continue
        dist = np.linalg.norm(f[:, None, :] - t[None, :, :], axis=2)        # found x true, brute force
        nearest = dist.argmin(axis=1)
        owner = {}
        for i in np.argsort(dist[np.arange(len(f)), nearest]):
            if dist[i, nearest[i]] < gate and nearest[i] not in owner:
                owner[nearest[i]] = i
        false += len(f) - len(owner)
        for k, i in owner.items():
            if scored[k]:
                hits += 1
                errors.append(f[i] - t[k])
            else:
                n_cut += 1
    rmse = np.sqrt(np.mean(np.square(errors), axis=0)) / diameter_um
    return {"recall": hits / n_scored, "precision": hits / (hits + false), "n_cut": n_cut,
            "rmse_x_D": rmse[0], "rmse_y_D": rmse[1], "rmse_z_D": rmse[2]}


def test_tracker_row_matches_an_independent_scoring(report):
    from tapjump.validation.bench.track import run_dir_name

    table = pd.read_csv(report / "track" / "bench_track.csv")
    assert set(table["method"]) == {"trackpy tuned", "tapjump fast, psf given"}
    row = table.set_index("method").loc["tapjump fast, psf given"]
    seq, truth, params = _scene(report)
    run_dir = report / "track" / "runs" / "quick" / run_dir_name("fast, psf given")
    pos = pd.read_parquet(run_dir / "positions.parquet")
    D = seq.diameter_um or 600.0
    mine = _independent_scores(pos, truth, D)
    # the scene has beads cut by the faces that the tracker finds: the rule for them matters here (counted as
    # false positives they would halve the precision)
    assert mine["n_cut"] >= 5
    # recall and precision are ratios of counts: a miscount moves them by 1 / (beads scored or found) or more
    assert row["recall"] == pytest.approx(mine["recall"], abs=1e-9)
    assert row["precision"] == pytest.approx(mine["precision"], abs=1e-9)
    # a pair matched wrongly, one left out or one scored that should not be, moves an RMSE by percents
    for a in "xyz":
        assert row[f"rmse_{a}_D"] == pytest.approx(mine[f"rmse_{a}_D"], rel=1e-6)
    assert row["rmse_D"] == pytest.approx(math.sqrt(sum(mine[f"rmse_{a}_D"] ** 2 for a in "xyz") / 3), rel=1e-6)
    # the Cramer-Rao ratio: the independent RMSE over the bound the score reports for this scene's image model
    sc = _score(pos, seq, truth, params)
    assert row["rmse_over_crb_x"] == pytest.approx(mine["rmse_x_D"] * D / sc.value("crb_x_um"), rel=1e-6)
    # the per-tap timings are the tracker's own, from its run.json
    run = json.loads((run_dir / "run.json").read_text())
    assert row["first_tap_s"] == pytest.approx(run["taps"][0]["seconds"])
    assert row["later_tap_s"] == pytest.approx(np.median([t["seconds"] for t in run["taps"][1:]]))
    assert json.loads(row["config"])["psf_sigma_um"] == [params.psf_sigma_z_um, params.psf_sigma_xy_um]
    assert row["taps"] == len(seq) == 2
    assert row["stack_mib"] == pytest.approx(round(seq.nbytes_per_tap / 2**20, 1))
    if sys.platform.startswith("linux"):   # the process held the stack, the interpreter and its libraries
        assert row["stack_mib"] < 100 < row["peak_rss_mib"] < 8192


def test_trackpy_row_exists_and_is_scored(report):
    from tapjump.validation.bench.track import trackpy_baseline

    row = pd.read_csv(report / "track" / "bench_track.csv").set_index("method").loc["trackpy tuned"]
    seq, truth, _ = _scene(report)
    pos, secs, link_s = trackpy_baseline(seq, diameter_um=seq.diameter_um or 600.0, variant="tuned")
    assert len(secs) == len(seq) and link_s >= 0 and pos["particle"].notna().all()
    mine = _independent_scores(pos, truth, seq.diameter_um or 600.0)
    assert mine["recall"] > 0.5   # the tuned variant finds most beads of the quick scene
    assert row["recall"] == pytest.approx(mine["recall"], abs=1e-9)
    assert row["precision"] == pytest.approx(mine["precision"], abs=1e-9)
    assert row["rmse_D"] == pytest.approx(math.sqrt(sum(mine[f"rmse_{a}_D"] ** 2 for a in "xyz") / 3), rel=1e-6)
    assert row["first_tap_s"] > 0 and row["later_tap_s"] > 0


def test_outputs_pareto_markdown_and_resume(report, capsys):
    import matplotlib.image

    out = report / "track"
    img = matplotlib.image.imread(out / "pareto.png")
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    md = (out / "bench_track.md").read_text()
    assert "| quick | 32x80x80 | trackpy tuned |" in md and "Against trackpy" in md
    meta = json.loads((out / "bench_track.json").read_text())
    assert meta["config"]["scenes"] == ["quick"] and meta["machine"]["cores"] >= 1
    rows = sorted(p.name for p in (out / "rows").glob("*.json"))
    assert rows == ["quick__tapjump_fast__psf_given.json", "quick__trackpy_tuned.json"]
    before = pd.read_csv(out / "bench_track.csv")
    # the same command again: every row is kept from rows/, nothing re-run
    assert main(["bench", "track", "--quick", "--out", str(out), "--settings", "fast, psf given;",
                 "--trackpy", "tuned", "--n-taps", "2"]) == 0
    printed = capsys.readouterr().out
    assert printed.count("done before, kept") == 2
    pd.testing.assert_frame_equal(pd.read_csv(out / "bench_track.csv"), before)
    # other scenes into the same folder are refused, not mixed with these rows
    with pytest.raises(ParameterError, match="seed"):
        from tapjump.validation.bench.track import BenchTrackConfig, bench_track

        bench_track(BenchTrackConfig(out=str(out), scenes=["quick"], n_taps=2, seed=5), progress=False)


def test_report_has_machine_date_and_medians(report):
    text = (report / "bench_report.md").read_text()
    data = json.loads((report / "bench_report.json").read_text())
    m = data["machine_before"]
    assert m["cpu"] in text and f"{m['cores']} cores" in text and m["date_utc"] in text
    assert "load (1/5/15 min)" in text and "median of 1 repeated run" in text
    for section in ("## Simulator", "## Renderer", "## Tracker against trackpy"):
        assert section in text
    sim = data["sim"]["scaling"][0]
    assert f"| {sim['N']} |" in text and sim["s_per_tap"] == pytest.approx(np.median(sim["repeats_s_per_tap"]))
    assert data["render"]["fast_median_s"] == pytest.approx(np.median(data["render"]["fast_s"]))
    assert "tapjump fast, psf given" in text and "trackpy tuned" in text


def test_report_builder_takes_the_medians_it_is_given():
    from tapjump.validation.bench.report import BenchReportConfig, build_report

    mach = {"date_utc": "2026-01-01 00:00 UTC", "cpu": "Test CPU", "cores": 2, "platform": "p", "python": "3",
            "load_1_5_15": [1.0, 2.0, 3.0]}
    sim = {"scaling": [{"N": 256, "floor_R": 8.0, "s_per_tap": 0.02, "repeats_s_per_tap": [0.03, 0.02, 0.01]}]}
    render = {"shape": [4, 8, 8], "voxels": 256, "fast_s": [1.0, 3.0, 2.0], "fast_median_s": 2.0,
              "fast_voxels_per_s": 128.0}
    rows = [{"scene": "s", "shape": "4x8x8", "method": "trackpy tuned", "first_tap_s": 1.0, "later_tap_s": 1.0,
             "recall": 0.9, "precision": 1.0, "rmse_D": 0.04},
            {"scene": "s", "shape": "4x8x8", "method": "tapjump default", "first_tap_s": 4.0, "later_tap_s": 0.5,
             "recall": 1.0, "precision": 1.0, "rmse_D": 0.001}]
    text = build_report(mach, mach, sim, render, rows, BenchReportConfig(repeats=3))
    assert "| 256 | 8 | 0.0200 | 78.12 | 0.0300, 0.0200, 0.0100 |" in text
    assert "| 2 | 1, 3, 2 |" in text
    assert "tapjump default: first tap 0.25x, later taps 2x, centre RMSE 40x" in text


def test_pareto_flags_and_ratios():
    from tapjump.validation.bench.track import _pareto_flags, ratios

    t = pd.DataFrame({"scene": ["a"] * 4, "method": ["trackpy tuned", "tapjump x", "tapjump y", "tapjump z"],
                      "s_per_stack": [1.0, 2.0, 3.0, 0.5], "first_tap_s": [1.0, 4.0, 3.0, 0.5],
                      "later_tap_s": [1.0, 2.0, 3.0, 0.5], "rmse_D": [0.04, 0.001, 0.002, 0.05],
                      "recall": [0.8, 1.0, 1.0, 1.0]})
    assert list(_pareto_flags(t)) == [True, True, False, True]   # y is slower and worse than x
    r = ratios(t).set_index("method")
    assert r.loc["tapjump x", "later_tap_speedup"] == pytest.approx(0.5)
    assert r.loc["tapjump x", "rmse_ratio"] == pytest.approx(40.0)


def test_bad_parameters_are_clear():
    from tapjump.validation.bench.track import BenchTrackConfig

    with pytest.raises(ParameterError, match="scene 'huge'"):
        BenchTrackConfig(scenes=["huge"])
    with pytest.raises(ParameterError, match="tracker setting"):
        BenchTrackConfig(settings=["turbo"])
    with pytest.raises(ParameterError, match="repeats"):
        BenchTrackConfig(repeats=0)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads and resets VmHWM in /proc (Linux only)")
def test_peak_rss_sees_an_allocation_and_forgets_it_when_reset():
    from tapjump.validation.bench.track import peak_rss_mib, reset_peak_rss

    assert reset_peak_rss()
    before = peak_rss_mib()
    a = np.ones(256 * 2**20 // 8)     # 256 MiB, touched
    high = peak_rss_mib()
    del a
    assert high - before > 240
    assert reset_peak_rss() and peak_rss_mib() < high - 200


def test_the_still_scene_images_one_packing_on_every_tap(tmp_path):
    from tapjump.simulation.render import RenderParams, Window
    from tapjump.validation.bench.track import _synthetic_source, render_scene

    params = RenderParams.preset("realistic")
    window = Window((0.0, 1500.0), (0.0, 1500.0), (0.0, 1200.0))
    still = _synthetic_source(window, params, 3, seed=1, motion_D=0.0)
    moving = _synthetic_source(window, params, 3, seed=1)
    xyz = [g[["x_um", "y_um", "z_um"]].to_numpy() for _, g in still.groupby("tap")]
    assert len(xyz) == 3 and np.array_equal(xyz[0], xyz[1]) and np.array_equal(xyz[0], xyz[2])
    step = np.diff(np.stack([g[["x_um", "y_um", "z_um"]].to_numpy() for _, g in moving.groupby("tap")]), axis=0)
    assert 0 < np.abs(step).max() <= 2 * 0.004 * params.diameter_um
    with pytest.raises(ParameterError, match="without a simulation source"):
        render_scene("still", tmp_path / "s", source=tmp_path / "run")
