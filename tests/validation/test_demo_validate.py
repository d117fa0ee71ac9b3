"""`tapjump validate` and `tapjump demo` end to end: real tracking of rendered images scored against truth."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from figure_helpers import axes_boxes, check_detections, hue_mask, read_rgb
from tapjump.cli import main
from tapjump.errors import SequenceError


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




def _check_validation_png(path, *, jump_D, cage_D, dpi=110):
    """validation.png (validate.plot_validation): three panels of 14 x 4.2 in at ``dpi``, with their data.

    Centre errors and error/sigma per axis in C0, C1, C2; the displacements per tap, truth in black and
    tracker in C3, on a log axis over the bins 1e-4..1 D with the 0.25 D jump threshold dashed in grey:
    the tracker's step at the jump's bin, the truth's at its cage steps' bins.
    """
    import matplotlib

    rgb = read_rgb(path)
    assert rgb.shape[:2] == (round(4.2 * dpi), 14 * dpi)
    boxes = axes_boxes(rgb)
    assert len(boxes) == 3
    assert len({b[0] for b in boxes}) == 1 and boxes[0][2] < boxes[1][2] < boxes[2][2]   # one row
    inside = [rgb[t + 2:b - 1, l + 2:r - 1] for t, b, l, r in boxes]
    for k in (0, 1):
        for c in ("C0", "C1", "C2"):
            assert hue_mask(inside[k], c).sum() > 50, (k, c)
    assert hue_mask(inside[2], "C3").sum() > 50 and not any(hue_mask(inside[2], c).any() for c in ("C0", "C1", "C2"))
    top, bottom, left, right = boxes[2]
    m = matplotlib.rcParams["axes.xmargin"]             # autoscaled x: the bins' 4 decades plus the margins
    lo, hi = -4 - 4 * m, 0 + 4 * m

    def col(d):
        return left + (np.log10(d) - lo) / (hi - lo) * (right - left)

    grey = (np.ptp(rgb, axis=2) < 0.03) & (rgb.mean(axis=2) > 0.35) & (rgb.mean(axis=2) < 0.65)
    c = int(np.rint(col(0.25)))
    assert grey[top + 2:bottom - 1, c - 1:c + 2].any(axis=1).mean() > 0.3      # the dashed threshold line

    def in_bin(mask, d):                                # mask pixels in the columns of the log bin holding d
        k = np.floor((np.log10(d) + 4) * 10)
        c0, c1 = int(col(10 ** (k / 10 - 4))), int(np.ceil(col(10 ** ((k + 1) / 10 - 4))))
        return mask[top + 2:bottom - 1, c0:c1 + 1].any()

    red, black = hue_mask(rgb, "C3"), rgb.max(axis=2) < 0.2
    assert in_bin(red, jump_D)                                     # the tracked jump
    # the cage steps: each true one's bin has the truth's step or the tracker's drawn over it, and the truth's
    # outline shows in their range
    assert all(in_bin(red | black, d) for d in cage_D)
    c0, c1 = int(col(min(cage_D))) - 1, int(np.ceil(col(max(cage_D)))) + 1
    assert black[top + 2:bottom - 1, c0:c1 + 1].any()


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
    for name in ("score.md", "matches.parquet", "positions.parquet"):
        assert (tmp_path / "v" / name).is_file()
    # validation.png: the jump (bead 4 moved 240 um = 0.40 D) and the cage steps of the truth where they are
    pos = pd.read_parquet(tmp_path / "v" / "positions.parquet")
    steps = pos.sort_values("tap").groupby("particle")[["x_um", "y_um", "z_um"]].diff().dropna()
    found = np.linalg.norm(steps.to_numpy(), axis=1) / 600.0
    truth = pd.read_parquet(seq / "truth.parquet")
    truth = truth[(truth["visible"] >= 0.5) & (truth["d_D"] > 1e-4)]        # what the panel draws
    assert found.max() == pytest.approx(truth["d_D"].max(), abs=0.002)
    _check_validation_png(tmp_path / "v" / "validation.png", jump_D=found.max(),
                          cage_D=truth.loc[truth["d_D"] < 0.1, "d_D"].to_numpy())
    # detections.png: the tap of the first catalogued jump (tap 1), its found beads over its slices
    import tapjump.acquisition as aq

    s = aq.open_sequence(seq)
    assert int(pd.read_parquet(tmp_path / "v" / "jumps.parquet")["tap"].iloc[0]) == 1
    beads = pos[pos["tap"] == 1]
    assert len(beads) == 9
    marked = check_detections(tmp_path / "v" / "detections.png", s.tap(1).shape, beads, voxel_um=s.voxel_um,
                               origin_um=s.origin_um)
    assert marked == set(beads.index)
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
    assert "numba compilation (within the above) " in printed.split("time (s): ")[1].splitlines()[0]
    table = pd.read_csv(tmp_path / "demo" / "track" / "score.csv").set_index("metric")["value"]
    assert table["recall"] >= 0.98 and table["precision"] >= 0.98
    assert table["jumps_true"] >= 1 and table["jump_recall"] == 1.0 and table["jumps_false"] == 0
    assert max(table["rmse_x_D"], table["rmse_y_D"], table["rmse_z_D"]) < 0.001
    assert json.loads((tmp_path / "demo" / "demo.json").read_text())["n"] == 256
    # a second run reuses the finished simulation
    assert main(["demo", "--out", str(tmp_path / "demo"), "-q"]) == 0
    assert "simulation: reusing" in capsys.readouterr().out
