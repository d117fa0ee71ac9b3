"""tapjump.tracking.locate: one tap located cold and warm on model stacks with known beads."""

from __future__ import annotations

import numpy as np
import pytest

from tapjump.tracking.config import TrackConfig
from tapjump.tracking.locate import BEAD_COLUMNS, locate_stack
from tapjump.tracking.refine import model_image
from tapjump.tracking.geometry import Geometry

VOX = (24.0, 12.0, 12.0)
PSF = (24.0, 12.0)
R = 300.0
SHAPE = (54, 150, 150)
CFG = TrackConfig(psf_sigma_um=PSF)


def _beads(seed=0):
    """Eight beads in two layers with gaps between them (z, y, x) um."""
    rng = np.random.default_rng(seed)
    return np.array([[330 + k * 640, 330 + i * 860, 330 + j * 860] for k in range(2) for i in range(2) for j in range(2)],
                    float) + rng.normal(0, 5, (8, 3))


def _image(centres, radii=None, seed=0, speck=None):
    """Fluid 300 ADU, beads 100 ADU, under the PSF, with shot-like noise; ``speck``: (centre, radius) of a small dark ball."""
    radii = np.full(len(centres), R) if radii is None else np.asarray(radii, float)
    c, r = np.asarray(centres, float), radii
    if speck is not None:
        c, r = np.vstack([c, speck[0]]), np.r_[r, speck[1]]
    f = np.clip(1 - model_image(SHAPE, c, r, Geometry(VOX, psf_sigma_um=PSF)), 0, 1)
    img = 100.0 + 200.0 * f
    img += np.random.default_rng(seed + 100).normal(0, 1, img.shape) * np.sqrt(16 + 400 * f)
    return img.astype(np.float32)


def _locate(img, **kw):
    return locate_stack(img, Geometry(VOX, (0.0, 0.0, 0.0), R), config=kw.pop('config', CFG), **kw)


def _match(found, truth):
    from scipy.spatial import cKDTree

    got = found[["z_um", "y_um", "x_um"]].to_numpy()
    d, idx = cKDTree(truth).query(got)
    return got - truth[idx], idx


def test_a_cold_tap_finds_every_bead_to_a_fraction_of_a_micrometre():
    c = _beads()
    res = _locate(_image(c))
    assert res.mode == "cold" and list(res.beads.columns[:len(BEAD_COLUMNS)]) == BEAD_COLUMNS
    assert len(res.beads) == 8 and res.n_refit == 8
    err, idx = _match(res.beads, c)
    assert len(set(idx)) == 8 and np.abs(err).max() < 1.0          # um, 0.0017 D
    assert np.all(np.abs(res.beads["r_um"] - R) < 1.0)
    assert res.scene.psf_sigma_um == PSF and res.scene.noise is not None
    assert {"normalise", "seeds", "heights", "psf", "refine"} <= set(res.timings)


def test_a_warm_tap_on_an_unchanged_image_keeps_every_bead_and_detects_nothing():
    c = _beads()
    img = _image(c)
    cold = _locate(img)
    warm = _locate(img, prev=cold.beads, scene=cold.scene)
    assert warm.mode == "warm" and warm.n_new == 0 and warm.n_lost == 0
    assert warm.skipped_fraction == 1.0
    a = cold.beads.sort_values("x_um")[["z_um", "y_um", "x_um"]].to_numpy()
    b = warm.beads.sort_values("x_um")[["z_um", "y_um", "x_um"]].to_numpy()
    assert np.abs(a - b).max() < 0.3     # the same image: the fits stay within their noise


def test_a_jump_is_dropped_as_lost_and_found_again_where_it_landed():
    c0 = _beads()
    c1 = c0 + np.random.default_rng(3).normal(0, 1.8, c0.shape)   # cage motion, ~0.003 D
    c1[5] += [-60.0, 130.0, 150.0]                                  # 0.35 D into free space
    cold = _locate(_image(c0))
    warm = _locate(_image(c1, seed=1), prev=cold.beads, scene=cold.scene)
    assert warm.n_lost == 1 and warm.n_new == 1 and len(warm.beads) == 8
    err, idx = _match(warm.beads, c1)
    assert len(set(idx)) == 8 and np.abs(err).max() < 1.0
    assert warm.skipped_fraction == pytest.approx(1 - 1 / 8)


