"""The tracker's fit on images it did not make: dark balls drawn voxel by voxel here, in plain numpy/scipy.

Every other tracking test images its beads with the tracker's own model (``refine.model_image``), so a
mistake shared by the model and the fit (a voxel-centre convention, the voxel integration, the blur of an
anisotropic PSF, the sum of touching beads) cancels there.  Here the stacks come from a direct rendering of
the physics: the occupancy of each ball sampled at 4 x 4 x 4 points per voxel, blurred by a Gaussian PSF
of known widths per axis on that fine grid, then averaged over each voxel (what a detector integrates);
fluid 420 photons, glass 20, optionally Poisson noise from a fixed seed.

Tolerances.  The generator's own discretisation (the centroid of the sampled occupancy against the true
centre) is a few 1e-4 voxel; the tracker's design target for the centre is 0.001 D (= 0.03 lateral voxel
here, docs/tracking.md).  Noiseless, the fit must therefore land within 0.01 voxel per axis (20x the
generator's error, a third of the target), cut bead included; a half-voxel convention, a missing
voxel-integration term or a bias of the blurred-edge model at sub-voxel phases exceeds it.  Radii within
0.001 D.  With noise the errors must be what the reported sigmas say (|error| / sigma < 4 on every axis,
spread of error / sigma between 0.5 and 1.6 over three noise draws).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy import ndimage

from tapjump.tracking.config import TrackConfig
from tapjump.tracking.geometry import Geometry
from tapjump.tracking.locate import locate_stack
from tapjump.tracking.refine import refine_stack

VOX = np.array([2.0, 1.0, 1.0])       # (dz, dy, dx) um: 2:1 anisotropic voxels like the paper's
PSF = (2.0, 1.0)                      # (sigma_z, sigma_xy) um: one voxel on each axis
R = 15.0                              # um: D = 30 lateral px (above the 20 px the tracker asks for)
D = 2 * R
SS = 4                                # subsamples per voxel and axis
SHAPE = (24, 83, 68)
TOP = -0.5 * VOX[0] + SHAPE[0] * VOX[0]      # the top face of the imaged box (voxel 0 centred at 0)
DARK, FLUID = 20.0, 420.0

_A = np.array([22.37, 20.21, 21.43])
_N = np.array([0.1, 0.55, np.sqrt(1 - 0.1**2 - 0.55**2)])          # unit vector, not along a grid axis
#: (z, y, x) um: A and B touching (centres exactly D apart), C cut by the top face at 0.5 R above its centre
CENTRES = np.array([_A, _A + D * _N, [TOP - 0.5 * R, 62.3, 18.6]])


def dark_fraction(shape, centres, radius, *, zpad=6):
    """Fraction of each voxel's signal blocked by the balls: occupancy on a 4x finer grid, blurred, box-averaged.

    The fine grid extends ``zpad`` voxels beyond both z faces, so a ball cut by a face still blurs into the
    stack; laterally every ball must lie inside (asserted), so the zero padding of the filter is exact there.
    """
    pshape = (shape[0] + 2 * zpad,) + tuple(shape[1:])
    offset = (zpad, 0, 0)
    # sample points of voxel k along an axis: (k + (j + 0.5) / SS - 0.5) * d, j = 0..SS-1 (voxel k centred at k d)
    axes = [((np.arange(n * SS) + 0.5) / SS - 0.5 - o) * d for n, d, o in zip(pshape, VOX, offset)]
    occ = np.zeros(tuple(n * SS for n in pshape), np.float32)
    for c in centres:
        for a, cc in zip(axes, c):
            assert a[0] < cc - radius and cc + radius < a[-1], "ball outside the fine grid"
        box = tuple(slice(np.searchsorted(a, cc - radius), np.searchsorted(a, cc + radius)) for a, cc in zip(axes, c))
        z, y, x = np.meshgrid(*[a[s] for a, s in zip(axes, box)], indexing="ij", sparse=True)
        occ[box] += (z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2 < radius * radius
    sigma = (PSF[0], PSF[1], PSF[1])
    out = occ
    for ax in (2, 1, 0):   # blur along one axis on the fine grid, then average its SS samples (separable: exact)
        out = ndimage.gaussian_filter1d(out, sigma[ax] / VOX[ax] * SS, axis=ax, mode="constant", truncate=4.0)
        s = list(out.shape)
        s[ax:ax + 1] = [s[ax] // SS, SS]
        out = out.reshape(s).mean(axis=ax + 1)
    return out[zpad:zpad + shape[0]].astype(np.float64)


def _photons(dark):
    return DARK + (FLUID - DARK) * (1.0 - dark)


@pytest.fixture(scope="module")
def clean():
    return _photons(dark_fraction(SHAPE, CENTRES, R))


def _locate(img, psf=PSF):
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # no AccuracyWarning: this scene is inside the tracker's envelope
        res = locate_stack(np.asarray(img, np.float32), Geometry(tuple(VOX), (0.0, 0.0, 0.0), R),
                           config=TrackConfig(psf_sigma_um=psf))
    b = res.beads
    got = b[["z_um", "y_um", "x_um"]].to_numpy()
    # which true bead each found one is: the nearest, and it must be one-to-one and well inside the gate
    dist = np.linalg.norm(got[:, None, :] - CENTRES[None], axis=2)
    idx = dist.argmin(axis=1)
    assert len(b) == 3 and sorted(idx) == [0, 1, 2] and dist.min(axis=1).max() < 0.1 * R
    order = np.argsort(idx)
    return res, b.iloc[order].reset_index(drop=True), got[order]


def test_the_generator_is_accurate_to_a_small_fraction_of_a_voxel():
    """Sanity of the reference, independent of the tracker: the rendered ball's centroid and volume are the ball's."""
    grid = [np.arange(n) * v for n, v in zip(SHAPE, VOX)]

    def centroid(d, axis):
        other = tuple(k for k in range(3) if k != axis)
        return (d.sum(axis=other) * grid[axis]).sum() / d.sum()

    a = dark_fraction(SHAPE, CENTRES[:1], R)
    assert a.max() > 0.999 and a[:, :, 45:].max() < 1e-6          # dark inside, fluid away from it
    for k in range(3):
        assert abs(centroid(a, k) - CENTRES[0, k]) < 2e-3 * VOX[k]
    assert a.sum() * VOX.prod() == pytest.approx(4 / 3 * np.pi * R**3, rel=1e-3)   # blurring keeps the mass
    c = dark_fraction(SHAPE, CENTRES[2:], R)                       # cut in z only: y and x stay centred
    assert c[-1].max() > 0.99 and c[:, :, 45:].max() < 1e-6
    for k in (1, 2):
        assert abs(centroid(c, k) - CENTRES[2, k]) < 2e-3 * VOX[k]


def test_noiseless_centres_and_radii_of_touching_and_cut_beads(clean):
    _, beads, got = _locate(clean)
    err_vox = (got - CENTRES) / VOX
    assert np.abs(err_vox).max() < 0.01, err_vox                 # touching pair and the cut bead alike
    assert np.abs(beads["r_um"].to_numpy() - R).max() < 0.001 * D
    assert list(beads["edge"]) == [False, False, True]
    # the cut bead is seen as cut: visible fraction 1 - cap / ball = 0.844 (locate estimates it from 512 nodes)
    assert beads["visible"].iloc[2] == pytest.approx(1 - (np.pi * (0.5 * R) ** 2 * 2.5 * R / 3) / (4 / 3 * np.pi * R**3),
                                                     abs=0.05)
    assert (beads["visible"].iloc[:2] == 1.0).all()


def test_the_psf_is_estimated_from_images_the_tracker_did_not_make(clean):
    """The PSF fit (no psf given) finds the generator's widths; the tracker's anisotropic blur is a model."""
    res, _, got = _locate(clean, psf=None)
    sz, sxy = res.scene.psf_sigma_um
    # the blur model (width along the surface normal, tracking/_kernels.py) is exact only for an isotropic PSF:
    # a few percent on the widths; the centres do not depend on it
    assert sz == pytest.approx(PSF[0], rel=0.05) and sxy == pytest.approx(PSF[1], rel=0.05)
    assert np.abs((got - CENTRES) / VOX).max() < 0.01


def test_noisy_errors_match_the_reported_sigmas(clean):
    zs, sig = [], []
    for seed in (1, 2, 3):
        img = np.random.default_rng(seed).poisson(clean).astype(np.float32)
        _, beads, got = _locate(img)
        s = beads[["sigma_z_um", "sigma_y_um", "sigma_x_um"]].to_numpy()
        assert np.isfinite(s).all() and (s > 0).all()
        zs.append((got - CENTRES) / s)
        sig.append(s)
        # the residual is the Poisson noise: the fit explains the independent image down to its noise
        assert beads["chi"].between(0.95, 1.05).all()
    zs, sig = np.array(zs), np.array(sig)
    assert np.abs(zs).max() < 4.0
    assert 0.5 < zs.std() < 1.6
    assert (sig / VOX).max() < 0.02                     # SNR 20 per voxel: well below a voxel
    # the cut bead has lost its top edge: its z is pinned by the bottom edge alone and says so
    assert (sig[:, 2, 0] > 1.2 * sig[:, :2, 0].max(axis=1)).all()


@pytest.mark.parametrize("phase", [0.0, 0.25, 0.5, 0.75])
def test_no_pixel_locking_across_sub_voxel_phases(phase):
    """A lone ball moved by fractions of a voxel on every axis: the refinement follows to 0.01 voxel."""
    shape = (22, 40, 40)
    c = np.array([20.0, 19.0, 19.0]) + phase * VOX + np.array([0.0, 0.1, -0.07])
    img = _photons(dark_fraction(shape, [c], R))
    geo = Geometry(tuple(VOX), (0.0, 0.0, 0.0), R, psf_sigma_um=PSF)
    res = refine_stack(img, [c + np.array([0.6, -0.4, 0.3])], [0.97 * R], geo, n_sweeps=3, noise=(1.0, 0.0))
    assert np.abs((res.centres[0] - c) / VOX).max() < 0.01
    assert abs(res.radii[0] - R) < 0.001 * D
