"""Sequences on disk: run directories, truth.parquet, periodic edges, --around-jumps, the CLI."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pandas as pd
import pytest
from render_helpers import write_fake_run

from tapjump.acquisition import open_sequence
from tapjump.simulation.render import RenderParams, Window, choose_around_jumps, load_positions, render_sequence

TRUTH_COLUMNS = ["tap", "particle", "x_um", "y_um", "z_um", "r_um", "visible", "d_D", "jumped"]


def _lattice_run(tmp_path, L=24.0, frames=30, jump_taps=(5, 12, 13, 20)):
    """Spheres on a square lattice (spacing 3 R) in two layers; chosen spheres fall 0.4 D at given taps."""
    g = np.arange(1.5, L, 3.0)
    X, Y = np.meshgrid(g, g, indexing="ij")
    base = np.concatenate([np.stack([X.ravel(), Y.ravel(), np.full(X.size, 1.0)], 1),
                           np.stack([X.ravel() + 1.5, Y.ravel() + 1.5, np.full(X.size, 2.6)], 1)])
    base[:, :2] %= L
    N = len(base)
    rng = np.random.default_rng(0)
    pos = np.repeat(base[None], frames, axis=0)
    pos[:, :, :2] += rng.normal(0, 0.003, (frames, N, 2)).cumsum(axis=0)  # cage motion, units of R
    jumps = []
    upper = np.arange(X.size, N)
    near = upper[np.argsort(np.hypot(base[upper, 0] - L / 2, base[upper, 1] - L / 2))]
    for n, t in enumerate(jump_taps):
        s = int(near[2 * n])  # upper-layer spheres near the axis
        before = pos[t - 1, s].copy()
        pos[t:, s, 1] += 0.8  # 0.4 D sideways (all the same way: no collisions)
        after = pos[t, s]
        jumps.append(dict(tap=t, sphere=s, x_before=before[0], y_before=before[1], z_before=before[2],
                          x_after=after[0], y_after=after[1], z_after=after[2], d_D=0.4, dz_D=-0.01))
    wrapped = pos.copy()
    images = np.zeros((frames, N, 2), np.int32)
    images[..., :2] = np.floor(wrapped[..., :2] / L).astype(np.int32)
    wrapped[..., :2] -= L * images
    return write_fake_run(tmp_path / "run", wrapped, images, np.arange(frames), L, jumps), N


def test_load_positions_from_run_directory_unwraps_and_converts(tmp_path):
    run, N = _lattice_run(tmp_path)
    src = load_positions(run)
    assert list(src.taps[:3]) == [0, 1, 2] and src.box_xy_um == (7200.0, 7200.0)
    ids, xyz, r = src.frame(4)
    assert len(ids) == N and np.all(r == 300.0)
    ids5, xyz5, _ = src.frame(5)
    d = np.linalg.norm(xyz5 - xyz, axis=1) / 600.0
    assert d.max() == pytest.approx(0.4, abs=0.01)
    assert len(src.jumps) == 4 and src.jumps["x_um"].iloc[0] > 0


def test_render_sequence_reads_back_with_truth(tmp_path):
    run, N = _lattice_run(tmp_path)
    p = RenderParams.preset("realistic", voxel_um=(48.0, 24.0, 24.0))
    out = render_sequence(run, tmp_path / "seq", params=p, taps="3:7")
    seq = open_sequence(out)
    assert len(seq) == 4 and list(seq.taps) == [3, 4, 5, 6]
    assert seq.voxel_um == pytest.approx((48.0, 24.0, 24.0))
    assert seq[0].dtype == np.uint16 and seq[0].ndim == 3
    assert seq.meta.container is not None and seq.meta.container.diameter_um == 6000.0
    truth = pd.read_parquet(out / "truth.parquet")
    assert all(c in truth.columns for c in TRUTH_COLUMNS)
    axis = np.array(seq.meta.container.axis_yx_um)
    rho = np.hypot(truth["y_um"] - axis[0], truth["x_um"] - axis[1])
    assert (rho + truth["r_um"] <= 3000.0 + 1e-9).all()  # nothing cut by or outside the wall
    assert truth.groupby("tap").size().min() >= 50  # beads touching the wall come and go
    j = truth[truth["jumped"]]
    assert list(j["tap"]) == [5] and j["d_D"].iloc[0] == pytest.approx(0.4, abs=0.01)
    assert truth[truth["tap"] == 3]["d_D"].isna().all()
    saved = RenderParams.load(out / "render.json")
    assert saved.voxel_um == (48.0, 24.0, 24.0) and saved.container_axis_yx_um is not None
    # origin: first voxel centre, image frame; the truth lies inside the imaged box
    oz, oy, ox = seq.origin_um
    Z, Y, X = seq.shape
    assert truth["x_um"].between(ox - 12, ox - 12 + 24 * X).all()


def test_periodic_edge_sphere_renders_whole(tmp_path):
    L = 12.0
    pos = np.array([[[0.2, 6.0, 1.0], [6.0, 6.0, 1.0]]])  # sphere 0 crosses x = 0
    run = write_fake_run(tmp_path / "run", pos, np.zeros((1, 2, 2), np.int32), [0], L)
    p = RenderParams.preset("ideal", voxel_um=(24.0, 12.0, 12.0))
    w = Window((0.0, 3600.0), (0.0, 3600.0), (0.0, 600.0))
    out = render_sequence(run, tmp_path / "seq", params=p, window=w)
    img = open_sequence(out)[0].astype(np.float64)
    dark = (1.0 - img).sum() * 12 * 12 * 24
    assert dark == pytest.approx(2 * 4 / 3 * math.pi * 300.0 ** 3, rel=1e-5)
    truth = pd.read_parquet(out / "truth.parquet")
    t0 = truth[truth["particle"] == 0]
    assert len(t0) == 2 and t0["visible"].sum() == pytest.approx(1.0, abs=1e-4)
    assert sorted(t0["copy"]) == [0, 1] or sorted(t0["copy"]) != [0]


def test_section_sequence_has_apparent_radius_and_side(tmp_path):
    run, N = _lattice_run(tmp_path)
    p = RenderParams.preset("section", voxel_um=(2.0, 12.0, 12.0))
    out = render_sequence(run, tmp_path / "sec", params=p, taps=[0, 1])
    seq = open_sequence(out)
    assert seq.is_section and seq[0].dtype == np.uint8 and seq.origin_um[0] == 550.0
    truth = pd.read_parquet(out / "truth.parquet")
    assert {"r_apparent_um", "above"} <= set(truth.columns)
    lower = truth[~truth["above"]]
    assert lower["r_apparent_um"].to_numpy() == pytest.approx(math.sqrt(300.0 ** 2 - 250.0 ** 2), rel=0.02)
    assert truth["above"].any() and (~truth["above"]).any()


def test_around_jumps_picks_taps_and_placement(tmp_path):
    run, N = _lattice_run(tmp_path)
    p = RenderParams.preset("realistic")
    src = load_positions(run)
    axis, taps, win, n = choose_around_jumps(src, 2, p)
    assert taps == [11, 12, 13] and n >= 2
    with pytest.raises(Exception, match="fewer than"):
        choose_around_jumps(src, 9, p)


def test_around_jumps_widened_to_min_taps(tmp_path):
    run, N = _lattice_run(tmp_path)  # frames 0..29, jumps at taps 5, 12, 13, 20
    p = RenderParams.preset("realistic")
    src = load_positions(run)
    axis, taps, win, n = choose_around_jumps(src, 2, p, min_taps=8)
    # the shortest range is 11..13; widened alternately later and earlier to 8 contiguous taps
    assert taps == list(range(9, 17)) and n >= 2
    axis, taps, win, n = choose_around_jumps(src, 2, p, allowed_taps=range(0, 16), min_taps=8)
    assert taps == list(range(8, 16))  # no later taps allowed: widened earlier only
    with pytest.raises(Exception, match="fewer than the 40"):
        choose_around_jumps(src, 2, p, min_taps=40)


def test_cli_render_around_jumps(tmp_path):
    from tapjump.simulation.render import _cli as _render_cli

    run, N = _lattice_run(tmp_path)
    parser = argparse.ArgumentParser(prog="tapjump")
    _render_cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["render", str(run), "--preset", "realistic", "--out", str(tmp_path / "s"),
                              "--around-jumps", "2", "--set", "voxel_um=[48,24,24]", "--compression", "none"])
    assert args.func(args) == 0
    seq = open_sequence(tmp_path / "s")
    assert list(seq.taps) == [11, 12, 13]
    side = json.loads((tmp_path / "s" / "sequence.json").read_text())
    assert side["provenance"]["around_jumps"]["in_scored_volume"] >= 2
    truth = pd.read_parquet(tmp_path / "s" / "truth.parquet")
    assert truth["jumped"].sum() == 2


def test_displacement_across_the_periodic_edge_uses_unwrapped_positions(tmp_path):
    L = 12.0
    pos = np.array([[[0.2, 6.0, 1.0], [6.0, 6.0, 1.0]], [[11.9, 6.0, 1.0], [6.0, 6.0, 1.0]]])
    images = np.array([[[0, 0], [0, 0]], [[-1, 0], [0, 0]]], np.int32)  # sphere 0 moved by -0.3 R
    run = write_fake_run(tmp_path / "run", pos, images, [0, 1], L)
    p = RenderParams.preset("ideal")
    out = render_sequence(run, tmp_path / "seq", params=p, window=Window((0.0, 3600.0), (0.0, 3600.0), (0, 600)))
    truth = pd.read_parquet(out / "truth.parquet")
    moved = truth[(truth["tap"] == 1) & (truth["particle"] == 0)]
    assert len(moved) == 2 and moved["d_D"].to_numpy() == pytest.approx([0.15, 0.15])
    assert not truth["jumped"].any()


def test_around_jumps_within_given_taps_and_for_sections(tmp_path):
    run, N = _lattice_run(tmp_path)
    src = load_positions(run)
    p = RenderParams.preset("realistic")
    axis, taps, win, n = choose_around_jumps(src, 1, p, allowed_taps=range(15, 30))
    assert taps == [19, 20] and n == 1
    # sections: a jump counts when the moved bead is cut by the plane (upper layer at 780 um, plane 550 um)
    s = RenderParams.preset("section")
    assert choose_around_jumps(src, 2, s)[1] == [11, 12, 13]
    with pytest.raises(Exception, match="fewer than"):
        choose_around_jumps(src, 1, s.replace(section_z_um=2000.0), allowed_taps=range(0, 4))
    with pytest.raises(Exception, match="no placement"):
        choose_around_jumps(src, 1, s.replace(section_z_um=2000.0))  # the plane cuts no moved bead


def test_polydisperse_radii_from_run_json(tmp_path):
    L = 12.0
    pos = np.array([[[3.0, 6.0, 1.0], [8.0, 6.0, 1.2]]])
    run = write_fake_run(tmp_path / "run", pos, np.zeros((1, 2, 2), np.int32), [0], L)
    meta = json.loads((run / "run.json").read_text())
    meta["radii"] = [1.0, 1.2]
    (run / "run.json").write_text(json.dumps(meta))
    out = render_sequence(run, tmp_path / "seq", params=RenderParams.preset("ideal"),
                          window=Window((0.0, 3600.0), (0.0, 3600.0), (0.0, 720.0)))
    truth = pd.read_parquet(out / "truth.parquet").sort_values("particle")
    assert truth["r_um"].tolist() == pytest.approx([300.0, 360.0])
    img = open_sequence(out)[0].astype(np.float64)
    assert (1 - img).sum() * 12 * 12 * 24 == pytest.approx(4 / 3 * math.pi * (300.0 ** 3 + 360.0 ** 3), rel=1e-5)
