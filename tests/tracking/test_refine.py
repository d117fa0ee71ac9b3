"""3D least-squares refinement on the blurred-sphere model: exact recovery, calibrated errors."""

from __future__ import annotations

import numpy as np
import pytest

from tapjump.tracking._kernels import ball_profile
from tapjump.tracking.refine import model_image, refine_stack
from tapjump.tracking.geometry import Container, Geometry

VOX = (24.0, 12.0, 12.0)
PSF = (24.0, 12.0)
R = 300.0


def _cluster(rng, jitter=3.0):
    """Four touching beads in a row plus one on top: every bead has a neighbour in its fit region."""
    c = np.array([[500, 500, 500], [500, 500, 1100.2], [500, 1019.8, 800.1], [500, 1019.6, 1400.4],
                  [1090, 760, 800.0]], float)
    return c + rng.normal(0, jitter, c.shape)


def _image(c, radii, shape, origin, a=100.0, b=200.0, noise=0.0, rng=None):
    P = model_image(shape, c, radii, Geometry(VOX, origin, psf_sigma_um=PSF))
    f = np.clip(1 - P, 0, 1)
    img = a + b * f
    if noise:
        img = img + rng.normal(0, 1, img.shape) * np.sqrt(4.0 + noise * f)
    return img


@pytest.mark.parametrize("R_,s", [(300.0, 12.0), (300.0, 0.5), (10.0, 2.0)])
def test_ball_profile_is_the_blurred_ball(R_, s):
    """m(r) against a direct numerical 3D convolution of a ball with a Gaussian (radial integral)."""
    from scipy.integrate import quad

    for r in np.linspace(max(0.5, R_ - 4 * s), R_ + 4 * s, 7):
        # P(|X - c| < R) for X ~ N(0, s^2 I3) centred at distance r: non-central chi distribution
        def dens(rho):
            return rho / (r * s * np.sqrt(2 * np.pi)) * (np.exp(-(rho - r) ** 2 / (2 * s * s)) - np.exp(-(rho + r) ** 2 / (2 * s * s)))

        want = quad(dens, 0, R_, limit=200)[0]
        m, dm = ball_profile(r, R_, s)
        assert m == pytest.approx(want, abs=1e-9)
        h = 1e-4 * s
        num = (ball_profile(r + h, R_, s)[0] - ball_profile(r - h, R_, s)[0]) / (2 * h)
        assert dm == pytest.approx(num, rel=1e-5, abs=1e-9)


def test_noiseless_model_image_is_recovered_exactly():
    rng = np.random.default_rng(0)
    c = _cluster(rng)
    radii = np.array([300.0, 298.0, 301.0, 299.5, 300.5])
    shape, origin = (70, 130, 170), (0.0, 0.0, 0.0)
    img = _image(c, radii, shape, origin)
    seed = c + rng.normal(0, 20, c.shape)
    res = refine_stack(img, seed, np.full(5, 290.0), Geometry(VOX, origin, psf_sigma_um=PSF), n_sweeps=4)
    np.testing.assert_allclose(res.centres, c, atol=2e-3)  # micrometres
    np.testing.assert_allclose(res.radii, radii, atol=2e-3)
    np.testing.assert_allclose(res.levels[:, 0], 100.0, atol=1e-3)
    np.testing.assert_allclose(res.levels[:, 1], 200.0, atol=1e-3)


