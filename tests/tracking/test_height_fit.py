"""Stage 2 by hand: fit_height against numpy's polynomial fit (weights, two slices, degenerate input) and
stack_heights on painted stacks whose slice areas are set pixel by pixel, so that the slices the rules keep
(dark area above 30 % of the largest section, within 0.8 R of the seed), the fit, the area-weighted
centroid, the axial blur added to the radius and the fallbacks (too few slices, a fit more than 0.5 R from
the seed, nothing dark) are known without the kernel."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tapjump.tracking.geometry import Geometry
from tapjump.tracking.height import fit_height, stack_heights

# ---------------------------------------------------------------------------------------------------------------
# fit_height


def _polyfit(z, r2, w=None):
    """r^2 + z^2 = c + 2 z0 z by numpy's polyfit (its weights multiply the residuals: sqrt of ours)."""
    z = np.asarray(z, float)
    slope, c = np.polyfit(z, np.asarray(r2, float) + z * z, 1, w=None if w is None else np.sqrt(w))
    z0 = slope / 2
    return z0, math.sqrt(c + z0 * z0)


def test_fit_height_equals_numpy_on_noisy_sections_with_and_without_weights():
    rng = np.random.default_rng(0)
    z = np.linspace(-150.0, 210.0, 13) + 1000.0
    r2 = 290.0**2 - (z - 1030.0) ** 2 + rng.normal(0, 900.0, z.size)
    w = rng.uniform(0.1, 3.0, z.size)
    for weights in (None, w):
        got = fit_height(z, r2, weights=weights)
        assert got == pytest.approx(_polyfit(z, r2, weights), rel=1e-10)
        assert all(type(v) is float for v in got)
    # the weights matter: a heavily weighted slice pulls the fit
    assert abs(fit_height(z, r2, weights=w)[0] - fit_height(z, r2)[0]) > 0.1


def test_fit_height_on_two_slices_is_exact():
    z = np.array([10.0, 34.0])
    z0, R = fit_height(z, 100.0**2 - (z - 50.0) ** 2)
    assert z0 == pytest.approx(50.0, abs=1e-9) and R == pytest.approx(100.0, rel=1e-12)


def test_fit_height_works_in_double_precision_whatever_the_input():
    """Single-precision slice heights, squared radii and weights give the double-precision answer of their
    values (the inputs are converted before the fit), and integer lists work."""
    rng = np.random.default_rng(1)
    z = (np.linspace(-150.0, 210.0, 13) + 1000.37).astype(np.float32)    # z^2 is not exact in single precision
    r2 = (290.0**2 - (z.astype(float) - 1030.0) ** 2 + rng.normal(0, 900.0, z.size)).astype(np.float32)
    w = rng.uniform(0.1, 3.0, z.size).astype(np.float32)
    want = _polyfit(z.astype(float), r2.astype(float), w.astype(float))
    assert fit_height(z, r2, weights=w) == pytest.approx(want, rel=1e-12)
    assert fit_height([0, 10, 20], [96, 96, 16]) == pytest.approx(_polyfit([0, 10, 20], [96, 96, 16]), rel=1e-12)


def test_fit_height_without_a_solution():
    assert all(map(math.isnan, fit_height([], [])))
    assert all(map(math.isnan, fit_height([5.0, 5.0, 5.0], [1.0, 2.0, 3.0])))   # no spread in z
    # squared radii that no real sphere has: r^2 + z^2 = -125 + 10 z, so z0 = 5 and R^2 = -100
    z = np.array([0.0, 1.0, 2.0, 4.0])
    z0, R = fit_height(z, -125.0 + 10.0 * z - z * z)
    assert z0 == pytest.approx(5.0, abs=1e-9) and math.isnan(R)
    # r^2 = -z^2 over z = -1, 1: exactly c = 0 and z0 = 0, a sphere of radius 0: no solution either
    z0, R = fit_height([-1.0, 1.0], [-1.0, -1.0])
    assert z0 == 0.0 and math.isnan(R)
    # a sphere of radius 0.5 um (R^2 < 1) is one
    z = np.array([-0.2, 0.0, 0.2])
    assert fit_height(z, 0.25 - z * z) == pytest.approx((0.0, 0.5), abs=1e-12)


