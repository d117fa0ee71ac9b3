"""Registration between taps: known shifts recovered, and a crystal does not register one spacing off."""

from __future__ import annotations

import numpy as np
import pytest

from tracking.link import register_shift
from tracking.refine import model_image


def _beads(shape, vox, centres):
    return 1.0 - model_image(shape, centres, np.full(len(centres), 300.0), voxel_um=vox, psf_sigma_um=(24.0, 12.0))


@pytest.mark.parametrize("shift_um", [(0.0, 0.0, 0.0), (12.0, -30.5, 7.3), (-40.0, 55.0, -18.0)])
def test_register_shift_recovers_a_known_stage_shift(shift_um):
    vox = (24.0, 12.0, 12.0)
    shape = (40, 128, 128)
    rng = np.random.default_rng(1)
    c = np.column_stack([rng.uniform(300, 660, 6), rng.uniform(300, 1236, 6), rng.uniform(300, 1236, 6)])
    a, b = _beads(shape, vox, c), _beads(shape, vox, c + np.array(shift_um))
    got = register_shift(a, b, vox, max_shift_um=300.0)
    assert np.all(np.abs(got - np.array(shift_um)) < 0.15 * np.array(vox)), got
    # the pipeline keeps the previous tap's spectrum: the same shift from it
    from tracking.link import phase_spectrum

    kept = register_shift(None, b, vox, max_shift_um=300.0, spectra=(phase_spectrum(a), None))
    np.testing.assert_array_equal(kept, got)


def test_register_shift_bounded_search_ignores_the_lattice_period():
    """A square lattice of touching-ish beads: one bead (of nine) moves; the stage did not.  Shifted by one
    spacing the lattice matches itself on most beads (skimage's unbounded phase_cross_correlation answered
    (0, 803, 803) um here, and the warm start then linked every bead to its neighbour)."""
    vox = (24.0, 12.0, 12.0)
    shape = (28, 200, 200)
    c = np.array([[320.0, 400.0 + 800 * i, 400.0 + 800 * j] for i in range(3) for j in range(3)])
    moved = c.copy()
    moved[4] += [-15.0, 170.0, 170.0]
    got = register_shift(_beads(shape, vox, c), _beads(shape, vox, moved), vox, max_shift_um=300.0)
    assert np.all(np.abs(got) < 0.5 * np.array(vox))


def test_register_shift_refuses_mismatched_shapes():
    with pytest.raises(ValueError, match="differ in shape"):
        register_shift(np.zeros((4, 8, 8)), np.zeros((4, 8, 9)), (1, 1, 1))
