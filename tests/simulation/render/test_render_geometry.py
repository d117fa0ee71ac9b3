"""Analytic checks of the partial-volume geometry (ideal preset: no blur, no noise)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from render_helpers import random_packing

from tapjump.simulation.render import _kernels as K
from tapjump.simulation.render import RenderParams, Window, render_coverage, render_image, sphere_box_fraction
from tapjump.simulation.render.model import _disc_rect_area_np


def _slab_volume(zc, R, z0, z1):
    """Exact volume of a sphere between two horizontal planes."""
    a, b = max(z0 - zc, -R), min(z1 - zc, R)
    if b <= a:
        return 0.0
    return math.pi * (R * R * (b - a) - (b ** 3 - a ** 3) / 3.0)


@pytest.mark.parametrize("rect", [(-4.0, -1.0, -2.0, 0.5), (-1.0, 1.0, -1.0, 1.0), (0.3, 2.9, 1.1, 4.0),
                                  (2.0, 5.0, -5.0, 5.0), (-10, 10, -10, 10), (3.5, 4.0, 0.0, 1.0)])
def test_disc_rect_area_matches_brute_force(rect):
    a0, a1, b0, b1 = rect
    r = 3.0
    n = 1500
    xs = a0 + (np.arange(n) + 0.5) * (a1 - a0) / n
    ys = b0 + (np.arange(n) + 0.5) * (b1 - b0) / n
    X, Y = np.meshgrid(xs, ys)
    brute = (X ** 2 + Y ** 2 <= r * r).mean() * (a1 - a0) * (b1 - b0)
    exact = K.disc_rect_area(a0, a1, b0, b1, r)
    assert exact == pytest.approx(brute, abs=2e-3 * (a1 - a0) * (b1 - b0) + 1e-12)
    assert _disc_rect_area_np(a0, a1, b0, b1, r) == pytest.approx(exact, rel=1e-12, abs=1e-12)


def test_disc_rect_area_whole_disc_and_halves():
    assert K.disc_rect_area(-5, 5, -5, 5, 2.0) == pytest.approx(math.pi * 4, rel=1e-14)
    assert K.disc_rect_area(0, 5, -5, 5, 2.0) == pytest.approx(math.pi * 2, rel=1e-14)
    assert K.disc_rect_area(-5, 0, 0, 5, 2.0) == pytest.approx(math.pi, rel=1e-14)


def test_voxel_integral_single_voxel_against_fine_quadrature():
    R = 300.0
    x64, w64 = np.polynomial.legendre.leggauss(64)
    x4, w4 = np.polynomial.legendre.leggauss(4)
    brk = np.empty(18)
    rng = np.random.default_rng(5)
    for _ in range(200):
        x0, y0 = rng.uniform(-320, 310, 2)
        za = rng.uniform(-310, 290)
        box = (x0, x0 + 12.0, y0, y0 + 12.0, max(za, -R), min(za + 24.0, R))
        fine = K.voxel_integral(*box, R, x64, w64, brk)
        fast = K.voxel_integral(*box, R, x4, w4, brk)
        assert abs(fast - fine) <= 1e-5 * 12 * 12 * 24


@pytest.fixture
def packing():
    return random_packing(12, (2400.0, 2400.0, 1800.0), seed=3, rng_r=0.05)


def _ideal(**kw):
    return RenderParams.preset("ideal", **kw)


def test_ideal_slices_dark_volume_equals_slab_volume(packing):
    xyz, r = packing
    p = _ideal(voxel_um=(24.0, 12.0, 12.0))
    w = Window((0.0, 2400.0), (0.0, 2400.0), (0.0, 1800.0))
    img = render_image(xyz[:, ::-1], r, p, w)
    assert img.dtype == np.float32 and img.shape == (75, 200, 200)
    dark = (1.0 - img.astype(np.float64)).sum(axis=(1, 2)) * 12.0 * 12.0 * 24.0
    for k in range(img.shape[0]):
        z0, z1 = k * 24.0, (k + 1) * 24.0
        want = sum(_slab_volume(c[2], rr, z0, z1) for c, rr in zip(xyz, r))
        if want == 0:
            assert dark[k] == pytest.approx(0.0, abs=1e-3)
        else:
            assert dark[k] == pytest.approx(want, rel=1e-3)


@pytest.mark.parametrize("h_frac", [-0.9, -0.5, 0.0, 0.3, 0.7])
def test_thin_slab_dark_area_is_pi_r2_minus_h2(h_frac):
    R = 300.0
    zc = 400.0 + 0.37
    p = _ideal(voxel_um=(1.0, 12.0, 12.0))
    z = zc + h_frac * R
    w = Window((0.0, 840.0), (0.0, 840.0), (z - 0.5, z + 0.5))
    img = render_image(np.array([[zc, 421.3, 415.9]]), [R], p, w)
    assert img.shape == (1, 70, 70)
    h = (w.z_um[0] + 0.5) - zc
    area = (1.0 - img[0].astype(np.float64)).sum() * 144.0
    assert area == pytest.approx(math.pi * (R * R - h * h), rel=1e-3)


def test_anisotropic_voxels_total_volume():
    xyz, r = random_packing(6, (1800.0, 1500.0, 1200.0), seed=9)
    for vox in [(30.0, 10.0, 14.0), (6.0, 20.0, 20.0)]:
        P = render_coverage(xyz[:, ::-1], r, (int(1200 / vox[0]), int(1500 / vox[1]), int(1800 / vox[2])),
                            tuple(v / 2 for v in vox), vox)
        total = P.astype(np.float64).sum() * np.prod(vox)
        assert total == pytest.approx((4 / 3 * np.pi * r ** 3).sum(), rel=1e-5)


def test_sphere_box_fraction():
    c = np.array([[0.0, 0.0, 0.0], [500.0, 500.0, 500.0], [0.0, 500.0, 500.0], [2000.0, 0.0, 0.0]])
    f = sphere_box_fraction(c, [100.0, 100.0, 100.0, 100.0], (0.0, 0.0, 0.0), (1000.0, 1000.0, 1000.0))
    assert f == pytest.approx([0.125, 1.0, 0.5, 0.0], abs=1e-6)


def test_container_wall_is_dark_outside():
    p = _ideal(container_diameter_um=600.0, container_axis_yx_um=(300.0, 300.0))
    w = Window((0.0, 600.0), (0.0, 600.0), (0.0, 48.0))
    img = render_image(np.zeros((0, 3)), np.zeros(0), p, w)
    bright = img[0].astype(np.float64).sum() * 144.0
    assert bright == pytest.approx(math.pi * 300.0 ** 2, rel=1e-6)
    assert img[0, 0, 0] == 0.0 and img[0, 25, 25] == 1.0
