"""``tapjump bench dask`` on a tiny scene: the runs it times, their block splits, the identity check, its files."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from tapjump.errors import ParameterError
from tapjump.validation.bench.scaleout import _max_diff_um, bench_dask


def test_bench_dask_times_each_run_and_checks_the_distributed_reference(tmp_path):
    out = tmp_path / "b"
    rep = bench_dask(out, scene="quick", n_taps=4, workers=(1,), scheduler="synchronous", fast=True,
                     progress=False)
    rows = rep["rows"]
    # one in-process run, then the "scheduler" (here the synchronous one) and its in-process reference
    assert [r["blocks"] for r in rows] == [1, 2, 2]
    assert all(r["n_taps"] == 4 and r["wall_s"] >= r["track_s"] > 0 and r["peak_rss_mib"] > 50 for r in rows)
    assert rows[0]["speedup"] == 1.0 and rows[0]["max_diff_um"] == 0.0
    assert rows[1]["speedup"] == pytest.approx(rows[0]["wall_s"] / rows[1]["wall_s"])
    assert rep["identical"] is True and rows[1]["max_diff_um"] == rows[2]["max_diff_um"]
    assert rows[1]["n_positions"] == rows[0]["n_positions"]
    assert json.loads((out / "bench_dask.json").read_text())["rows"][2]["label"].startswith("2 blocks")
    assert "| label |" in (out / "bench_dask.md").read_text()
    # the scene is kept for the next run, the timed runs' folders are gone
    assert sorted(p.name for p in out.iterdir()) == ["bench_dask.json", "bench_dask.md", "scene.zarr"]


def test_max_diff_matches_beads_per_tap_by_the_nearest_centre():
    a = pd.DataFrame({"tap": [0, 0, 1], "x_um": [0.0, 100.0, 5.0], "y_um": 0.0, "z_um": 0.0})
    b = pd.DataFrame({"tap": [0, 0, 1], "x_um": [100.5, 0.0, 5.0], "y_um": [0.0, 0.0, 0.25], "z_um": 0.0})
    assert _max_diff_um(a, b) == pytest.approx(0.5)
    assert _max_diff_um(a, b.iloc[:2]) == np.inf


def test_bench_dask_refuses_a_worker_count_below_one(tmp_path):
    with pytest.raises(ParameterError, match="worker counts >= 1"):
        bench_dask(tmp_path / "b", scene="quick", workers=(1, 0))
    assert not (tmp_path / "b").exists()
