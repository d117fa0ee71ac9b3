"""The real confocal stack of dark spheres (PERI's demo image) runs through tapjump track."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from figure_helpers import check_detections
from tapjump.cli import main
from tapjump.tracking import AccuracyWarning




def test_peri_stack_tracks_and_draws(peri_stack, tmp_path, capsys):
    # the data's README: voxel about 1 x 1 x 1, sphere diameter about 10 voxels
    out = tmp_path / "out"
    with pytest.warns(AccuracyWarning) as caught:   # 10 px per D and a 0.2 D PSF: coarse and blurred, and said so
        rc = main(["track", str(peri_stack), "--out", str(out), "--voxel-um", "1,1,1", "--diameter-um", "10", "-q",
                   "--plot"])
    assert rc == 0
    said = " ".join(str(w.message) for w in caught)
    assert "beads span 10 px" in said and "the PSF is wide" in said
    # the axial blur the fit wants lies beyond the Gaussian model's range, and the tracker says so
    assert "sigma_z = 3 um ended on its upper limit (3 voxels along z)" in said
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
    # detections.png: the found beads over six slices of the stack, each + on its bead's dark disc
    shape, vox, org = run["input"]["shape"], run["input"]["voxel_um"], run["input"]["origin_um"]
    import tifffile

    assert tuple(shape) == tifffile.imread(peri_stack).shape and vox == [1.0, 1.0, 1.0] and org == [0.0, 0.0, 0.0]
    marked = check_detections(out / "detections.png", shape, pos, voxel_um=vox, origin_um=org)
    # the six slices (7, 13, 20, 27, 34, 40 of 48) lie at most 7 voxels apart, less than a bead's 8-12: every bead
    # between them whose centre is in the picture (1 voxel in from its edges) is marked in some panel
    seen = pos[pos.x_um.between(0.5, shape[2] - 1.5) & pos.y_um.between(0.5, shape[1] - 1.5)
               & pos.z_um.between(7.0, 40.0)]
    assert len(seen) >= 25 and set(seen.index) <= marked
    assert len(pd.read_parquet(out / "jumps.parquet")) == 0