# ---------------------------------------------------------------------------------------------------------------
# stack_heights on painted stacks
#
# Voxels of 1 um, origin (0.5, -3, 2): slice k lies at z = 0.5 + k, row j at y = -3 + j, column i at x = 2 + i.
# Nominal radius 10 um, pad 2 um: the kernel counts pixels within 12 um of the seed's (y, x).  A slice's dark
# area is the number of pixels painted black (norm 0) in it, µm^2.

VOX, ORIGIN, RADIUS, PAD, SZ = (1.0, 1.0, 1.0), (0.5, -3.0, 2.0), 10.0, 2.0, 3.0
SHAPE = (41, 40, 180)


def _disc_pixels(j0, i0):
    """The pixels within 11 px of (j0, i0), nearest first (ties by row, then column)."""
    jj, ii = np.mgrid[j0 - 11:j0 + 12, i0 - 11:i0 + 12]
    d2 = (jj - j0) ** 2 + (ii - i0) ** 2
    keep = d2 <= 121
    order = np.lexsort((ii[keep], jj[keep], d2[keep]))
    return np.c_[jj[keep], ii[keep]][order]


class Painter:
    def __init__(self):
        self.norm = np.ones(SHAPE, np.float32)
        self.seeds = []
        self.truth = []       # per bead: {slice: (area, centroid y, centroid x)}

    def bead(self, seed_zyx, areas, darkness=1.0):
        """A seed and its painted slices: ``areas`` {slice index: number of black pixels}."""
        _, y, x = seed_zyx
        j0, i0 = round(y - ORIGIN[1]), round(x - ORIGIN[2])
        px = _disc_pixels(j0, i0)
        sl = {}
        for k, n in areas.items():
            p = px[:n]
            self.norm[k, p[:, 0], p[:, 1]] = 1.0 - darkness
            sl[k] = (n * darkness, float(np.mean(ORIGIN[1] + p[:, 0])), float(np.mean(ORIGIN[2] + p[:, 1])))
        self.seeds.append(seed_zyx)
        self.truth.append(sl)

    def run(self, **kw):
        return stack_heights(self.norm, np.array(self.seeds), Geometry(VOX, ORIGIN, RADIUS), sigma_z_um=SZ,
                             pad_um=PAD, **kw)


def _expected(seed, sl, keep):
    """The documented stage 2 on the painted slices ``keep``: (centre, radius, slices used)."""
    z = np.array([ORIGIN[0] + k for k in keep])
    a = np.array([sl[k][0] for k in keep])
    z0, R = _polyfit(z, a / math.pi)
    cy = sum(sl[k][0] * sl[k][1] for k in keep) / a.sum()
    cx = sum(sl[k][0] * sl[k][2] for k in keep) / a.sum()
    return np.array([z0, cy, cx]), math.sqrt(R * R + SZ * SZ), len(keep)


def _sphere_areas(z0, R2, ks):
    return {k: round(math.pi * (R2 - (ORIGIN[0] + k - z0) ** 2)) for k in ks}


def test_stack_heights_keeps_the_slices_the_rules_say():
    """Seed at z = 20.5 (slice 20).  Slices 12 and 28 lie exactly 0.8 R from it (out); the largest area, 250,
    is there, so the area floor is 75: slice 14 (75) is out, slice 26 (76) in, slice 13 (60) out; slices 8-11
    and 29-32 are dark but farther than 0.8 R."""
    areas = {k: 200 for k in (8, 9, 10, 11, 29, 30, 31, 32)}
    areas.update({12: 250, 28: 250, 13: 60, 14: 75, 26: 76})
    areas.update(_sphere_areas(21.5, 79.0, [15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 27]))
    assert max(areas.values()) == 250
    p = Painter()
    p.bead((20.5, 16.0, 18.0), areas)
    centres, radii, used = p.run()
    want_c, want_r, want_n = _expected(p.seeds[0], p.truth[0], [15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27])
    np.testing.assert_allclose(centres[0], want_c, rtol=0, atol=1e-9)
    assert radii[0] == pytest.approx(want_r, rel=1e-12) and used[0] == want_n == 13
    assert used.dtype == np.int64 and centres.shape == (1, 3) and radii.shape == (1,)
    # the area weighting of the centroid matters here: the plain mean of the slice centroids differs
    plain = np.mean([p.truth[0][k][1] for k in range(15, 28)])
    assert abs(plain - want_c[1]) > 1e-3


