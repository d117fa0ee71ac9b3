"""The Cramer-Rao bound against a Fisher sum written out here, with the nuisance parameters and every detector term.

Pinned: the 6 x 6 information (centre, radius, contrast, offset) and the centre bound from its Schur
complement; the noise variance (shot + read + the rounding term only for integer outputs); saturated
and clipped voxels dropped; the noiseless model the derivatives come from (no noise, no saturation, no
container, at least 6 quadrature nodes, or the preset's if more); neighbours held fixed; the step;
radius_um; the refusals; the zero and infinite answers.

The reference renders the window crb_centre documents: centred on the bead, reaching R + 5 blur sigmas
+ 2 voxels beyond its centre on each side (blur: the PSF sigma and the voxel's own width sqrt(d^2/12)),
rounded up to whole voxels.  The contrast and offset information grows with the window (every fluid voxel
tells the offset); the centre block does not.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tapjump.errors import ParameterError
from tapjump.simulation.render import RenderParams, Window, render_image
from tapjump.validation.crb import crb_centre, fisher_information

SMALL = RenderParams.preset("realistic", diameter_um=240.0, attenuation_length_um=None, lateral_amplitude=0.0,
                            photons=50.0)
CENTRE = np.array([400.0, 250.0, 260.0])      # z, y, x um


def _counts(params, R):
    """Voxels of the window along z, y, x: 2 (R + 5 blur + 2 voxels), rounded up."""
    out = []
    for sigma, d in zip((params.psf_sigma_z_um, params.psf_sigma_xy_um, params.psf_sigma_xy_um), params.voxel_um):
        blur = math.sqrt(sigma ** 2 + d ** 2 / 12.0)
        out.append(math.ceil(2.0 * (R + 5.0 * blur + 2.0 * d) / d))
    return out


def _reference(params, centre=CENTRE, R=None, counts=None, neighbours=(), nuisance=True, step=0.1,
               quadrature=6, keep_clipped=False):
    """Fisher information of (cz, cy, cx, R, log contrast, offset) for one bead; returns (F, centre bound)."""
    vox = np.asarray(params.voxel_um, float)
    R = params.radius_um if R is None else R
    model = params.replace(noise=False, dtype="float32", saturation_adu=None, container_diameter_um=None,
                           quadrature=quadrature)
    nb = np.asarray(neighbours, float).reshape(-1, 3)
    n = np.asarray(_counts(params, R) if counts is None else counts)
    lo = centre - 0.5 * n * vox
    win = Window((lo[2], lo[2] + n[2] * vox[2]), (lo[1], lo[1] + n[1] * vox[1]), (lo[0], lo[0] + n[0] * vox[0]))

    def electrons(c, r):
        img = render_image(np.vstack([c[None], nb]), np.r_[r, np.full(len(nb), R)], model, win, check=False)
        return (img.astype(float) - params.offset_adu) / params.gain

    lam = electrons(centre, R)
    cols = []
    for k in range(3):
        h = np.zeros(3)
        h[k] = step * vox[k]
        cols.append((electrons(centre + h, R) - electrons(centre - h, R)) / (2 * h[k]))
    if nuisance:
        hr = step * vox[2]
        cols.append((electrons(centre, R + hr) - electrons(centre, R - hr)) / (2 * hr))
        cols.append(lam - params.photons * params.background)            # d lambda / d log(contrast)
        cols.append(np.ones_like(lam))                                   # d lambda / d offset (electrons)
    J = np.stack([c.ravel() for c in cols], axis=1)
    var = lam.ravel() + params.read_noise_e ** 2
    if params.dtype != "float32":
        var = var + 1.0 / (12.0 * params.gain ** 2)                      # rounding to ADU, in electrons^2
    adu = params.offset_adu + params.gain * lam.ravel()
    keep = (adu < params.vmax) & ((adu > 0) | keep_clipped) & (var > 0)
    F = np.zeros((J.shape[1], J.shape[1]))
    for j, v in zip(J[keep], var[keep]):                                 # the sum over voxels, written out
        F += np.outer(j, j) / v
    A = F[:3, :3]
    if nuisance:                                                         # centre block of the inverse: Schur
        A = A - F[:3, 3:] @ np.linalg.solve(F[3:, 3:], F[3:, :3])
    return F, np.sqrt(np.diag(np.linalg.inv(A)))


def test_the_full_information_and_bound_with_nuisance_parameters():
    F_ref, crb_ref = _reference(SMALL)
    F = fisher_information(SMALL, centre_um=CENTRE)
    np.testing.assert_allclose(F, F_ref, rtol=1e-9, atol=1e-12 * np.abs(F_ref).max())
    np.testing.assert_allclose(crb_centre(SMALL, centre_um=CENTRE), crb_ref, rtol=1e-8)
    _, crb_fixed = _reference(SMALL, nuisance=False)
    np.testing.assert_allclose(crb_centre(SMALL, centre_um=CENTRE, nuisance=False), crb_fixed, rtol=1e-8)
    assert fisher_information(SMALL, centre_um=CENTRE, nuisance=False).shape == (3, 3)


def test_anisotropic_voxels_and_another_step():
    """dz, dy, dx all different (the radius step is 0.05 of dx): each axis has its own step."""
    p = SMALL.replace(voxel_um=(24.0, 14.0, 10.0))
    F_ref, want = _reference(p, step=0.05)
    np.testing.assert_allclose(crb_centre(p, centre_um=CENTRE, step_voxels=0.05), want, rtol=1e-8)
    # the whole information, offset included (it counts the window's voxels: each axis has its own extent)
    F = fisher_information(p, centre_um=CENTRE, step_voxels=0.05)
    np.testing.assert_allclose(F, F_ref, rtol=1e-9, atol=1e-12 * np.abs(F_ref).max())
    _, at_default_step = _reference(p)
    assert np.abs(at_default_step / want - 1).max() > 1e-6


def test_float32_output_has_no_rounding_term_and_read_noise_counts():
    """float32 images are not rounded: var = lambda + read noise^2.  The rounding term would matter here (gain 0.2
    ADU per electron: 1/(12 gain^2) = 2 electrons^2)."""
    p = SMALL.replace(dtype="float32", gain=0.2)
    _, want = _reference(p)
    np.testing.assert_allclose(crb_centre(p, centre_um=CENTRE), want, rtol=1e-8)
    _, rounded = _reference(p.replace(dtype="uint16"))
    np.testing.assert_allclose(crb_centre(p.replace(dtype="uint16"), centre_um=CENTRE), rounded, rtol=1e-8)
    assert np.all(rounded > 1.005 * want)


def test_saturated_voxels_are_dropped_and_the_model_is_not_clipped():
    """Saturation at 70 % of the fluid level: the brighter voxels say nothing; the others keep their unclipped
    derivatives (the model is rendered without saturation)."""
    p = SMALL.replace(saturation_adu=SMALL.offset_adu + SMALL.gain * SMALL.photons * 0.7)
    _, want = _reference(p)
    np.testing.assert_allclose(crb_centre(p, centre_um=CENTRE), want, rtol=1e-8)
    _, free = _reference(SMALL)
    assert np.all(want > 1.05 * free)


def test_saturation_at_exactly_the_fluid_level():
    """The fluid far from the bead is exactly 201 ADU (100 + 2 x 50 x 1.01): saturated at 201, those voxels are
    dropped (adu < saturation), the darker ones near the bead kept."""
    p = SMALL.replace(saturation_adu=201.0)
    F_ref, want = _reference(p)
    F = fisher_information(p, centre_um=CENTRE)
    np.testing.assert_allclose(F, F_ref, rtol=1e-9, atol=1e-12 * np.abs(F_ref).max())
    np.testing.assert_allclose(crb_centre(p, centre_um=CENTRE), want, rtol=1e-9)
    F_all, _ = _reference(SMALL)
    assert F_ref[5, 5] < 0.9 * F_all[5, 5]           # the fluid voxels were at exactly the saturation level


def test_everything_saturated_gives_an_infinite_bound():
    p = SMALL.replace(saturation_adu=SMALL.offset_adu)
    assert np.all(fisher_information(p) == 0)
    b = crb_centre(p)
    assert b.shape == (3,) and np.all(np.isinf(b))


def test_clipped_voxels_are_dropped():
    """No background and no offset: the inside of a large dark bead is exactly 0 ADU (clipped at zero).  With the
    PSF cut at 1 sigma, such voxels next to the edge have a derivative in the shifted images; dropped all the same."""
    p = SMALL.replace(diameter_um=480.0, background=0.0, offset_adu=0.0, read_noise_e=3.0, psf_truncate=1.0)
    _, want = _reference(p, nuisance=False)
    np.testing.assert_allclose(crb_centre(p, centre_um=CENTRE, nuisance=False), want, rtol=1e-11)
    _, kept = _reference(p, nuisance=False, keep_clipped=True)     # kept, they would lower the bound
    assert kept[0] < want[0] * (1 - 1e-9)


def test_voxels_without_variance_are_dropped():
    """No background, no read noise, float32: the inside of a dark bead has zero variance (and, offset 10 ADU,
    is not clipped); it says nothing.  The dim edge voxels, variance below 1 electron^2, do count."""
    p = SMALL.replace(diameter_um=480.0, background=0.0, offset_adu=10.0, read_noise_e=0.0, dtype="float32",
                      psf_truncate=1.0)
    F_ref, want = _reference(p)
    F = fisher_information(p, centre_um=CENTRE)
    np.testing.assert_allclose(F, F_ref, rtol=1e-9, atol=1e-12 * np.abs(F_ref).max())
    np.testing.assert_allclose(crb_centre(p, centre_um=CENTRE), want, rtol=1e-9)


def test_the_model_has_no_container():
    """A 300 um container around a 240 um bead would shade the fluid next to it; the bound is of the bead alone."""
    p = SMALL.replace(container_diameter_um=300.0)
    _, want = _reference(SMALL)
    np.testing.assert_allclose(crb_centre(p, centre_um=CENTRE), want, rtol=1e-8)
    # and the container would have made a difference
    model = p.replace(noise=False, dtype="float32")
    win = Window((0.0, 480.0), (0.0, 480.0), (160.0, 640.0))
    a = render_image(np.array([[400.0, 240.0, 240.0]]), np.array([120.0]), model, win, check=False)
    b = render_image(np.array([[400.0, 240.0, 240.0]]), np.array([120.0]), model.replace(container_diameter_um=None),
                     win, check=False)
    assert np.abs(a - b).max() > 1.0


def test_quadrature_is_at_least_six_or_the_presets():
    p2 = SMALL.replace(quadrature=2)
    _, q2 = _reference(SMALL, quadrature=2)
    _, q6 = _reference(SMALL, quadrature=6)
    assert np.abs(q2 / q6 - 1).max() > 1e-6                    # the node count shows at this tolerance
    np.testing.assert_allclose(crb_centre(p2, centre_um=CENTRE), q6, rtol=1e-10)
    np.testing.assert_allclose(crb_centre(p2, centre_um=CENTRE, quadrature=2), q2, rtol=1e-10)
    _, q10 = _reference(SMALL, quadrature=10)
    np.testing.assert_allclose(crb_centre(SMALL.replace(quadrature=10), centre_um=CENTRE), q10, rtol=1e-10)
    np.testing.assert_allclose(crb_centre(p2, centre_um=CENTRE, quadrature=10), q10, rtol=1e-10)


def test_noise_in_the_params_does_not_reach_the_model():
    """The derivatives come from the noiseless image: a noisy render would give a different (random) answer."""
    _, want = _reference(SMALL)
    for seed in (1, 2):
        np.testing.assert_allclose(crb_centre(SMALL.replace(seed=seed), centre_um=CENTRE), want, rtol=1e-8)


def test_neighbours_are_held_fixed_in_the_scene():
    """A bead touching along +x and one overlapping by 10 um along -y (more than the renderer's overlap
    tolerance: fitted neighbours may overlap a little).  Their shading breaks the symmetry, so the radius,
    contrast and offset are no longer independent of the centre and cost something on x (for an isolated
    bead on a voxel centre they cost nothing)."""
    nb = [list(CENTRE + np.array([0.0, 0.0, 240.0])), list(CENTRE + np.array([0.0, -230.0, 0.0]))]
    F_ref, want = _reference(SMALL, neighbours=nb)
    F = fisher_information(SMALL, centre_um=CENTRE, neighbours_um=nb)
    np.testing.assert_allclose(F, F_ref, rtol=1e-9, atol=1e-12 * np.abs(F_ref).max())
    got = crb_centre(SMALL, centre_um=CENTRE, neighbours_um=nb)
    np.testing.assert_allclose(got, want, rtol=1e-10)
    _, fixed = _reference(SMALL, neighbours=nb, nuisance=False)
    np.testing.assert_allclose(crb_centre(SMALL, centre_um=CENTRE, neighbours_um=nb, nuisance=False), fixed, rtol=1e-10)
    assert want[2] > fixed[2] * (1 + 1e-4)
    _, alone = _reference(SMALL)
    assert np.all(np.abs(got / alone - 1) > 1e-3)                  # the neighbours do change the answer
    # one neighbour given as a flat triple
    _, one = _reference(SMALL, neighbours=nb[:1])
    np.testing.assert_allclose(crb_centre(SMALL, centre_um=CENTRE, neighbours_um=nb[0]), one, rtol=1e-10)


def test_radius_um_is_the_bead_of_that_size():
    a = crb_centre(SMALL, centre_um=CENTRE, radius_um=150.0)
    b = crb_centre(SMALL.replace(diameter_um=300.0), centre_um=CENTRE)
    np.testing.assert_allclose(a, b, rtol=1e-12)
    assert np.all(a != crb_centre(SMALL, centre_um=CENTRE))
    # a bead of 1 um is still a bead, not refused (its bound is poor: inf where the model does not resolve it)
    tiny = crb_centre(SMALL, centre_um=CENTRE, radius_um=1.0)
    assert tiny.shape == (3,) and np.all(tiny > 10 * a)
    for bad in (0.0, -5.0, math.nan, math.inf):
        with pytest.raises(ParameterError, match="radius"):
            crb_centre(SMALL, radius_um=bad)


def test_noiseless_information_is_zero():
    p = SMALL.replace(noise=False)
    F = fisher_information(p)
    assert F.shape == (6, 6) and np.all(F == 0)
    F = fisher_information(p, nuisance=False)
    assert F.shape == (3, 3) and np.all(F == 0)
    b = crb_centre(p)
    assert b.shape == (3,) and np.all(b == 0)


def test_the_default_centre_is_one_pad_above_the_floor():
    """Default: the window sits on the floor (its lowest voxel within one voxel of floor_z_um) with the bead and
    its blur clear of it; the bound there is that of the same bead placed explicitly."""
    from tapjump.validation.crb import _scene

    for floor in (0.0, 1000.0):
        p = SMALL.replace(floor_z_um=floor)
        _, win, c, R, nb = _scene(p, None, None, None, 6)
        assert abs(win.z_um[0] - floor) < p.voxel_um[0] and len(nb) == 0 and R == 120.0
        assert c[0] - R - floor > 4 * p.psf_sigma_z_um
        assert win.z_um[0] < c[0] < win.z_um[1] and win.y_um[0] < c[1] < win.y_um[1]
        assert win.x_um[0] < c[2] < win.x_um[1]
        np.testing.assert_allclose(crb_centre(p), crb_centre(p, centre_um=c), rtol=1e-12)


def test_the_window_at_a_rounding_edge():
    """R = 127.22 um: 2 (R + 5 blur + 2 dz) / dz = 25.01, so 26 voxels along z (and the bead between two voxel
    centres; 36 along y and x).  A window a hair narrower would have 25, the bead on a voxel centre, another bound."""
    R = 127.22
    assert _counts(SMALL, R) == [26, 36, 36]
    F_ref, want = _reference(SMALL, R=R)
    F = fisher_information(SMALL, centre_um=CENTRE, radius_um=R)
    np.testing.assert_allclose(F, F_ref, rtol=1e-9, atol=1e-12 * np.abs(F_ref).max())
    np.testing.assert_allclose(crb_centre(SMALL, centre_um=CENTRE, radius_um=R), want, rtol=1e-9)
    _, narrower = _reference(SMALL, R=R, counts=(25, 36, 36))
    assert abs(narrower[0] / want[0] - 1) > 1e-4


def test_the_centre_may_be_any_array_of_three():
    """A 1 x 3 row (as sliced from a table) or a list: the same bead."""
    want = crb_centre(SMALL, centre_um=CENTRE)
    np.testing.assert_allclose(crb_centre(SMALL, centre_um=CENTRE[None, :]), want, rtol=1e-12)
    np.testing.assert_allclose(crb_centre(SMALL, centre_um=[400, 250, 260]), want, rtol=1e-12)


def test_sections_are_refused():
    with pytest.raises(ParameterError, match="stacks"):
        fisher_information(SMALL.replace(section_z_um=300.0))
