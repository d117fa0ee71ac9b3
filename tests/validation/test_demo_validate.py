"""`tapjump validate` and `tapjump demo` end to end: real tracking of rendered images scored against truth."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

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


# ---------------------------------------------------------------- reading the figures back (PNG pixels)
def _rgb(path):
    """The PNG's RGB pixels, floats in [0, 1], (rows, columns, 3)."""
    import matplotlib.image as mpimg

    return np.asarray(mpimg.imread(path), float)[..., :3]


def _colour(rgb, name, dh=0.03):
    """Pixels of the hue of matplotlib colour ``name`` (antialiased onto white, black or grey: same hue)."""
    from matplotlib.colors import rgb_to_hsv, to_rgb

    hsv, want = rgb_to_hsv(np.clip(rgb, 0, 1)), rgb_to_hsv(np.array(to_rgb(name)))
    d = np.abs(hsv[..., 0] - want[0])
    return (np.minimum(d, 1 - d) < dh) & (hsv[..., 1] > 0.35) & (hsv[..., 2] > 0.2)


def _axes_boxes(rgb, min_px=40):
    """(top, bottom, left, right) pixel rows/columns of every axes frame (its four dark 1-px spines), row-major.

    A spine is a dark vertical run with white figure background beside it on the outside; two spines of the
    same height joined by dark rows at top and bottom make a frame (tick marks and data do not).
    """
    dark = rgb.max(axis=2) < 0.35
    white = rgb.min(axis=2) > 0.99
    pad = np.zeros((1, dark.shape[1]), np.int8)
    edges = np.diff(np.vstack([pad, dark.astype(np.int8), pad]), axis=0)
    runs = []
    for c in range(1, dark.shape[1] - 1):
        for a, b in zip(np.flatnonzero(edges[:, c] == 1), np.flatnonzero(edges[:, c] == -1) - 1):
            if b - a >= min_px:
                runs.append((c, a, b))
    lefts = [(c, a, b) for c, a, b in runs if white[a:b + 1, max(c - 2, 0):c].any(axis=1).mean() > 0.8]
    rights = [(c, a, b) for c, a, b in runs if white[a:b + 1, c + 1:c + 3].any(axis=1).mean() > 0.8]
    boxes = set()
    for l, t1, b1 in lefts:
        for r, t2, b2 in rights:
            if r - l >= min_px and abs(t1 - t2) <= 6 and abs(b1 - b2) <= 6:
                rows = [k for k in range(min(t1, t2), max(b1, b2) + 1) if dark[k, l:r + 1].mean() > 0.95]
                if rows and rows[-1] - rows[0] >= min_px:
                    boxes.add((rows[0], rows[-1], l, r))
    return sorted(boxes, key=lambda x: (x[0] // 20, x[2]))


def _to_px(box, xlim, ylim, x, y):
    """(row, column) of data point (x, y) in an axes frame with these limits (linear axes)."""
    top, bottom, left, right = box
    col = left + (x - xlim[0]) / (xlim[1] - xlim[0]) * (right - left)
    row = bottom + (y - ylim[0]) / (ylim[1] - ylim[0]) * (top - bottom)
    return row, col


def _near(mask, row, col, tol=2):
    """True where ``mask`` has a pixel within ``tol`` pixels of (row, col)."""
    r, c = int(np.rint(row)), int(np.rint(col))
    return bool(mask[max(r - tol, 0):r + tol + 1, max(c - tol, 0):c + tol + 1].any())


def _on_circle(mask, box, xlim, ylim, x, y, radius, n=24, tol=1):
    """Fraction of ``n`` points on the data circle (x, y, radius), those inside the frame, with a ``mask`` pixel
    within ``tol`` px."""
    top, bottom, left, right = box
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = [_to_px(box, xlim, ylim, x + radius * np.cos(t), y + radius * np.sin(t)) for t in a]
    pts = [(i, j) for i, j in pts if top + 2 < i < bottom - 2 and left + 2 < j < right - 2]
    return np.mean([_near(mask, i, j, tol) for i, j in pts]) if len(pts) >= n // 3 else 1.0


def _check_detections(path, shape, beads, *, voxel_um, origin_um, n_slices=6, dpi=110):
    """detections.png (tracking/plots.py overlay_slices) shows each found bead where it is, on a dark disc.

    Panels: ``n_slices`` evenly spaced inner slices of the stack, three per row, 4 x 4 in each at ``dpi``,
    the slice drawn over its own extent (x right, y down).  In the panel of slice k, every bead the slice
    cuts (|z_k - z| < r) has a yellow + at its (x, y), a section circle of radius sqrt(r^2 - h^2) (red where
    its centre is below the slice, cyan above) and, where the slice is near its middle, dark image pixels
    inside; no + is drawn anywhere else.  Returns the index labels of the beads found marked.
    """
    import math

    rgb = _rgb(path)
    ks = np.unique(np.linspace(0, shape[0] - 1, n_slices + 2).round().astype(int)[1:-1])
    cols = min(3, len(ks))
    rows = math.ceil(len(ks) / cols)
    assert rgb.shape[:2] == (4 * rows * dpi, 4 * cols * dpi)
    assert rgb.std() > 0.1                                           # not blank
    boxes = _axes_boxes(rgb)
    assert len(boxes) == len(ks)                                     # one panel per slice
    (dz, dy, dx), (oz, oy, ox) = voxel_um, origin_um
    xlim = (ox - dx / 2, ox + dx * (shape[2] - 0.5))
    ylim = (oy + dy * (shape[1] - 0.5), oy - dy / 2)                 # y down, as the image
    yellow, below, above = _colour(rgb, "yellow"), _colour(rgb, "tab:red"), _colour(rgb, "tab:cyan")
    grey = np.ptp(rgb, axis=2) < 0.03
    level = rgb.mean(axis=2)
    marked = set()
    for box, k in zip(boxes, ks):
        top, bottom, left, right = box
        px = (right - left) / (xlim[1] - xlim[0])                    # pixels per micrometre
        z = oz + k * dz
        inner = grey[top + 2:bottom - 1, left + 2:right - 1]
        fluid = np.percentile(level[top + 2:bottom - 1, left + 2:right - 1][inner], 90)
        marks = []
        for b in beads.itertuples():
            h = z - b.z_um
            if abs(h) >= b.r_um:
                continue
            row, col = _to_px(box, xlim, ylim, b.x_um, b.y_um)
            if not (top + 4 < row < bottom - 4 and left + 4 < col < right - 4):
                continue                                            # centre outside the picture: clipped
            marks.append((row, col))
            marked.add(b.Index)
            assert _near(yellow, row, col), (k, b)
            r = math.sqrt(b.r_um**2 - h * h)
            if r * px > 6:
                assert _on_circle(below if h > 0 else above, box, xlim, ylim, b.x_um, b.y_um, r) > 0.8, (k, b)
            if abs(h) < 0.5 * b.r_um:                                # the image is dark where the bead is
                a = np.linspace(0, 2 * np.pi, 12, endpoint=False)
                ring = [_to_px(box, xlim, ylim, b.x_um + 0.5 * r * np.cos(t), b.y_um + 0.5 * r * np.sin(t)) for t in a]
                vals = [level[int(np.rint(i)), int(np.rint(j))] for i, j in ring if grey[int(np.rint(i)), int(np.rint(j))]]
                assert len(vals) >= 6 and np.median(vals) < 0.5 * fluid, (k, b)
        ys, xs = np.nonzero(yellow[top + 1:bottom, left + 1:right])
        for i, j in zip(ys + top + 1, xs + left + 1):               # no + where no bead was found
            assert marks and min(math.hypot(i - r0, j - c0) for r0, c0 in marks) < 6, (k, i, j)
    return marked


def _check_validation_png(path, *, jump_D, cage_D, dpi=110):
    """validation.png (validate.plot_validation): three panels of 14 x 4.2 in at ``dpi``, with their data.

    Centre errors and error/sigma per axis in C0, C1, C2; the displacements per tap, truth in black and
    tracker in C3, on a log axis over the bins 1e-4..1 D with the 0.25 D jump threshold dashed in grey:
    the tracker's step at the jump's bin, the truth's at its cage steps' bins.
    """
    import matplotlib

    rgb = _rgb(path)
    assert rgb.shape[:2] == (round(4.2 * dpi), 14 * dpi)
    boxes = _axes_boxes(rgb)
    assert len(boxes) == 3
    assert len({b[0] for b in boxes}) == 1 and boxes[0][2] < boxes[1][2] < boxes[2][2]   # one row
    inside = [rgb[t + 2:b - 1, l + 2:r - 1] for t, b, l, r in boxes]
    for k in (0, 1):
        for c in ("C0", "C1", "C2"):
            assert _colour(inside[k], c).sum() > 50, (k, c)
    assert _colour(inside[2], "C3").sum() > 50 and not any(_colour(inside[2], c).any() for c in ("C0", "C1", "C2"))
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

    red, black = _colour(rgb, "C3"), rgb.max(axis=2) < 0.2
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
    marked = _check_detections(tmp_path / "v" / "detections.png", s.tap(1).shape, beads, voxel_um=s.voxel_um,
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
    table = pd.read_csv(tmp_path / "demo" / "track" / "score.csv").set_index("metric")["value"]
    assert table["recall"] >= 0.98 and table["precision"] >= 0.98
    assert table["jumps_true"] >= 1 and table["jump_recall"] == 1.0 and table["jumps_false"] == 0
    assert max(table["rmse_x_D"], table["rmse_y_D"], table["rmse_z_D"]) < 0.001
    assert json.loads((tmp_path / "demo" / "demo.json").read_text())["n"] == 256
    # a second run reuses the finished simulation
    assert main(["demo", "--out", str(tmp_path / "demo"), "-q"]) == 0
    assert "simulation: reusing" in capsys.readouterr().out