def test_stack_heights_fallbacks_per_bead():
    """Six beads in one stack, far apart: one whose slices fit 7 um (> 0.5 R) above its seed (seed kept); a
    normal one; one with nothing dark; one with exactly two slices (an exact fit); one with a single slice (seed
    kept); a faint one (darkness 0.5 on one pixel per slice, areas below 1 um^2, still fitted).  A bead that
    keeps its seed does not stop the ones after it."""
    p = Painter()
    p.bead((20.5, 16.0, 18.0), _sphere_areas(27.5, 79.0, range(20, 28)))
    normal = _sphere_areas(19.0, 70.0, range(14, 26))
    p.bead((20.5, 16.0, 48.0), normal)
    p.bead((20.5, 16.0, 78.0), {})
    p.bead((20.5, 16.0, 108.0), {19: 200, 20: 180})
    p.bead((20.5, 16.0, 138.0), {20: 200})
    p.bead((20.5, 16.0, 168.0), {19: 1, 21: 1}, darkness=0.5)
    centres, radii, used = p.run()
    assert abs(_expected(p.seeds[0], p.truth[0], list(range(20, 28)))[0][0] - 20.5) > 5.0   # the premise
    c1, r1, n1 = _expected(p.seeds[1], p.truth[1], list(range(14, 26)))
    np.testing.assert_allclose(centres[1], c1, atol=1e-9)
    assert radii[1] == pytest.approx(r1, rel=1e-12) and used[1] == n1 == 12
    # the slice centroids differ in y and x, so the area weighting shows in both
    for ax in (1, 2):
        assert abs(np.mean([p.truth[1][k][ax] for k in range(14, 26)]) - c1[ax]) > 1e-4
    # a fit too far from the seed, nothing dark, one slice: the seed and the nominal radius stay, no slice used
    for b in (0, 2, 4):
        np.testing.assert_array_equal(centres[b], p.seeds[b])
        assert radii[b] == RADIUS and used[b] == 0
    # two slices at z = 19.5 and 20.5 with r^2 = 200/pi and 180/pi: r^2 + z^2 = c + 2 z0 z through both
    z1, z2, q1, q2 = 19.5, 20.5, 200 / math.pi + 19.5**2, 180 / math.pi + 20.5**2
    z0 = (q2 - q1) / (2 * (z2 - z1))
    R2 = q1 - 2 * z0 * z1 + z0 * z0
    assert centres[3][0] == pytest.approx(z0, abs=1e-9) and used[3] == 2
    assert radii[3] == pytest.approx(math.sqrt(R2 + SZ * SZ), rel=1e-12)
    np.testing.assert_allclose(centres[3][1:], _expected(p.seeds[3], p.truth[3], [19, 20])[0][1:], atol=1e-9)
    # faint: equal areas at 19.5 and 21.5: centred between them; r^2 = 0.5 / pi, R^2 = r^2 + 1
    assert centres[5][0] == pytest.approx(20.5, abs=1e-9) and used[5] == 2
    assert radii[5] == pytest.approx(math.sqrt(0.5 / math.pi + 1.0 + SZ * SZ), rel=1e-12)


def test_stack_heights_takes_integer_seeds():
    """Seeds given as integers: the fitted centres are not rounded to them."""
    p = Painter()
    p.bead((20, 16, 18), _sphere_areas(21.25, 75.0, range(15, 27)))
    p.seeds = [[20, 16, 18]]
    centres, radii, used = p.run()
    want_c, want_r, want_n = _expected(p.seeds[0], p.truth[0], list(range(15, 27)))
    assert centres.dtype == np.float64 and want_c[0] != round(want_c[0])
    np.testing.assert_allclose(centres[0], want_c, atol=1e-9)
    assert radii[0] == pytest.approx(want_r, rel=1e-12) and used[0] == want_n


@pytest.mark.parametrize("offset,kept", [(3.0, True), (7.0, False)])
def test_stack_heights_refuses_a_fit_more_than_half_a_radius_from_the_seed(offset, kept):
    """A sphere 3 um above the seed is fitted; 7 um above (farther than 0.5 R = 5 um) the seed stays."""
    p = Painter()
    ks = [k for k in range(13, 28) if 79.0 - (ORIGIN[0] + k - 20.5 - offset) ** 2 > 10]
    p.bead((20.5, 16.0, 18.0), _sphere_areas(20.5 + offset, 79.0, ks))
    centres, radii, used = p.run()
    keep = [k for k in ks if p.truth[0][k][0] > 0.3 * max(a for a, _, _ in p.truth[0].values())]
    want_c, want_r, want_n = _expected(p.seeds[0], p.truth[0], keep)
    assert bool(abs(want_c[0] - 20.5) <= 5.0) is kept              # the reference fit agrees with the premise
    if kept:
        np.testing.assert_allclose(centres[0], want_c, atol=1e-9)
        assert radii[0] == pytest.approx(want_r, rel=1e-12) and used[0] == want_n
    else:
        np.testing.assert_array_equal(centres[0], p.seeds[0])
        assert radii[0] == RADIUS and used[0] == 0


