"""Stage 1 and 2: seeds from the dark mask, container and floor, height from apparent radius."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage as ndi

from tapjump.tracking.detect import (Levels, block_mean, block_normalised, distance_transform, find_container,
                             find_floor, fluid_levels, normalise, seed_beads)
from tapjump.tracking.height import fit_height, stack_heights
from tapjump.tracking.refine import effective_sigmas, model_image
from tapjump.tracking.geometry import Container, Geometry

VOX = (24.0, 12.0, 12.0)
PSF = (24.0, 12.0)
R = 300.0


def _lattice(rng):
    pts = [[300 + k * 560, 320 + i * 610, 320 + j * 610 + (k % 2) * 300] for i in range(3) for j in range(3)
           for k in range(2)]
    return np.array(pts, float) + rng.normal(0, 4, (len(pts), 3))


@pytest.mark.parametrize("z0,R_", [(40.0, 300.0), (-120.5, 250.0), (0.0, 300.0)])
def test_fit_height_is_exact_on_sections_of_a_sphere(z0, R_):
    z = np.linspace(z0 - 0.7 * R_, z0 + 0.7 * R_, 9)
    got_z, got_R = fit_height(z, R_**2 - (z - z0) ** 2)
    assert got_z == pytest.approx(z0, abs=1e-9) and got_R == pytest.approx(R_, rel=1e-12)


def test_fit_height_equator_is_well_conditioned():
    """Slices symmetric about the equator: the radius barely changes there, the height is still exact."""
    z = np.array([-24.0, 0.0, 24.0]) + 500.0
    got_z, got_R = fit_height(z, 300.0**2 - (z - 500.0) ** 2)
    assert got_z == pytest.approx(500.0, abs=1e-8) and got_R == pytest.approx(300.0)
    assert all(map(math.isnan, fit_height([1.0], [4.0])))


def test_seeds_and_heights_on_a_model_stack():
    rng = np.random.default_rng(3)
    c = _lattice(rng)
    shape = (62, 200, 210)
    P = model_image(shape, c, np.full(len(c), R), Geometry(VOX, psf_sigma_um=PSF))
    img = 100 + 200 * (1 - P) * np.exp(-np.arange(shape[0])[:, None, None] * VOX[0] / 8000)  # attenuation
    lv = fluid_levels(img)
    f = normalise(img, lv)
    assert abs(float(np.median(f[P < 1e-3])) - 1) < 0.05 and abs(float(np.median(f[P > 1 - 1e-3]))) < 0.02
    seeds, peak = seed_beads(f, Geometry(VOX, (0, 0, 0), R))
    assert len(seeds) == len(c)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(c).query(seeds)
    assert d.max() < 30.0  # a voxel or so
    sxy, sz = effective_sigmas(PSF, VOX)
    cen, rad, used = stack_heights(f, seeds, Geometry(VOX, (0, 0, 0), R), sigma_z_um=sz, pad_um=3 * sxy)
    d2, idx = cKDTree(c).query(cen)
    assert np.all(used >= 2)
    # height from r(z) on a noiseless model stack: to a fiftieth of a slice (24 um), 0.52 um at worst here
    assert np.abs(cen[:, 0] - c[idx, 0]).max() < 2.0
    # the radius with the axial blur added back: unbiased to 0.4 um (without it the radii come out 1 um small)
    assert np.abs(rad - R).max() < 1.0 and abs(float(np.mean(rad - R))) < 0.4
    # stage 2 on every 2nd row and column (what stride 2 uses) starts the refinement as well
    cen2, rad2, used2 = stack_heights(f, seeds, Geometry(VOX, (0, 0, 0), R), sigma_z_um=sz, pad_um=3 * sxy, step=2)
    assert np.abs(cen2[:, 0] - c[idx, 0]).max() < 15.0 and np.abs(rad2 - R).max() < 15.0
    assert np.abs(cen2[:, 1:] - cen[:, 1:]).max() < 12.0


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10**6), shape=st.tuples(st.integers(1, 9), st.integers(1, 12), st.integers(1, 12)),
       samp=st.tuples(*[st.floats(0.5, 40.0)] * 3), frac=st.floats(0.05, 0.95))
def test_distance_transform_equals_scipy(seed, shape, samp, frac):
    mask = np.random.default_rng(seed).random(shape) < frac
    got = distance_transform(mask, samp)
    assert got.shape == mask.shape
    np.testing.assert_allclose(got, ndi.distance_transform_edt(mask, sampling=samp), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(distance_transform(mask[0], samp[1:]), ndi.distance_transform_edt(mask[0], sampling=samp[1:]),
                               rtol=1e-12, atol=1e-12)


def test_block_means_of_the_normalised_stack_match_numpy():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 1000, (7, 20, 23)).astype(np.uint16)
    lv = Levels(rng.random(7) * 10, 500 + rng.random(7) * 10)
    ref = (img - lv.dark[:, None, None]) / (lv.fluid - lv.dark)[:, None, None]
    np.testing.assert_allclose(normalise(img, lv), ref, rtol=1e-6, atol=1e-6)
    # far faces padded with their edge values (a partial block is not darkened by missing voxels)
    pad = np.pad(ref, [(0, 1), (0, 1), (0, 1)], mode="edge")
    want = pad.reshape(4, 2, 7, 3, 8, 3).mean(axis=(1, 3, 5))
    np.testing.assert_allclose(block_normalised(img, lv, (2, 3, 3)), want, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(block_mean(ref, (2, 3, 3)), want, rtol=1e-6, atol=1e-6)
    # pixel types the kernels are not compiled for are converted (a float16 TIFF reads as float16)
    np.testing.assert_allclose(normalise(img.astype(np.float16), lv), normalise(img, lv), rtol=2e-3, atol=2e-3)
    np.testing.assert_allclose(block_normalised(img.astype(np.float16), lv, (2, 3, 3)), want, rtol=2e-3, atol=2e-3)


def test_container_wall_is_found_and_absent_wall_skipped():
    shape = (8, 120, 140)
    yy, xx = np.mgrid[: shape[1], : shape[2]] * 12.0
    inside = (yy - 700.0) ** 2 + (xx - 760.0) ** 2 < 650.0**2
    rng = np.random.default_rng(0)
    img = np.where(inside, 300.0, 100.0)[None].repeat(shape[0], 0) + rng.normal(0, 5, shape)
    cont = find_container(img, Geometry(VOX, (0, 0, 0)))
    assert cont is not None
    assert cont.axis_yx_um == pytest.approx((700.0, 760.0), abs=6.0)
    assert cont.diameter_um == pytest.approx(1300.0, abs=12.0)
    mask = cont.inside(shape[1:], (0, 0), (12.0, 12.0))
    assert (mask == inside).mean() > 0.99
    assert find_container(300.0 + rng.normal(0, 5, shape), Geometry(VOX, (0, 0, 0))) is None


def test_floor_is_found_below_the_fluid():
    norm = np.ones((20, 30, 30), np.float32)
    norm[:5] = 0.02  # glass below the fluid
    assert find_floor(norm, None, Geometry(VOX, (100.0, 0, 0))) == pytest.approx(100 + 24 * 4.5)
    assert find_floor(np.ones((5, 4, 4)), None, Geometry(VOX, (0, 0, 0))) is None
    assert isinstance(Container((0, 0), 10).to_dict(), dict)


@pytest.mark.parametrize("preset", ["realistic", "lowsnr"])
def test_container_wall_is_located_to_a_micrometre_in_a_rendered_noisy_stack(preset):
    """A realistic or low-SNR render (PSF 12 um laterally, shot + read noise, beads against the wall): the
    sub-pixel wall fit puts the axis and the diameter within 1.5 um (the pixel-edge circle alone is ~6 um
    wide, and at low SNR 2.3 px out)."""
    from tapjump.simulation.render import RenderParams, Window, render_image

    params = RenderParams.preset(preset, container_diameter_um=2400.0, container_axis_yx_um=(1300.0, 1250.0),
                                 seed=2)
    ang = np.linspace(0, 2 * np.pi, 7)[:-1]
    c = np.column_stack([np.full(6, 320.0), 1300.0 + 890.0 * np.sin(ang), 1250.0 + 890.0 * np.cos(ang)])
    c = np.vstack([c, [[320.0, 1300.0, 1250.0], [920.0, 1300.0, 1250.0]]])
    win = Window((0.0, 2500.0), (0.0, 2600.0), (0.0, 1300.0))
    img = render_image(c, np.full(len(c), 300.0), params, win)
    vox = tuple(params.voxel_um)
    origin = tuple(0.5 * v for v in vox)   # Window from 0: voxel centres half a voxel in
    cont = find_container(img, Geometry(vox, origin))
    assert cont is not None
    assert cont.diameter_um == pytest.approx(2400.0, abs=1.5)
    assert np.hypot(cont.axis_yx_um[0] - 1300.0, cont.axis_yx_um[1] - 1250.0) < 1.5


def test_wall_refinement_corrects_a_first_circle_three_pixels_out():
    """A first circle 3 px outside the wall (at low SNR the pixel-edge circle can sit 2.3 px out): the
    sub-pixel fit brings the diameter back to within 2 um."""
    from tapjump.tracking.detect import _refine_wall

    from tapjump.simulation.render import RenderParams, Window, render_image

    params = RenderParams.preset("lowsnr", container_diameter_um=2400.0, container_axis_yx_um=(1300.0, 1250.0),
                                 seed=3)
    win = Window((0.0, 2500.0), (0.0, 2600.0), (0.0, 1300.0))
    img = render_image(np.zeros((0, 3)), np.zeros(0), params, win)
    vox = tuple(params.voxel_um)
    origin = tuple(0.5 * v for v in vox)
    norm = normalise(img, fluid_levels(img))
    cont = _refine_wall(norm, (1300.0, 1250.0), 1200.0 + 3.0 * vox[1], voxel_um=vox, origin_um=origin)
    assert cont.diameter_um == pytest.approx(2400.0, abs=2.0)


def test_tap_blocks_equal_the_separate_passes():
    """One read of the stack gives the levels, the normalised coarse blocks and the fit blocks of three passes."""
    from tapjump.tracking.detect import bin_factors, block_normalised, fluid_levels, level_block, tap_blocks
    from tapjump.tracking.refine import fit_grid

    rng = np.random.default_rng(2)
    img = (1000 + 800 * rng.random((10, 101, 94))).astype(np.uint16)   # sizes not multiples of the blocks
    vox, R = (24.0, 12.0, 12.0), 300.0
    inside = np.ones(img.shape[1:], bool)
    inside[:, :9] = False
    lv, coarse, means = tap_blocks(img, Geometry(vox, (0.0, 0.0, 0.0), R), inside=inside)
    want = fluid_levels(img, inside=inside, block=level_block(R, vox))
    np.testing.assert_allclose(lv.dark, want.dark, rtol=1e-9)
    np.testing.assert_allclose(lv.fluid, want.fluid, rtol=1e-9)
    np.testing.assert_allclose(coarse, block_normalised(img, lv, bin_factors(R, vox)), atol=2e-6)
    kw = dict(noise=(4.0, 1.0), factors=(2, 4, 4))
    g = fit_grid(img, Geometry(vox), slice_means=means, **kw)
    np.testing.assert_allclose(g.image, fit_grid(img, Geometry(vox), **kw).image, rtol=1e-6)