def test_the_fit_kernel_meets_two_pixel_types_and_one_index_type():
    """uint8 stacks are fitted as the same counts in uint16, float64 ones in float32, so a first run compiles the
    bead fit (the slowest kernel to compile) for at most two pixel types, each with one signature of its
    per-bead helper (a signed bead index, whatever the parallel loop lowers its index to)."""
    from tapjump.tracking import _kernels as K

    rng = np.random.default_rng(3)
    c = _cluster(rng)[:2]
    shape, origin = (40, 70, 130), (0.0, 0.0, 0.0)
    geo = Geometry(VOX, origin, psf_sigma_um=PSF)
    counts = np.round(_image(c, np.full(2, R), shape, origin, a=20.0, b=200.0, noise=1.0, rng=rng))
    seed = c + 15.0
    fits = {dt: refine_stack(counts.astype(dt), seed, np.full(2, 290.0), geo, n_sweeps=2)
            for dt in (np.uint8, np.uint16, np.float32, np.float64, np.int32)}
    np.testing.assert_array_equal(fits[np.uint8].centres, fits[np.uint16].centres)
    np.testing.assert_array_equal(fits[np.float64].centres, fits[np.float32].centres)
    np.testing.assert_allclose(fits[np.uint16].centres, fits[np.float32].centres, atol=1e-6)
    np.testing.assert_allclose(fits[np.uint16].centres, c, atol=5.0)
    assert {str(sig[0].dtype) for sig in K.fit_beads.signatures} <= {"uint16", "float32"}
    # the helper's signatures are listed where this process compiled it (a fresh clone: CI), not where the
    # kernels came from numba's cache
    assert {str(sig[4]) for sig in K._fit_one.signatures} <= {"int64"}


def test_noisy_fits_are_unbiased_and_their_sigmas_calibrated():
    """Over repeated noise draws, error / sigma has unit spread and no bias (heteroscedastic noise)."""
    rng = np.random.default_rng(1)
    c = _cluster(rng)
    radii = np.full(5, R)
    shape, origin = (70, 130, 170), (0.0, 0.0, 0.0)
    errs, sigs = [], []
    for _ in range(6):
        img = _image(c, radii, shape, origin, noise=400.0, rng=rng)
        res = refine_stack(img, c + rng.normal(0, 10, c.shape), np.full(5, 295.0),
                           Geometry(VOX, origin, psf_sigma_um=PSF),
                           n_sweeps=3)
        errs.append(res.centres - c)
        sigs.append(res.sigma[:, :3])
    z = np.concatenate(errs) / np.concatenate(sigs)
    assert np.all(np.concatenate(sigs) < 0.2)            # micrometres: ~0.0003 D at this SNR
    assert 0.7 < z.std() < 1.35                            # calibrated
    assert abs(z.mean()) < 3 * z.std() / np.sqrt(z.size)   # unbiased


def test_beads_touching_the_container_wall_are_not_pulled_by_it():
    from tapjump.tracking.refine import wall_darkness

    shape, origin = (40, 110, 110), (0.0, 0.0, 0.0)
    wall = ((660.0, 2100.0), 3000.0)        # axis to the right: the wall crosses the field at x = 600 um
    c = np.array([[480.0, 660.0, 905.0]])   # inside, its surface 5 um from the wall
    P = model_image(shape, c, [R], Geometry(VOX, origin, psf_sigma_um=PSF, container=Container(*wall)))
    assert P[:, 55, 0].min() > 0.99         # beyond the wall: glass, dark
    img = 100 + 200 * np.clip(1 - P, 0, 1)
    kw = dict(n_sweeps=2, noise=(4.0, 2.0))
    geo = Geometry(VOX, origin, psf_sigma_um=PSF)
    good = refine_stack(img, c + 5, [295.0], geo.replace(container=Container(*wall)), **kw)
    bad = refine_stack(img, c + 5, [295.0], geo, **kw)
    assert np.abs(good.centres - c).max() < 0.01
    assert np.abs(bad.centres - c).max() > 0.5   # the unmodelled glass biases the centre
    assert wall_darkness((3, 3), (0, 0), (1, 1), ((0.0, 0.0), 100.0), 1.0).max() < 1e-6


