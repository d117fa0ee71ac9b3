"""The worked example runs as a user would run it: a folder of per-tap TIFFs in, a catalogue and a figure out."""

from __future__ import annotations

import runpy
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "track_folder.py"


def _taps_folder(tmp_path) -> Path:
    """Three taps of nine beads on a loose grid; bead 4 jumps 0.40 D down and sideways before image 2."""
    from tapjump.simulation.render import RenderParams, Window, render_sequence

    rng = np.random.default_rng(1)
    base = np.array([[400.0 + 800 * i, 400.0 + 800 * j, 320.0] for i in range(3) for j in range(3)])
    rows = []
    for tap in range(3):
        c = base + rng.normal(0, 1.5, base.shape)
        if tap == 2:
            c[4] += [160.0, 160.0, -20.0]
        rows += [{"tap": tap, "particle": k, "x_um": x, "y_um": y, "z_um": z} for k, (x, y, z) in enumerate(c)]
    pd.DataFrame(rows).to_parquet(tmp_path / "pos.parquet")
    params = RenderParams.preset("realistic", container_diameter_um=None, seed=5)
    seq = render_sequence(tmp_path / "pos.parquet", tmp_path / "rendered", params=params,
                          window=Window((0.0, 2400.0), (0.0, 2400.0), (0.0, 700.0)))
    # what a user has: the TIFFs only (the voxel size rides in their metadata), no truth, no sidecar
    taps = tmp_path / "taps"
    taps.mkdir()
    for f in sorted(Path(seq).glob("*.tif")):
        shutil.copy(f, taps / f.name)
    return taps


def test_the_example_catalogues_the_jump_and_draws_the_figure(tmp_path, capsys):
    taps = _taps_folder(tmp_path)
    out = tmp_path / "tracked"
    main = runpy.run_path(str(EXAMPLE))["main"]
    assert main([str(taps), str(out), "--diameter-um", "600"]) == 0
    printed = capsys.readouterr().out
    assert "3 taps" in printed and "9 beads tracked; 1 jumps catalogued" in printed
    jumps = pd.read_parquet(out / "jumps.parquet")
    assert len(jumps) == 1
    j = jumps.iloc[0]
    assert j["tap"] == 2
    want = np.linalg.norm([160.0, 160.0, -20.0]) / 600.0          # 0.38 D
    assert abs(j["d_D"] - want) < 0.005 and j["dz_um"] < 0
    png = _image(out / "displacements.png")
    assert png.shape[0] > 300 and png.std() > 0.05                # drawn, not blank


def _image(path: Path) -> np.ndarray:
    import matplotlib.image

    return matplotlib.image.imread(path)


def test_the_example_runs_from_the_command_line(tmp_path):
    taps = _taps_folder(tmp_path)
    res = subprocess.run([sys.executable, str(EXAMPLE), str(taps), str(tmp_path / "out"), "--diameter-um", "600"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "1 jumps catalogued" in res.stdout and (tmp_path / "out" / "displacements.png").is_file()
