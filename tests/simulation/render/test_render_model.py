"""PSF, illumination, detector noise and reproducibility of the renderer."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
from render_helpers import random_packing

from tapjump.simulation.render import _kernels as K
from tapjump.simulation.render import RenderParams, Window, gaussian_kernel, psf_sigmas_from_optics, render_image
from tapjump.simulation.render.model import _GUIDE, _LOGFACT, _poisson_tables, _ziggurat

WIN = Window((0.0, 1800.0), (0.0, 1440.0), (0.0, 720.0))


@pytest.fixture(scope="module")
def beads():
    xyz, r = random_packing(4, (1800.0, 1440.0, 720.0), seed=1)
    return xyz[:, ::-1].copy(), r


@pytest.mark.parametrize("sigma", [(12.0, 24.0), (30.0, 5.0), (7.0, 70.0)])
def test_psf_conserves_total_intensity(beads, sigma):
    """Blurring neither gains nor loses light: a scene whose beads and glass stay clear of the borders by more
    than the PSF's support (so no light crosses them) has the same total with and without blur."""
    c, r = beads
    # the same beads, in a window padded by 4 sigma of the widest PSF on every side
    pad = 4 * 70.0
    win = Window((-pad, 1800.0 + pad), (-pad, 1440.0 + pad), (-pad, 720.0 + pad))
    p = RenderParams.preset("ideal", container_diameter_um=None)
    sharp = render_image(c, r, p, win).astype(np.float64)
    blurred = render_image(c, r, p.replace(psf_sigma_xy_um=sigma[0], psf_sigma_z_um=sigma[1]), win)
    assert blurred.astype(np.float64).sum() == pytest.approx(sharp.sum(), rel=1e-4)
    assert not np.allclose(blurred, sharp)


def test_border_voxels_see_beads_outside_the_field():
    """The microscope blurs what lies just outside its field into the border voxels: a bead 10 um beyond the
    window's x edge darkens the first column when there is a PSF (the renderer draws a margin, then crops)."""
    c = np.array([[360.0, 720.0, -310.0]])       # (z, y, x): surface 10 um left of x = 0
    r = np.array([300.0])
    win = Window((0.0, 600.0), (0.0, 1440.0), (0.0, 720.0))
    p = RenderParams.preset("ideal", container_diameter_um=None)
    sharp = render_image(c, r, p, win).astype(np.float64)
    blurred = render_image(c, r, p.replace(psf_sigma_xy_um=12.0, psf_sigma_z_um=24.0), win).astype(np.float64)
    assert sharp[15, 60, 0] == pytest.approx(sharp.max())          # no coverage inside the field
    assert blurred[15, 60, 0] < 0.97 * sharp.max()                  # but its blur reaches the first column
    assert blurred[15, 60, -1] == pytest.approx(sharp.max(), rel=1e-6)


def test_gaussian_kernel_is_normalised_with_right_width():
    k = gaussian_kernel(3.0).astype(np.float64)
    assert len(k) % 2 == 1 and k.sum() == pytest.approx(1.0, abs=1e-6)
    x = np.arange(len(k)) - len(k) // 2
    assert (k * x ** 2).sum() == pytest.approx(9.0, rel=1e-3)  # sampled, not pixel-integrated (coverage is)
    assert gaussian_kernel(0.0).tolist() == [1.0]


def test_psf_from_optics_confocal_narrower_than_widefield():
    sxy_c, sz_c = psf_sigmas_from_optics(0.5, 0.55, pinhole_au=0.2)
    sxy_w, sz_w = psf_sigmas_from_optics(0.5, 0.55, pinhole_au=10)
    assert sxy_w == pytest.approx(0.21 * 0.55 / 0.5)
    assert sxy_c == pytest.approx(sxy_w / math.sqrt(2)) and sz_c < sz_w


def test_attenuation_bleaching_and_lateral_modulation():
    p = RenderParams.preset("ideal", attenuation_length_um=1000.0, bleach_per_image=0.1)
    img = render_image(np.zeros((0, 3)), np.zeros(0), p, WIN, image_index=2)
    z = 12.0 + 24.0 * np.arange(img.shape[0])
    assert img[:, 5, 5] == pytest.approx(0.81 * np.exp(-z / 1000.0), rel=1e-6)
    p = RenderParams.preset("ideal", lateral_amplitude=0.2, lateral_period_um=1440.0, lateral_phase=(0.0, 0.0))
    img = render_image(np.zeros((0, 3)), np.zeros(0), p, WIN)
    y = 6.0 + 12.0 * np.arange(img.shape[1])
    x = 6.0 + 12.0 * np.arange(img.shape[2])
    want = 1 + 0.2 * np.cos(2 * np.pi * y / 1440.0)[:, None] * np.cos(2 * np.pi * x / 1440.0)[None, :]
    assert img[3] == pytest.approx(want.astype(np.float32), rel=1e-5)