def test_a_bead_that_left_is_dropped_and_its_place_not_reseeded():
    c0 = _beads()
    cold = _locate(_image(c0))
    gone = np.delete(c0, 2, axis=0)
    warm = _locate(_image(gone, seed=2), prev=cold.beads, scene=cold.scene)
    assert warm.n_lost == 1 and warm.n_new == 0 and len(warm.beads) == 7
    err, _ = _match(warm.beads, gone)
    assert np.abs(err).max() < 1.0


def test_a_small_dark_region_that_fits_no_bead_is_remembered_and_skipped():
    c = _beads()
    speck = (np.array([330.0, 760.0, 760.0]), 0.55 * R)   # between the beads of the lower layer
    img = _image(c, speck=speck)
    cold = _locate(_image(c))
    first = _locate(img, prev=cold.beads, scene=cold.scene)
    assert len(first.beads) == 8 and first.n_new >= 1          # seeded, but no bead fitted there
    assert len(first.scene.ghosts) == 1
    centroid, volume = first.scene.ghosts[0]
    assert np.linalg.norm(np.asarray(centroid) - speck[0]) < 0.25 * R
    second = _locate(img, prev=first.beads, scene=first.scene)
    assert second.n_new == 0 and len(second.beads) == 8     # the same region, unchanged: not searched again
    assert len(second.scene.ghosts) == 1


def test_an_empty_stack_gives_no_bead_and_a_single_section_is_refused():
    res = _locate(np.full(SHAPE, 300.0, np.float32) + np.random.default_rng(0).normal(0, 4, SHAPE).astype(np.float32))
    assert res.mode == "cold" and len(res.beads) == 0
    with pytest.raises(ValueError, match="single sections go through"):
        _locate(np.zeros(SHAPE[1:], np.float32))


def test_a_fitted_psf_width_on_a_search_limit_is_warned_about():
    """A width on its limit (3 voxels up, 0.05 down, along its own axis) means the model does not fit: warned,
    naming the axis; widths inside the range say nothing."""
    from tapjump.tracking import AccuracyWarning
    from tapjump.tracking.locate import PSF_LIMITS_VOXELS, psf_limit_warnings

    vox = (24.0, 12.0, 10.0)
    assert PSF_LIMITS_VOXELS == (0.05, 3.0)
    assert psf_limit_warnings((71.9, 29.9), vox) == []
    with pytest.warns(AccuracyWarning) as caught:
        msgs = psf_limit_warnings((72.0, 0.5), vox)
    assert len(msgs) == 2 and [str(w.message) for w in caught] == msgs
    assert "sigma_z = 72 um ended on its upper limit (3 voxels along z)" in msgs[0] and "z step" in msgs[0]
    assert "sigma_xy = 0.5 um ended on its lower limit (0.05 voxels along x)" in msgs[1]


def test_a_cap_beyond_the_top_face_is_found_and_its_neighbour_below_stays_unbiased():
    # the box spans z in [-12, 1284] um; bead 1 lies 0.67 R above the top face, touching bead 0 below it
    top = SHAPE[0] * VOX[0] - 0.5 * VOX[0]
    c = np.array([[top - 0.8 * R, 900.0, 700.0], [top + 0.67 * R, 900.0, 700.0 + 439.0], [330.0, 400.0, 400.0]])
    img = _image(c, seed=4)
    found = {}
    for mv in (0.12, 0.35):
        res = _locate(img, config=TrackConfig(psf_sigma_um=PSF, min_visible=mv))
        err, idx = _match(res.beads, c)
        found[mv] = (res.beads.reset_index(drop=True), err, idx)
    beads, err, idx = found[0.12]
    assert sorted(idx) == [0, 1, 2]
    cap = beads.index[idx == 1][0]
    assert beads.loc[cap, "edge"] and beads.loc[cap, "visible"] < 0.3
    sig = beads[["sigma_z_um", "sigma_y_um", "sigma_x_um"]].to_numpy()
    assert np.all(np.abs(err) < 4 * sig)                      # the cap too: its error within its (larger) sigma
    below = beads.index[idx == 0][0]
    # without the cap in the model (min_visible 0.35 does not seed it) the bead below is pulled off in z
    beads35, err35, idx35 = found[0.35]
    assert 1 not in set(idx35)
    z35 = abs(err35[list(idx35).index(0), 0])
    assert z35 > 5 * sig[below, 0] and abs(err[below, 0]) < 3 * sig[below, 0]