@pytest.mark.parametrize("nz", [20, 60])  # whole stack, and sampled slabs (nz > 7 * max_slabs)
def test_image_noise_recovers_a_known_signal_dependent_noise(nz):
    from tapjump.tracking.refine import image_noise

    rng = np.random.default_rng(5)
    c = _cluster(rng)
    c[:, 0] = np.clip(c[:, 0], 300, nz * VOX[0] - 300)
    P = model_image((nz, 130, 170), c, np.full(len(c), R), Geometry(VOX, psf_sigma_um=PSF))
    f = np.clip(1 - P, 0, 1)
    v0, v1 = 9.0, 2.0
    img = 100.0 + 400.0 * f
    img = img + rng.normal(0, 1, img.shape) * np.sqrt(v0 + v1 * (img - 100.0))
    e0, e1 = image_noise(img, 100.0)
    assert e1 == pytest.approx(v1, rel=0.05)
    assert e0 == pytest.approx(v0, rel=0.25)   # read noise is the small part next to 400 x 2 at the fluid level


def test_adaptive_sweeps_continue_until_the_beads_settle():
    """One Gauss-Newton step per sweep: the adaptive sweeps go on until the centre stops moving (a single bead
    included)."""
    c = np.array([[500.0, 650.0, 800.0]])
    shape, origin = (44, 110, 140), (0.0, 0.0, 0.0)
    img = _image(c, [R], shape, origin)
    geo = Geometry(VOX, origin, psf_sigma_um=PSF)
    kw = dict(n_iter=1, noise=(4.0, 2.0), tol=0.0)
    short = refine_stack(img, c + 15.0, [R], geo, n_sweeps=1, **kw)
    res = refine_stack(img, c + 15.0, [R], geo, n_sweeps=1, max_sweeps=8, settle_sigma=0.2, **kw)
    assert np.abs(short.centres - c).max() > 0.05          # one step is not enough from 15 um off
    assert res.sweeps > 2 and np.abs(res.centres - c).max() < 0.01


def test_two_fits_on_one_bead_keep_one():
    from tapjump.tracking.locate import _not_duplicate
    from tapjump.tracking.refine import RefineResult

    c = np.array([[500.0, 500.0, 500.0], [505.0, 498.0, 503.0], [500.0, 1100.0, 500.0]])
    res = RefineResult(c, np.full(3, R), np.full((3, 4), 0.1), np.zeros((3, 5)), np.array([1.2, 1.0, 1.0]),
                       np.full(3, 1000))
    keep = np.ones(3, bool)
    np.testing.assert_array_equal(_not_duplicate(res, keep, R), [False, True, True])        # smaller residual stays
    np.testing.assert_array_equal(_not_duplicate(res, keep, R, prefer=np.array([True, False, True])),
                                  [True, False, True])                                     # the tracked bead stays


def test_colour_classes_are_independent_and_cover_the_active_beads():
    from tapjump.tracking.refine import colour_classes, neighbour_lists

    c = _cluster(np.random.default_rng(0))
    ptr, idx = neighbour_lists(c, np.full(len(c), R), 60.0)
    active = np.array([True, True, True, False, True])
    classes = colour_classes(ptr, idx, active)
    np.testing.assert_array_equal(np.sum(classes, axis=0), active.astype(int))   # every active bead once
    for cls in classes:
        for k in np.flatnonzero(cls):
            assert not cls[idx[ptr[k]:ptr[k + 1]]].any()                         # no neighbour shares its colour
    # the kernel is the greedy colouring in index order: the same classes as its plain-Python statement
    rng = np.random.default_rng(5)
    cc = rng.uniform(0, 6000, (400, 3))
    ptr, idx = neighbour_lists(cc, np.full(400, R), 300.0)
    act = rng.random(400) < 0.8
    want = np.full(400, -1)
    for k in np.flatnonzero(act):
        used = {int(v) for v in want[idx[ptr[k]:ptr[k + 1]]] if v >= 0}
        want[k] = min(set(range(len(used) + 1)) - used)
    got = colour_classes(ptr, idx, act)
    assert len(got) == want.max() + 1 >= 3
    for c, cls in enumerate(got):
        np.testing.assert_array_equal(cls, want == c)