@pytest.mark.parametrize("photons, read, gain, offset", [(100.0, 3.0, 2.0, 100.0), (25.0, 2.0, 1.5, 50.0),
                                                        (4.0, 1.0, 3.0, 20.0), (400.0, 0.0, 0.5, 10.0)])
def test_uniform_fluid_mean_and_variance_match_noise_model(photons, read, gain, offset):
    p = RenderParams.preset("realistic", container_diameter_um=None, attenuation_length_um=None,
                            lateral_amplitude=0.0, photons=photons, read_noise_e=read, gain=gain,
                            offset_adu=offset, background=0.05)
    w = Window((0.0, 12.0 * 128), (0.0, 12.0 * 128), (0.0, 24.0 * 16))
    img = render_image(np.zeros((0, 3)), np.zeros(0), p, w, tap=3).astype(np.float64)
    lam = photons * 1.05
    mean = offset + gain * lam
    var = gain ** 2 * (lam + read ** 2) + 1.0 / 12.0  # + rounding to integers
    assert img.mean() == pytest.approx(mean, rel=0.02)
    assert img.var() == pytest.approx(var, rel=0.02)


@pytest.mark.parametrize("tables", [40.0, 300.0, 1.0], ids=["tables16", "tables2", "ptrs"])
@pytest.mark.parametrize("lam", [0.7, 6.0, 30.4, 250.5])
def test_poisson_sampler_pmf_small_and_large_mean(lam, tables):
    from scipy import stats

    M = np.full((1, 200, 1000), lam, np.float32)
    out = np.empty(M.shape, np.float32)
    K.detect(M, out, np.uint64(11), 1.0, 0.0, 1.0, 0.0, 0.0, 1e30, True, True, _LOGFACT,
             *_poisson_tables(tables), _GUIDE, *_ziggurat())
    k = out.ravel().astype(np.int64)
    lo, hi = int(stats.poisson.ppf(0.001, lam)), int(stats.poisson.ppf(0.999, lam))
    obs = np.array([(k <= lo).sum()] + [(k == v).sum() for v in range(lo + 1, hi)] + [(k >= hi).sum()])
    exp = np.array([stats.poisson.cdf(lo, lam)] + [stats.poisson.pmf(v, lam) for v in range(lo + 1, hi)]
                   + [stats.poisson.sf(hi - 1, lam)]) * k.size
    chi2 = ((obs - exp) ** 2 / exp).sum()
    assert stats.chi2.sf(chi2, len(obs) - 1) > 1e-4


def test_read_noise_is_standard_normal():
    from scipy import stats

    M = np.zeros((2, 500, 1000), np.float32)
    out = np.empty(M.shape, np.float32)
    K.detect(M, out, np.uint64(4), 1.0, 0.0, 1.0, 1.0, 100.0, 1e30, True, False, _LOGFACT,
             *_poisson_tables(2), _GUIDE, *_ziggurat())
    g = out.ravel().astype(np.float64) - 100.0
    assert abs(g.mean()) < 5 * 1 / np.sqrt(g.size) and g.var() == pytest.approx(1.0, abs=0.005)
    assert stats.kurtosis(g) == pytest.approx(0.0, abs=0.03)
    assert stats.kstest(g, "norm").pvalue > 1e-4
    assert (np.abs(g) > 3.442619855899).mean() == pytest.approx(2 * stats.norm.sf(3.442619855899), rel=0.1)


def test_same_seed_same_bytes_other_seed_differs(beads):
    c, r = beads
    p = RenderParams.preset("realistic", container_diameter_um=None)
    a = render_image(c, r, p, WIN, tap=7)
    b = render_image(c, r, p, WIN, tap=7)
    assert a.dtype == np.uint16 and a.tobytes() == b.tobytes()
    assert render_image(c, r, p.replace(seed=1), WIN, tap=7).tobytes() != a.tobytes()
    assert render_image(c, r, p, WIN, tap=8).tobytes() != a.tobytes()


