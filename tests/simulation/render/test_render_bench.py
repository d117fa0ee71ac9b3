"""The renderer benchmark runs end to end on a tiny stack and agrees with its numpy reference."""

from __future__ import annotations

import argparse
import json

import numpy as np

from tapjump.validation.bench import render as render_bench
from tapjump.simulation.render import RenderParams, Window, render_image


def test_bench_tiny_stack_matches_reference(tmp_path, capsys):
    p = argparse.ArgumentParser()
    render_bench.add_arguments(p)
    out = tmp_path / "bench.json"
    args = p.parse_args(["--shape", "32", "96", "96", "--repeat", "1", "--out", str(out)])
    assert render_bench.run(args) == 0
    res = json.loads(out.read_text())
    assert res["voxels"] == 32 * 96 * 96 and res["same_statistics"]
    assert res["noise_free_mean_rel_diff"] < 1e-4
    assert "M voxels/s" in capsys.readouterr().out


def test_reference_noise_free_image_close_to_fast_one():
    params = RenderParams.preset("realistic", noise=False, dtype="float32", container_axis_yx_um=(576.0, 576.0),
                                 container_diameter_um=1100.0)
    box = (600.0, 1152.0, 1152.0)
    c = render_bench.fcc_packing(box, 600.0, 0.6, container=(576.0, 576.0, 1100.0))
    r = np.full(len(c), 300.0)
    w = Window((0.0, box[2]), (0.0, box[1]), (0.0, box[0]))
    fast = render_image(c, r, params, w).astype(np.float64)
    ref = render_bench.reference_render(c, r, params, w).astype(np.float64)
    fluid = fast.max()
    # the reference's plain quadrature misplaces coverage near the poles by a few percent of a voxel
    assert np.abs(fast - ref).max() < 0.03 * fluid
    assert abs(fast.mean() - ref.mean()) < 1e-4 * fluid