def test_colour_and_jacobi_sweeps_reach_the_same_centres():
    """Touching beads started 6 um off: sweeping colour by colour and sweeping all at once (Jacobi) converge
    to the same fixed point (0.16 um from the truth here: the image clips where two blurred beads overlap
    to more than full darkness, the fitted model adds them)."""
    rng = np.random.default_rng(4)
    c = _cluster(rng)
    shape, origin = (70, 130, 170), (-200.0, 0.0, 0.0)
    img = _image(c, np.full(len(c), R), shape, origin)
    start = c + rng.normal(0, 6.0, c.shape)
    geo = Geometry(VOX, origin, psf_sigma_um=PSF)
    kw = dict(noise=(4.0, 2.0), n_sweeps=16)
    gs = refine_stack(img, start, np.full(len(c), R), geo, **kw)
    jac = refine_stack(img, start, np.full(len(c), R), geo, gauss_seidel=False, **kw)
    assert np.abs(gs.centres - c).max() < 0.3 and np.abs(start - c).max() > 6.0
    np.testing.assert_allclose(gs.centres, jac.centres, atol=2e-3)
    np.testing.assert_allclose(gs.radii, jac.radii, atol=2e-3)


def test_fit_grid_is_block_means_with_their_grid_and_noise():
    from tapjump.tracking.refine import fit_grid

    img = np.arange(5 * 9 * 8, dtype=np.float64).reshape(5, 9, 8)
    g = fit_grid(img, Geometry(VOX, (10.0, 20.0, 30.0)), noise=(8.0, 4.0), factors=(2, 4, 4))
    # whole blocks only: 4 of 5 slices, 8 of 9 rows, 8 columns
    want = img[:4, :8, :8].reshape(2, 2, 2, 4, 2, 4).mean(axis=(1, 3, 5))
    np.testing.assert_allclose(g.image, want, rtol=1e-6)
    # element (0, 0, 0) is centred between voxels 0 and 1 (z) and 1 and 2 (y, x)
    assert g.geometry.origin_um == (10.0 + 12.0, 20.0 + 18.0, 30.0 + 18.0)
    assert g.geometry.voxel_um == (48.0, 48.0, 48.0)
    assert g.noise == (0.25, 0.125)          # the variance of a mean of 32 voxels
    same = fit_grid(img, Geometry(VOX, (0, 0, 0)), noise=(8.0, 4.0))
    assert same.image is img and same.noise == (8.0, 4.0)


def test_auto_fit_bin_keeps_blocks_below_a_sixth_of_the_radius_and_two_psf_widths():
    from tapjump.errors import ParameterError
    from tapjump.tracking.config import TrackConfig, auto_fit_bin, preset_changes, resolve_fit_bin

    assert auto_fit_bin(300.0, (24.0, 12.0, 12.0)) == (2, 4, 4)
    assert auto_fit_bin(300.0, (48.0, 24.0, 24.0)) == (1, 2, 2)
    assert auto_fit_bin(300.0, (60.0, 60.0, 60.0)) == (1, 1, 1)
    # with the PSF (sigma_z, sigma_xy): at most two widths per axis
    assert auto_fit_bin(300.0, (24.0, 12.0, 12.0), psf_sigma_um=(24.0, 12.0)) == (2, 2, 2)
    assert auto_fit_bin(300.0, (24.0, 12.0, 12.0), psf_sigma_um=(10.0, 30.0)) == (1, 4, 4)
    assert auto_fit_bin(300.0, (24.0, 12.0, 12.0), psf_sigma_um=(0.0, 0.0)) == (2, 4, 4)   # unknown: R only
    assert resolve_fit_bin("auto", 300.0, (24.0, 12.0, 12.0), (24.0, 12.0)) == (2, 2, 2)
    assert resolve_fit_bin([1, 2, 3], 300.0, (24.0, 12.0, 12.0), (24.0, 12.0)) == (1, 2, 3)
    # the presets keep "auto" for the tracker to resolve; a config round-trips it
    assert preset_changes(fast=True)["fit_bin"] == "coarse" and preset_changes(fit_bin=[2, 2, 2]) == {"fit_bin": (2, 2, 2)}
    assert resolve_fit_bin("coarse", 300.0, (24.0, 12.0, 12.0), (24.0, 12.0)) == (2, 4, 4)
    assert TrackConfig().fit_bin == "auto" and preset_changes(fit_bin="auto") == {"fit_bin": "auto"}
    cfg = TrackConfig(fit_bin="auto")
    assert TrackConfig.from_dict(cfg.to_dict()).fit_bin == "auto"
    with pytest.raises(ParameterError, match="'auto'"):
        TrackConfig(fit_bin="big")


