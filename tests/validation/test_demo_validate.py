"""`tapjump validate` and `tapjump demo` end to end: real tracking of rendered images scored against truth."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from tapjump.errors import SequenceError
from tapjump.cli import main


def _tiny_run(tmp_path):
    """A 2-tap positions table: nine beads on a loose grid, bead 4 jumps 0.4 D down-sideways at tap 1."""
    rng = np.random.default_rng(0)
    rows = []
    base = np.array([[400.0 + 800 * i, 400.0 + 800 * j, 320.0] for i in range(3) for j in range(3)])
    for tap in (0, 1):
        c = base + rng.normal(0, 1.5, base.shape)
        if tap == 1:
            c[4] += [170.0, 170.0, -15.0]
        for k, (x, y, z) in enumerate(c):
            rows.append({"tap": tap, "particle": k, "x_um": x, "y_um": y, "z_um": z})
    path = tmp_path / "pos.parquet"
    pd.DataFrame(rows).to_parquet(path)
    return path


def test_validate_scores_a_rendered_sequence(tmp_path, capsys):
    from tapjump.simulation.render import RenderParams, Window, render_sequence

    params = RenderParams.preset("realistic", container_diameter_um=None, seed=3)
    win = Window((0.0, 2400.0), (0.0, 2400.0), (0.0, 700.0))
    seq = render_sequence(_tiny_run(tmp_path), tmp_path / "seq", params=params, window=win)
    assert main(["validate", str(seq), "--out", str(tmp_path / "v"), "--psf-um", "24,12", "-q"]) == 0
    printed = capsys.readouterr().out
    assert "| recall | 1.000 |" in printed and "| jump recall | 1.00 |" in printed
    table = pd.read_csv(tmp_path / "v" / "score.csv").set_index("metric")["value"]
    assert table["recall"] == 1.0 and table["precision"] == 1.0
    assert table["n_truth_scored"] == 18
    assert max(table["rmse_x_D"], table["rmse_y_D"], table["rmse_z_D"]) < 0.002
    assert table["jumps_true"] == 1 and table["jump_recall"] == 1.0 and table["jumps_false"] == 0
    for name in ("score.md", "matches.parquet", "validation.png", "detections.png", "positions.parquet"):
        assert (tmp_path / "v" / name).is_file()
    saved = json.loads((tmp_path / "v" / "validate.json").read_text())
    assert saved["track_config"]["psf_sigma_um"] == [24.0, 12.0]


def test_validate_refuses_a_sequence_without_truth(tmp_path):
    import tapjump.acquisition as aq

    seq = aq.write_sequence(tmp_path / "plain", [np.zeros((4, 8, 8), np.uint16)], taps=[0], voxel_um=(1, 1, 1))
    with pytest.raises(SequenceError, match="no truth.parquet.*Fix: validate sequences written by"):
        from tapjump.validation.validate import validate

        validate(seq, tmp_path / "out")
    assert main(["validate", str(seq)]) == 2


@pytest.mark.slow
def test_demo_runs_end_to_end_and_finds_its_jump(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "demo"), "-q"]) == 0
    printed = capsys.readouterr().out
    assert "tapjump demo: tracker against ground truth" in printed and "jump catalogue:" in printed
    table = pd.read_csv(tmp_path / "demo" / "track" / "score.csv").set_index("metric")["value"]
    assert table["recall"] >= 0.98 and table["precision"] >= 0.98
    assert table["jumps_true"] >= 1 and table["jump_recall"] == 1.0 and table["jumps_false"] == 0
    assert max(table["rmse_x_D"], table["rmse_y_D"], table["rmse_z_D"]) < 0.001
    assert json.loads((tmp_path / "demo" / "demo.json").read_text())["n"] == 256
    # a second run reuses the finished simulation
    assert main(["demo", "--out", str(tmp_path / "demo"), "-q"]) == 0
    assert "simulation: reusing" in capsys.readouterr().out