def test_same_bytes_whatever_the_thread_count(beads, with_two_threads, tmp_path):
    c, r = beads
    np.save(tmp_path / "c.npy", c)
    np.save(tmp_path / "r.npy", r)
    out = with_two_threads(f"""
import hashlib, numba, numpy as np
from tapjump.simulation.render import RenderParams, Window, render_image
c, r = np.load({str(tmp_path / "c.npy")!r}), np.load({str(tmp_path / "r.npy")!r})
p = RenderParams.preset("lowsnr", container_diameter_um=None)
win = Window{(WIN.x_um, WIN.y_um, WIN.z_um)!r}
digests = []
for threads in (2, 1):
    numba.set_num_threads(threads)
    digests.append(hashlib.sha256(render_image(c, r, p, win, tap=2).tobytes()).hexdigest())
print(numba.config.NUMBA_NUM_THREADS, digests[0] == digests[1], digests[0])
""")
    threads, same, digest = out.split()
    assert (threads, same) == ("2", "True")
    # and this process, whatever its thread count, renders the same bytes
    p = RenderParams.preset("lowsnr", container_diameter_um=None)
    assert hashlib.sha256(render_image(c, r, p, WIN, tap=2).tobytes()).hexdigest() == digest


def test_saturation_and_8bit():
    p = RenderParams.preset("realistic", container_diameter_um=None, dtype="uint8", photons=400.0, gain=1.0,
                            offset_adu=0.0)
    img = render_image(np.zeros((0, 3)), np.zeros(0), p, WIN)
    assert img.dtype == np.uint8 and img.max() == 255
    p = p.replace(dtype="uint16", saturation_adu=300.0)
    assert render_image(np.zeros((0, 3)), np.zeros(0), p, WIN).max() == 300


def test_section_cue_lower_bead_bright_centre_upper_black():
    p = RenderParams.preset("section", noise=False, psf_sigma_xy_um=0.0, psf_sigma_z_um=0.0, dtype="float32",
                            photons=1.0, gain=1.0, offset_adu=0.0, background=0.0, lateral_amplitude=0.0,
                            container_diameter_um=None, section_z_um=550.0)
    w = Window((0.0, 1500.0), (0.0, 900.0), (0.0, 1.0))
    c = np.array([[300.0, 450.0, 400.0], [800.0, 450.0, 1100.0]])  # below, above the plane
    img = render_image(c, [300.0, 300.0], p, w)
    assert img.shape == (150, 250)
    ra = math.sqrt(300.0 ** 2 - 250.0 ** 2)
    yy, xx = np.mgrid[0:150, 0:250] * 6.0 + 3.0
    rho_low = np.hypot(yy - 450.0, xx - 400.0)
    rho_up = np.hypot(yy - 450.0, xx - 1100.0)
    assert np.allclose(img[rho_low < 0.6 * ra - 6], 0.4, atol=1e-6)
    ring = (rho_low > 0.6 * ra + 6) & (rho_low < ra - 6)
    assert np.allclose(img[ring], 0.0, atol=1e-6)
    assert np.allclose(img[rho_up < math.sqrt(300.0 ** 2 - 250.0 ** 2) - 6], 0.0, atol=1e-6)
    assert np.allclose(img[(rho_low > ra + 6) & (rho_up > 300.0)], 1.0, atol=1e-6)
    # with the preset's PSF the centre still shows 40 % of the fluid level
    blurred = render_image(c, [300.0, 300.0], p.replace(psf_sigma_xy_um=6.0, psf_sigma_z_um=12.0), w)
    assert blurred[75, 67] == pytest.approx(0.4, abs=0.01)


def test_psf_from_optics_parameters_drive_the_blur(beads):
    c, r = beads
    p = RenderParams.preset("ideal", psf_na=0.05, psf_wavelength_um=0.6, psf_pinhole_au=0.2, psf_n_medium=1.5)
    sxy, sz = p.psf_sigmas_um
    assert (sxy, sz) == pytest.approx(psf_sigmas_from_optics(0.05, 0.6, pinhole_au=0.2, n_medium=1.5))
    same = p.replace(psf_na=None, psf_sigma_xy_um=sxy, psf_sigma_z_um=sz)
    assert render_image(c, r, p, WIN).tobytes() == render_image(c, r, same, WIN).tobytes()
    from tapjump.errors import ParameterError

    with pytest.raises(ParameterError, match="na"):
        RenderParams.preset("ideal", psf_na=2.0)


@pytest.mark.parametrize("preset", ["ideal", "realistic", "lowsnr", "section"])
def test_fused_kernels_equal_stage_by_stage(beads, preset):
    c, r = beads
    p = RenderParams.preset(preset, container_axis_yx_um=(720.0, 900.0), container_diameter_um=1300.0,
                            attenuation_length_um=3000.0, cue_level=0.4, section_z_um=None if preset != "section"
                            else 200.0)
    a = render_image(c, r, p, WIN, tap=3, image_index=1)
    b = render_image(c, r, p, WIN, tap=3, image_index=1, _fused=False)
    assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
