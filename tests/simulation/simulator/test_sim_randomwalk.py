"""The modified random walk against its analytic limits."""

import numpy as np
import pytest

from tapjump.errors import ParameterError
from tapjump.simulation.simulator.randomwalk import fit_alpha, random_walk


def test_no_noise_constant_step_alternates_vertically():
    phi = np.full(41, 0.6)  # Phi_max = Phi_0: the noise variance is zero
    msd, paths = random_walk(phi, 0.01, walkers=64, seed=1, return_paths=True)
    d = 0.01 * (1 / 0.6 - 1) ** (1 / 3)
    dz = paths[1:, :, 2] - paths[0, :, 2]
    first = dz[0]
    for t in range(dz.shape[0]):
        expect = first if t % 2 == 0 else 0.0
        np.testing.assert_allclose(dz[t], expect, atol=1e-15)
    assert np.all(np.abs(first) <= d + 1e-15)
    steps = np.linalg.norm(np.diff(paths, axis=0), axis=2)
    np.testing.assert_allclose(steps, d, rtol=1e-12)


def test_step_length_follows_phi_and_alpha_fit_matches_mean_displacement():
    rng = np.random.default_rng(0)
    phi = np.linspace(0.56, 0.60, 201)
    sim = 0.004 * (1 / phi[1:] - 1) ** (1 / 3) * (1 + 0.1 * rng.standard_normal(200))
    alpha = fit_alpha(phi[1:], sim)
    msd, paths = random_walk(phi, alpha, walkers=16, seed=2, return_paths=True)
    steps = np.linalg.norm(np.diff(paths, axis=0), axis=2)
    assert steps.mean() == pytest.approx(sim.mean(), rel=1e-12)


def test_full_noise_early_diffuses_and_late_is_caged():
    phi = np.concatenate([np.full(200, 0.56), np.full(200, 0.60)])
    phi[0] = 0.56
    msd, paths = random_walk(phi, 0.01, walkers=4000, seed=3, phi_max=0.60, return_paths=True)
    # late: zero noise, the vertical motion is bounded (alternating)
    z = paths[200:, :, 2]
    assert np.ptp(z, axis=0).max() <= 0.01 * (1 / 0.6 - 1) ** (1 / 3) + 1e-12
    # early: variance pi, the MSD grows
    assert msd[199] > 5 * msd[10]


def test_bad_inputs():
    with pytest.raises(ParameterError, match="walkers"):
        random_walk(np.full(5, 0.6), 0.01, walkers=0)
    with pytest.raises(ParameterError, match="phi"):
        random_walk(np.array([0.6]), 0.01)
