"""The stress sweep's quick subset: graceful degradation (no NaN, no crash), known answers, outputs and CLI.

Every quick case runs once (cached); the weaknesses the sweep found are strict
xfails naming the case, so that a fix in the tracker or the simulator shows up
here as an XPASS to be removed.
"""

from __future__ import annotations

import functools
import json
import math
import warnings

import numpy as np
import pytest

from tapjump.errors import ParameterError
from tapjump.validation.bench.stress import COLUMNS, STATUSES, Case, StressConfig, _classify, _sim_case, cases, run_case

CFG = StressConfig(quick=True)
QUICK = {c.name: c for c in cases(CFG)}
GRACEFUL = ("ok", "warned", "refused")

#: Known weaknesses of the sweep: case name -> reason, run as strict xfails (empty: none known).
KNOWN_WEAK: dict = {}
NO_CRASH_EXCEPT: set = set()


@functools.lru_cache(maxsize=None)
def _row(name: str) -> dict:
    return run_case(QUICK[name], CFG)


def test_the_quick_sweep_covers_every_stress_axis():
    groups = {c.group for c in QUICK.values()}
    assert groups >= {"photons", "psf", "anisotropy", "bead size", "dtype", "saturation", "geometry", "empty",
                      "sim eps", "sim N", "sim long"}
    full = {c.name for c in cases(StressConfig())}
    assert {"SNR 2", "PSF sigma_xy 0.3 D", "voxel dz/dx 4", "bead 8 px", "bead 100 px", "input uint8", "input uint16",
            "input float32", "eps 0", "eps 0.5", "N 1", "N 16384", "100000 taps at N 64 (box 8 R, ~3 layers)"} <= full


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=KNOWN_WEAK[n]))
                                  if n in KNOWN_WEAK else n for n in QUICK])
def test_quick_case_degrades_gracefully(name):
    row = _row(name)
    assert row["status"] in GRACEFUL, f"{name}: {row['status']} ({row['failure']})"


@pytest.mark.parametrize("name", [n for n in QUICK if n not in NO_CRASH_EXCEPT])
def test_no_case_crashes_or_returns_nan(name):
    row = _row(name)
    assert row["status"] not in ("nan", "crash"), f"{name}: {row['failure']}"
    for k in ("rmse_um", "recall", "precision"):   # the numbers a row holds are numbers or NaN, never inf
        assert not (isinstance(row[k], float) and math.isinf(row[k]))


@pytest.mark.parametrize("name", ["SNR 10", "voxel dz/dx 4", "input uint8", "input float32 [0,1]",
                                  "saturation at 0.9 x fluid", "one bead touching all six faces",
                                  "simple cubic lattice of touching beads (27)"])
def test_accurate_cases_reach_the_design_target_near_the_bound(name):
    """All beads, centre RMSE under 0.001 D and within 2.5x the isolated-bead Cramer-Rao bound."""
    row = _row(name)
    assert row["status"] == "ok" and row["recall"] == 1.0 and row["precision"] == 1.0
    assert row["rmse_D"] < 1e-3
    assert 0.5 < row["rmse_over_crb"] < 2.5


def test_lost_accuracy_is_measured_against_the_bound_and_warned():
    """SNR 2 keeps every bead near the bound (0.00093 D, about the 0.001 D target: the tracker warns that it
    is noise-limited); 8 px beads keep them all but miss the target by 25x (3x the CRB)
    and the tracker says so (AccuracyWarning: coarse voxels); a 0.1 D PSF is warned about too."""
    snr2, px8, psf = _row("SNR 2"), _row("bead 8 px"), _row("PSF sigma_xy 0.1 D")
    assert snr2["status"] in ("ok", "warned") and snr2["recall"] == 1.0 and snr2["rmse_over_crb"] < 1.5
    assert "noise-limited" in str(snr2["warnings"])
    assert px8["recall"] == 1.0 and px8["rmse_D"] > 0.01 and px8["rmse_over_crb"] > 1.0
    assert px8["status"] == "warned" and "px (D / lateral voxel)" in px8["warnings"]
    assert psf["status"] == "warned" and "the PSF is wide" in psf["warnings"]
    assert snr2["crb_um"] > 5 * _row("SNR 10")["crb_um"]


