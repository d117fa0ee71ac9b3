"""The real confocal stack of dark spheres (PERI's demo image) runs through tapjump track."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from tapjump.tracking import AccuracyWarning
from tapjump.cli import main


def test_peri_stack_tracks_and_draws(peri_stack, tmp_path, capsys):
    # the data's README: voxel about 1 x 1 x 1, sphere diameter about 10 voxels
    out = tmp_path / "out"
    with pytest.warns(AccuracyWarning) as caught:   # 10 px per D and a 0.2 D PSF: coarse and blurred, and said so
        rc = main(["track", str(peri_stack), "--out", str(out), "--voxel-um", "1,1,1", "--diameter-um", "10", "-q",
                   "--plot"])
    assert rc == 0
    said = " ".join(str(w.message) for w in caught)
    assert "beads span 10 px" in said and "the PSF is wide" in said
    text = capsys.readouterr().out
    assert "only one tap" in text
    pos = pd.read_parquet(out / "positions.parquet")
    assert len(pos) >= 25                                   # by eye the stack holds about 40 spheres
    assert pos.r_um.between(3.75, 6.25).all()
    sig = pos[["sigma_x_um", "sigma_y_um", "sigma_z_um"]]
    assert np.isfinite(sig.to_numpy()).all() and (sig.median() < 0.1).all()   # voxels; beads cut by a face: larger
    run = json.loads((out / "run.json").read_text())
    sz, sxy = run["scene"]["psf_sigma_um"]
    assert 0.5 < sxy < 5 and 0.5 < sz < 5                  # a blurred, not a sharp and not a flat, image
    assert (out / "detections.png").stat().st_size > 10_000
    assert len(pd.read_parquet(out / "jumps.parquet")) == 0