def test_stack_heights_on_every_second_row_and_column():
    """step 2: only pixels of even row and column index count, each for 2 x 2 pixels."""
    areas = _sphere_areas(21.25, 75.0, range(15, 27))
    p = Painter()
    p.bead((20.5, 16.0, 18.0), areas)
    centres, radii, used = p.run(step=2)
    px = _disc_pixels(19, 16)
    sl = {}
    for k, n in areas.items():
        q = px[:n]
        q = q[(q[:, 0] % 2 == 0) & (q[:, 1] % 2 == 0)]
        sl[k] = (4.0 * len(q), float(np.mean(ORIGIN[1] + q[:, 0])), float(np.mean(ORIGIN[2] + q[:, 1])))
    amax = max(a for a, _, _ in sl.values())
    keep = [k for k in sorted(sl) if sl[k][0] > 0.3 * amax and abs(ORIGIN[0] + k - 20.5) < 8.0]
    want_c, want_r, want_n = _expected(p.seeds[0], sl, keep)
    np.testing.assert_allclose(centres[0], want_c, atol=1e-9)
    assert radii[0] == pytest.approx(want_r, rel=1e-12) and used[0] == want_n
    # and differs from the full-resolution answer
    full = p.run()
    assert abs(full[0][0, 0] - centres[0, 0]) > 1e-6 and abs(full[1][0] - radii[0]) > 1e-6


def test_stack_heights_uses_every_slice_of_a_stack_deeper_than_it_is_high():
    """30 slices of 24 x 24 pixels (more slices than rows, as in the real 240 x 166 x 166 stacks), slices 2 um
    apart: the slices beyond the 24th count like the others, at their own spacing."""
    vox = (2.0, 1.0, 1.0)
    norm = np.ones((30, 24, 24), np.float32)
    px = _disc_pixels(12, 12)
    sl = {}
    for k in range(22, 29):                             # z = 44.5 ... 56.5, within 0.8 R of the seed at 50.5
        n = round(math.pi * (79.0 - (ORIGIN[0] + 2.0 * k - 51.5) ** 2))
        q = px[:n]
        norm[k, q[:, 0], q[:, 1]] = 0.0
        sl[k] = (float(n), float(np.mean(ORIGIN[1] + q[:, 0])), float(np.mean(ORIGIN[2] + q[:, 1])))
    seed = (50.5, ORIGIN[1] + 12, ORIGIN[2] + 12)
    centres, radii, used = stack_heights(norm, np.array([seed]), Geometry(vox, ORIGIN, RADIUS), sigma_z_um=SZ,
                                         pad_um=PAD)
    z = np.array([ORIGIN[0] + 2.0 * k for k in sorted(sl)])
    a = np.array([sl[k][0] for k in sorted(sl)])
    z0, R = _polyfit(z, a / math.pi)
    assert used[0] == 7 and centres[0][0] == pytest.approx(z0, abs=1e-9) and abs(z0 - 51.5) < 0.2
    assert radii[0] == pytest.approx(math.sqrt(R * R + SZ * SZ), rel=1e-12)


def test_stack_heights_works_on_the_single_precision_stack():
    """A double-precision stack gives exactly the answer of its single-precision copy (the kernel's input)."""
    p = Painter()
    p.bead((20.5, 16.0, 18.0), _sphere_areas(21.25, 75.0, range(15, 27)))
    norm64 = np.where(p.norm < 1, 0.3, 1.0)            # darkness 0.7: not exact in single precision
    geo = Geometry(VOX, ORIGIN, RADIUS)
    seeds = np.array(p.seeds)
    a = stack_heights(norm64, seeds, geo, sigma_z_um=SZ, pad_um=PAD)
    b = stack_heights(norm64.astype(np.float32), seeds, geo, sigma_z_um=SZ, pad_um=PAD)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert a[2][0] == 12
