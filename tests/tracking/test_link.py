"""Registration between taps: known shifts recovered, and a crystal does not register one spacing off;
linking keeps a bead's identity through a jump longer than the search range."""

from __future__ import annotations

import numpy as np
import pytest

import pandas as pd

from tapjump.tracking.link import link_taps, register_shift, stitch_jumps
from tapjump.tracking.refine import model_image
from tapjump.tracking.geometry import Geometry


def _beads(shape, vox, centres):
    return 1.0 - model_image(shape, centres, np.full(len(centres), 300.0), Geometry(vox, psf_sigma_um=(24.0, 12.0)))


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
    from tapjump.tracking.link import phase_spectrum

    kept = register_shift(None, b, vox, max_shift_um=300.0, spectra=(phase_spectrum(a), None))
    np.testing.assert_array_equal(kept, got)


def test_register_shift_bounded_search_ignores_the_lattice_period():
    """A square lattice of touching-ish beads: one bead (of nine) moves; the stage did not.  Shifted by one
    spacing the lattice matches itself on most beads (skimage's unbounded phase_cross_correlation answers
    (0, 803, 803) um here, which would make the warm start link every bead to its neighbour)."""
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


D = 600.0


def _lattice_taps(n_taps, jump_tap, jump_to, rng, visible=None):
    """Beads on a 5 x 5 x 3 cubic lattice (spacing 1.05 D) with its centre site (2, 2, 1) empty, rattling by
    0.003 D per tap; bead (1, 1, 1) jumps into the empty site at ``jump_tap`` (a 1.49 D move)."""
    a = 1.05 * D
    sites = [(k, j, i) for k in range(3) for j in range(5) for i in range(5) if (k, j, i) != (1, 2, 2)]
    base = np.array(sites, float) * a
    mover = sites.index((1, 1, 1))
    rows = []
    for t in range(n_taps):
        p = base + rng.normal(0.0, 0.003 * D, base.shape)
        if t >= jump_tap:
            p[mover] = np.array(jump_to, float) * a + rng.normal(0.0, 0.003 * D, 3)
        for b, (z, y, x) in enumerate(p):
            rows.append({"tap": t, "z_um": z, "y_um": y, "x_um": x, "truth": b,
                         "visible": 1.0 if visible is None else visible(t, b)})
    return pd.DataFrame(rows), mover


def test_a_jump_longer_than_the_search_range_keeps_its_identity():
    beads, mover = _lattice_taps(5, 2, (1, 2, 2), np.random.default_rng(0))
    linked = link_taps(beads, diameter_um=D, search_range_D=0.95, memory=3)
    # one trajectory per bead, each holding exactly one bead
    assert linked["particle"].nunique() == beads["truth"].nunique()
    assert (linked.groupby("particle")["truth"].nunique() == 1).all()
    track = linked[linked["truth"] == mover].sort_values("tap")
    step = np.linalg.norm(np.diff(track[["z_um", "y_um", "x_um"]].to_numpy(), axis=0), axis=1) / D
    assert step[1] == pytest.approx(1.05 * np.sqrt(2), abs=0.02) and np.all(np.delete(step, 1) < 0.02)
    # without the second pass the jump splits the trajectory
    plain = link_taps(beads, diameter_um=D, search_range_D=0.95, memory=3, jump_search_D=0.95)
    assert plain["particle"].nunique() == beads["truth"].nunique() + 1
    assert plain[plain["truth"] == mover]["particle"].nunique() == 2


def test_beads_leaving_and_entering_through_faces_or_at_the_wall_are_not_joined():
    # the mover is half outside the volume at its last tap before the "jump" and its arrival is too:
    # a bead leaving through a face while another enters nearby, not a jump
    def visible(t, b):
        return 0.5
    beads, mover = _lattice_taps(5, 2, (1, 2, 2), np.random.default_rng(1), visible=visible)
    linked = link_taps(beads, diameter_um=D, search_range_D=0.95, memory=3)
    assert linked[linked["truth"] == mover]["particle"].nunique() == 2
    # nor a bead that vanishes where it touches the container wall (a rendered cylinder cut out of a periodic
    # packing loses beads there) while another appears
    from tapjump.tracking.detect import Container
    a = 1.05 * D
    wall = Container((1 * a, 1 * a - 9.5 * D), 20.0 * D)  # the mover's first site touches the wall
    beads, mover = _lattice_taps(5, 2, (1, 2, 2), np.random.default_rng(3))
    assert link_taps(beads, diameter_um=D, memory=3)[lambda d: d["truth"] == mover]["particle"].nunique() == 1
    linked = link_taps(beads, diameter_um=D, memory=3, container=wall)
    assert linked[linked["truth"] == mover]["particle"].nunique() == 2
    # beyond jump_search_D nothing is joined either
    far, mover = _lattice_taps(5, 2, (1, 2, 2), np.random.default_rng(2))
    assert link_taps(far, diameter_um=D, memory=3, jump_search_D=1.2)["particle"].nunique() == \
        far["truth"].nunique() + 1


def test_stitch_jumps_takes_the_closest_pairs_first_and_each_end_once():
    # two tracks end at frame 0 and two start at frame 1; the closest pairs are (0 -> 3) and (1 -> 2)
    frame = np.array([0, 0, 1, 1])
    particle = np.array([0, 1, 2, 3])
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1500.0], [0.0, 0.0, 1400.0], [0.0, 0.0, 700.0]])
    out = stitch_jumps(frame, particle, pos, None, diameter_um=D, max_D=2.0, memory=0)
    assert list(out) == [0, 1, 1, 0]
    # a chain 0 -> 1 -> 2 over three frames ends with one id
    out = stitch_jumps(np.array([0, 1, 2]), np.array([5, 6, 7]), np.array([[0.0, 0, 0], [0, 0, 700], [0, 0, 1400]]),
                       None, diameter_um=D, max_D=2.0, memory=0)
    assert list(out) == [5, 5, 5]
