"""Cramer-Rao bound of the bead centre: scaling with photons, and no unbiased estimator beats it."""

from __future__ import annotations

import numpy as np
import pytest

from tapjump.errors import ParameterError
from tapjump.simulation.render import RenderParams, render_image
from tapjump.validation.crb import _scene, crb_centre, fisher_information
from tapjump.tracking.geometry import Geometry

#: A small bead (20 px across) under the realistic preset's detector: fast to render and to fit.
SMALL = RenderParams.preset("realistic", diameter_um=240.0, attenuation_length_um=None, lateral_amplitude=0.0,
                            photons=50.0)


def test_pure_poisson_bound_scales_as_one_over_sqrt_photons():
    p = SMALL.replace(read_noise_e=0.0, dtype="float32")
    a = crb_centre(p.replace(photons=100.0))
    b = crb_centre(p.replace(photons=400.0))
    np.testing.assert_allclose(a / b, 2.0, rtol=1e-6)
    # with read noise the dim image loses more: the ratio is above 2 (read noise matters less at 400 photons)
    c = crb_centre(SMALL.replace(photons=100.0)) / crb_centre(SMALL.replace(photons=400.0))
    assert np.all(c > 2.0) and np.all(c < 2.5)


def test_bound_is_converged_and_isotropic_in_the_plane():
    a = crb_centre(SMALL, step_voxels=0.05)
    b = crb_centre(SMALL, step_voxels=0.2)
    np.testing.assert_allclose(a, b, rtol=2e-3)
    assert a[1] == pytest.approx(a[2], rel=1e-4)           # dy = dx, no lateral modulation
    assert a[0] > a[1]                                      # coarser and more blurred along z
    F = fisher_information(SMALL)
    assert F.shape == (6, 6) and np.all(np.linalg.eigvalsh(F) > 0)
    # nuisance parameters can only raise the bound
    assert np.all(crb_centre(SMALL, nuisance=False) <= crb_centre(SMALL) * (1 + 1e-9))


def test_noiseless_images_have_no_bound_and_sections_are_refused():
    assert np.all(crb_centre(SMALL.replace(noise=False)) == 0)
    with pytest.raises(ParameterError, match="stacks"):
        crb_centre(RenderParams.preset("section"))


def test_saturated_voxels_carry_no_information():
    """Saturating ever more of the bright side of the edges raises the bound, monotonically."""
    levels = [None, 0.8, 0.5, 0.3]
    b = [crb_centre(SMALL.replace(saturation_adu=None if f is None else
                                  SMALL.offset_adu + SMALL.gain * SMALL.photons * f)) for f in levels]
    assert np.all(np.diff(np.array(b), axis=0) > 0)
    assert np.all(b[-1] > 1.5 * b[0])


def test_the_tracker_fit_does_not_beat_the_bound():
    """refine_stack on many noise draws of one rendered bead: variance >= the CRB^2 within sampling error.

    Also no more than 1.6 times the bound's variance (the tracker is nearly efficient on an isolated bead),
    so a bound that came out too small would fail here as well.
    """
    from tapjump.tracking.refine import refine_stack

    crb = crb_centre(SMALL)
    p, win, c, R, _ = _scene(SMALL, None, None, None, SMALL.quadrature)
    p = SMALL.replace(container_diameter_um=None)
    vox = np.asarray(SMALL.voxel_um)
    origin = np.array([win.z_um[0], win.y_um[0], win.x_um[0]]) + 0.5 * vox
    g = SMALL.gain
    noise = (g * g * (SMALL.read_noise_e ** 2 + SMALL.photons * SMALL.background) + 1 / 12, g)   # ADU^2
    rng = np.random.default_rng(7)
    n = 120
    errs = np.empty((n, 3))
    for s in range(n):
        img = render_image(c[None], np.array([R]), p.replace(seed=s), win)
        geometry = Geometry(SMALL.voxel_um, tuple(origin), psf_sigma_um=(SMALL.psf_sigma_z_um, SMALL.psf_sigma_xy_um))
        res = refine_stack(img, (c + rng.normal(0, 3, 3))[None], np.array([0.98 * R]), geometry, n_sweeps=1, n_iter=10,
                           noise=noise)
        errs[s] = res.centres[0] - c
    ratio = errs.var(axis=0, ddof=1) / crb ** 2
    tol = 3 * np.sqrt(2 / (n - 1))                        # 3 sd of a sample variance ratio
    assert np.all(ratio > 0.8 - tol), ratio
    print("var / CRB^2 (z, y, x):", ratio, "CRB um:", crb)
    assert ratio.mean() > 0.8 and ratio.mean() < 1.6, ratio


def test_the_renderers_noise_is_the_variance_the_bound_assumes():
    """Fluid only: the ADU variance is gain^2 (lambda + read_noise^2) + 1/12 (rounding), lambda = photons (1 + B)."""
    p, win, _, _, _ = _scene(SMALL, None, None, None, SMALL.quadrature)
    img = render_image(np.zeros((0, 3)), np.zeros(0), SMALL.replace(container_diameter_um=None), win).astype(float)
    lam = SMALL.photons * (1.0 + SMALL.background)
    want = SMALL.gain ** 2 * (lam + SMALL.read_noise_e ** 2) + 1.0 / 12.0
    assert img.size > 20000
    assert img.mean() == pytest.approx(SMALL.offset_adu + SMALL.gain * lam, rel=2e-3)
    assert img.var() == pytest.approx(want, rel=0.04)      # 4 % ~ 4 sd of a sample variance of 20k voxels


def test_the_bound_equals_a_brute_force_fisher_sum():
    """The centre bound of an isolated bead (no nuisance) from a Fisher sum written out here."""
    p, win, c, R, _ = _scene(SMALL, None, None, None, 6)
    vox = np.asarray(SMALL.voxel_um, float)

    def electrons(centre):
        return (render_image(centre[None], np.array([R]), p, win, check=False).astype(float) - p.offset_adu) / p.gain

    lam = electrons(c)
    J = []
    for axis in range(3):
        h = np.zeros(3)
        h[axis] = 0.1 * vox[axis]
        J.append(((electrons(c + h) - electrons(c - h)) / (2 * h[axis])).ravel())
    J = np.array(J)
    var = lam.ravel() + SMALL.read_noise_e ** 2 + 1.0 / (12.0 * SMALL.gain ** 2)   # shot + read + rounding
    F = (J / var) @ J.T
    brute = np.sqrt(np.diag(np.linalg.inv(F)))
    np.testing.assert_allclose(crb_centre(SMALL, nuisance=False), brute, rtol=1e-6)
    # without the read noise the bound would come out smaller by more than 10 %: the sum above would see it
    pure = np.sqrt(np.diag(np.linalg.inv((J / lam.ravel()) @ J.T)))
    assert np.all(pure < 0.9 * brute)