def test_fits_on_block_means_beat_striding_and_stay_calibrated():
    """(2, 4, 4) block means keep every photon: errors well below every-4th-row fits, sigmas calibrated."""
    from tapjump.tracking.refine import fit_grid

    rng = np.random.default_rng(3)
    c = _cluster(rng)
    radii = np.full(5, R)
    shape, origin = (70, 132, 172), (0.0, 0.0, 0.0)
    eb, sb, es = [], [], []
    for _ in range(4):
        img = _image(c, radii, shape, origin, noise=400.0, rng=rng)
        start = c + rng.normal(0, 5, c.shape)
        g = fit_grid(img, Geometry(VOX, origin), noise=(4.0, 2.0), factors=(2, 4, 4))
        rb = refine_stack(g.image, start, np.full(5, 295.0), g.geometry.replace(psf_sigma_um=PSF), noise=g.noise,
                          n_sweeps=3)
        rs = refine_stack(img, start, np.full(5, 295.0), Geometry(VOX, origin, psf_sigma_um=PSF), noise=(4.0, 2.0),
                          n_sweeps=3, stride=4)
        eb.append(rb.centres - c)
        sb.append(rb.sigma[:, :3])
        es.append(rs.centres - c)
    eb, sb, es = np.concatenate(eb), np.concatenate(sb), np.concatenate(es)
    rms_b, rms_s = np.sqrt((eb**2).mean()), np.sqrt((es**2).mean())
    assert rms_b < 0.6 * rms_s                 # measured 0.07 against 0.16-0.22 um; ~3x in the realistic bench scene
    # the block integration is only approximated (a Gaussian of the block's variance): a bias of up to ~0.15 um
    # (0.00025 D) where beads touch, which the noise-only sigmas (~0.05 um) do not cover: spreads 1.3-1.5 measured
    z = eb / sb
    assert 0.7 < z.std() < 1.8
    clean = _image(c, radii, shape, origin)
    g = fit_grid(clean, Geometry(VOX, origin), noise=(4.0, 2.0), factors=(2, 4, 4))
    rc = refine_stack(g.image, c + 3.0, np.full(5, 295.0), g.geometry.replace(psf_sigma_um=PSF), noise=g.noise,
                      n_sweeps=4)
    assert np.abs(rc.centres - c).max() < 0.3


def test_unexplained_mask_equals_thresholding_the_rendered_model():
    """The kernel stops at the first bright or explained state of a voxel: the same mask as rendering it all."""
    from tapjump.tracking.locate import _unexplained_mask

    rng = np.random.default_rng(0)
    shape, vox, org = (60, 80, 80), (24.0, 36.0, 36.0), (12.0, 18.0, 18.0)
    c = rng.uniform([0, 0, 0], [1440, 2880, 2880], (60, 3))
    r = rng.uniform(280, 320, 60)
    wall = ((1400.0, 1500.0), 2600.0)
    P = model_image(shape, c, r, Geometry(vox, org, psf_sigma_um=PSF, container=Container(*wall)))
    # the image: the model with noise and unexplained dark specks
    norm = np.clip(1 - P + rng.normal(0, 0.3, shape) - 0.3 * (rng.random(shape) < 0.2), -1, 2).astype(np.float32)
    want = (norm < 0.5) & (P < 0.1)
    geo = Geometry(vox, org, psf_sigma_um=PSF, container=Container(*wall))
    got = _unexplained_mask(norm, c, r, geo)
    assert want.sum() > 1000
    np.testing.assert_array_equal(got, want)
    assert not _unexplained_mask(norm, c, r, geo, dark_max=-2.0).any()