def test_a_bead_too_small_is_refused_clearly():
    row = _row("bead 5 px (below the tracker's 6)")
    assert row["status"] == "refused" and "at least 6" in row["failure"]


@pytest.mark.parametrize("name", ["empty stack: fluid + noise", "empty stack: zeros"])
def test_empty_stacks_give_no_beads(name):
    row = _row(name)
    assert row["status"] == "ok" and row["n_found"] == 0


def test_simulator_extremes_known_answers():
    """eps = 0 moves nothing (Phi unchanged, displacement exactly 0); eps = 0.5 keeps the hard-sphere invariants."""
    still = _sim_case(CFG, n=256, eps=0.0, taps=5)["sim"]
    assert still["max_mean_disp_D"] == 0.0 and still["phi_last"] == still["phi_first"]
    big = _sim_case(CFG, n=256, eps=0.5, taps=5)["sim"]
    assert big["max_mean_disp_D"] > 0.01 and big["min_gap_R"] > -1e-9 and big["lowest_centre_R"] >= 1.0 - 1e-9
    assert np.isfinite(big["phi_last"]) and 0.3 < big["phi_last"] < 0.66
    one = _sim_case(CFG, n=1, eps=0.05, taps=5)["sim"]
    assert one["lowest_centre_R"] == pytest.approx(1.0) and one["max_mean_disp_D"] == 0.0   # on the floor, stays


def test_classification_rules():
    cfg = StressConfig()
    case = Case("photons", "x", "snr", 1.0, None)
    good = {"recall": 1.0, "precision": 1.0, "rmse_D": 1e-4, "n_accuracy_warnings": 0}
    assert _classify(good, case, cfg) == ("ok", "")
    bad = dict(good, rmse_D=0.01, crb_um=6.0)
    assert _classify(bad, case, cfg) == ("silent", "RMSE 0.01 D, CRB 0.01 D")
    assert _classify(dict(bad, n_accuracy_warnings=1), case, cfg)[0] == "warned"
    assert _classify(dict(good, recall=0.5), case, cfg) == ("silent", "recall 0.50")
    assert _classify(dict(good, nan=True), case, cfg)[0] == "nan"
    sim = Case("sim N", "y", "N", 1, None)
    assert _classify({"sim_bad": ["overlap"], "n_accuracy_warnings": 0}, sim, cfg) == ("silent", "overlap")


def test_run_case_records_warnings_and_crashes():
    def warns(config):
        warnings.warn("accuracy is lost here", UserWarning)
        np.zeros(1) / 0.0                                     # numpy noise: recorded, not an accuracy warning
        return {"recall": 1.0, "precision": 1.0, "rmse_D": 0.01}

    def crashes(config):
        raise KeyError("boom")

    def refuses(config):
        raise ParameterError("bead too small. Fix: use smaller voxels")

    row = run_case(Case("photons", "w", "snr", 1.0, warns), CFG)
    assert row["status"] == "warned" and row["n_warnings"] == 2 and "RuntimeWarning" in row["warnings"]
    assert run_case(Case("photons", "c", "snr", 1.0, crashes), CFG)["status"] == "crash"
    r = run_case(Case("photons", "r", "snr", 1.0, refuses), CFG)
    assert r["status"] == "refused" and r["failure"].startswith("bead too small")
    assert set(STATUSES) >= {row["status"], r["status"]}


def test_cli_writes_table_markdown_plot_and_config(tmp_path):
    import pandas as pd

    from tapjump.cli import build_parser

    out = tmp_path / "stress"
    args = build_parser().parse_args(["bench", "stress", "--quick", "--only", "N 1", "--out", str(out), "--no-crb"])
    assert args.func(args) == 0
    table = pd.read_csv(out / "stress.csv")
    assert list(table.columns) == COLUMNS and list(table["case"]) == ["N 1"] and list(table["status"]) == ["ok"]
    md = (out / "stress.md").read_text()
    assert "| sim N | N 1 | ok |" in md and "1 cases; ok: 1." in md
    assert (out / "stress.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    saved = json.loads((out / "stress.json").read_text())
    assert saved["config"]["quick"] is True and saved["config"]["only"] == "N 1"
    bad = build_parser().parse_args(["bench", "stress", "--only", "no such case", "--out", str(out)])
    with pytest.raises(ParameterError, match="matches no case"):
        bad.func(bad)
