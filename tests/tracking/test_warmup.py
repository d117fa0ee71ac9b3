"""The tracker's warm-up: a tiny made-up sequence tracked to compile the kernels, nothing left behind."""

from __future__ import annotations

import tempfile

import numpy as np

from tapjump.tracking.warmup import _stacks, warm_up


def test_the_warm_up_scene_holds_two_dark_spheres_in_uint16_stacks():
    stacks = list(_stacks())
    assert len(stacks) == 3 and all(s.dtype == np.uint16 and s.shape == (24, 64, 64) for s in stacks)
    s = stacks[0].astype(float)
    # sphere centres near (200, 230, 200) and (330, 500, 560) um on 24 x 12 x 12 um voxels
    assert s[8, 19, 16] < 300 < 800 < s[8, 60, 5] and s[13, 41, 46] < 300


def test_warm_up_tracks_and_leaves_nothing_behind(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    assert warm_up() > 0
    assert list(tmp_path.iterdir()) == []
