"""Registration between taps: known shifts recovered, and a crystal does not register one spacing off; on
Fourier-shifted images the sub-voxel estimate is the parabola through the Dirichlet-kernel peak, the bounded
search stops (and clips) at its bound, short and featureless axes are handled.  Linking keeps a bead's
identity through a jump longer than the search range; the defaults (0.95 D, memory 3, 2 D), the frames, the
cumulative stage shift, the visibility and wall conditions of the second pass at their exact bounds, its log
line, and the adaptive search of dense clusters are pinned on sparse hand-made beads."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tapjump.tracking.geometry import Geometry
from tapjump.tracking.link import link_taps, register_shift, stitch_jumps
from tapjump.tracking.refine import model_image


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


# ---------------------------------------------------------------------------------------------------------------
# register_shift on images shifted in Fourier space (odd sizes: the shifted image is real and periodic), where
# the phase correlation is, per axis, the Dirichlet kernel K(t) = sin(pi t) / (n sin(pi t / n)) around the shift


VOX3 = (1.5, 2.0, 2.5)


def _fourier_shift(a, s):
    f = np.fft.fftn(a)
    for ax, (n, si) in enumerate(zip(a.shape, s)):
        shape = [1] * a.ndim
        shape[ax] = n
        f = f * np.exp(-2j * np.pi * np.fft.fftfreq(n) * si).reshape(shape)
    return np.fft.ifftn(f).real


def _dirichlet(t, n):
    t = np.asarray(t, float)
    return np.where(np.abs(t) < 1e-12, 1.0, np.sin(np.pi * t) / (n * np.sin(np.pi * t / n) + 1e-300))


def _parabola_estimate(s, n):
    """Where the parabola through the correlation at the integer peak p and p -+ 1 puts the shift."""
    p = int(np.round(s))
    v0, v1, v2 = _dirichlet([p - 1 - s, p - s, p + 1 - s], n)
    return p + 0.5 * (v0 - v2) / (v0 - 2 * v1 + v2)


def test_register_shift_sub_voxel_estimate_is_the_parabola_through_the_peak():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(9, 27, 25))
    s = (0.3, -0.4, 1.2)
    got = register_shift(a, _fourier_shift(a, s), VOX3) / np.array(VOX3)
    want = [_parabola_estimate(si, n) for si, n in zip(s, a.shape)]
    np.testing.assert_allclose(got, want, atol=1e-5)
    # the estimate does not depend on the contrast of the images (phase correlation)
    for scale in (1e-7, 1e3):
        np.testing.assert_allclose(register_shift(scale * a, scale * _fourier_shift(a, s), VOX3) / np.array(VOX3),
                                   want, atol=1e-5)


def test_register_shift_refines_every_axis_of_three_voxels_or_more():
    """Axes of 1 or 2 voxels cannot be refined (no parabola), the others are, whichever axis comes first;
    a 2D image takes the last two voxel sizes."""
    rng = np.random.default_rng(1)
    for shape in [(3, 27, 25), (1, 27, 25), (2, 27, 25)]:
        a = rng.normal(size=shape)
        s = (0.3 if shape[0] == 3 else 0.0, 0.2, -0.4)
        got = register_shift(a, _fourier_shift(a, s), VOX3) / np.array(VOX3)
        want = [_parabola_estimate(si, n) if n >= 3 else 0.0 for si, n in zip(s, shape)]
        np.testing.assert_allclose(got, want, atol=1e-5)
    a = rng.normal(size=(27, 25))
    got = register_shift(a, _fourier_shift(a, (0.2, -0.4)), VOX3)
    np.testing.assert_allclose(got / np.array(VOX3[1:]), [_parabola_estimate(0.2, 27), _parabola_estimate(-0.4, 25)],
                               atol=1e-5)


def test_register_shift_unbounded_search_covers_half_the_image():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(9, 27, 25))
    b = _fourier_shift(a, (0.0, -11.0, 10.0))       # beyond a third of the axis, within half of it
    for bound in (None, 1e9):
        np.testing.assert_allclose(register_shift(a, b, VOX3, max_shift_um=bound) / np.array(VOX3), [0, -11, 10],
                                   atol=1e-6)


def test_register_shift_bounded_search_stops_at_the_bound():
    """True x shift 3.6 or 3.9 voxels, searched within 3 voxels (7.5 um / 2.5 um): the peak of the box is at its
    edge, 3.  At 3.6 the correlation is concave there and rising (the parabola's vertex lies beyond the edge): the
    estimate is clipped to half a voxel past it, 3.5.  At 3.9 it is convex there (no maximum): no refinement."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(9, 27, 25))
    n = 25
    for s, want in ((3.6, 3.5), (-3.6, -3.5), (3.9, 3.0)):
        v = _dirichlet([2 - abs(s), 3 - abs(s), 4 - abs(s)], n)
        curv = v[0] - 2 * v[1] + v[2]
        assert v[2] > v[1] and (curv < 0) == (abs(want) == 3.5)       # the premise, from the kernel
        if curv < 0:
            assert 0.5 * (v[0] - v[2]) / curv > 0.5                    # the vertex lies beyond the clip
        got = register_shift(a, _fourier_shift(a, (0.0, 0.0, s)), VOX3, max_shift_um=7.5) / np.array(VOX3)
        np.testing.assert_allclose(got, [0.0, 0.0, want], atol=1e-6)
        assert got[2] == pytest.approx(want, abs=1e-12)


def test_register_shift_of_featureless_images_and_axes():
    """No structure along z (the same slice four times): y and x are still found, without a floating-point error
    (the correlation is flat along z); blank or constant images have no peak and give no shift."""
    rng = np.random.default_rng(4)
    a = np.repeat(rng.normal(size=(1, 27, 25)), 4, axis=0)
    got = register_shift(a, _fourier_shift(a, (0.0, 0.2, -0.4)), VOX3) / np.array(VOX3)
    np.testing.assert_allclose(got[1:], [_parabola_estimate(0.2, 27), _parabola_estimate(-0.4, 25)], atol=1e-5)
    assert np.isfinite(got[0]) and got[0] == round(got[0])
    assert register_shift(np.zeros((9, 27, 25)), np.zeros((9, 27, 25)), VOX3).tolist() == [0.0, 0.0, 0.0]
    flat = np.full((9, 27, 25), 0.7)
    assert register_shift(flat, flat, VOX3, max_shift_um=100.0).tolist() == [0.0, 0.0, 0.0]


def test_register_shift_refuses_mismatched_images_or_spectra():
    from tapjump.tracking.link import phase_spectrum

    prev, cur = np.zeros((4, 8, 8)), np.ones((4, 8, 12))
    with pytest.raises(ValueError, match="images differ in shape"):
        register_shift(prev, cur, (1, 1, 1), spectra=(phase_spectrum(prev), None))
    with pytest.raises(ValueError, match="spectra differ in shape"):
        register_shift(None, cur, (1, 1, 1), spectra=(phase_spectrum(prev), None))


# ---------------------------------------------------------------------------------------------------------------
# link_taps on sparse beads (4 D apart), positions and shifts in whole micrometres (all differences exact)


def _sparse(n_taps, moves=None, absent=None, taps=None, n_side=3):
    """Beads on an n x n x 2 grid of spacing 4 D; ``moves`` {tap: {bead: (dz, dy, dx) um}} from that tap on;
    ``absent`` {bead: taps without it}."""
    sites = [(k, j, i) for k in range(2) for j in range(n_side) for i in range(n_side)]
    base = np.array(sites, np.int64) * 2400 + 1000
    rows = []
    off = np.zeros_like(base)
    for t in range(n_taps):
        for b, d in (moves or {}).get(t, {}).items():
            off[b] += np.asarray(d, np.int64)
        for b, (z, y, x) in enumerate(base + off):
            if t in (absent or {}).get(b, ()):
                continue
            rows.append({"tap": (taps or list(range(n_taps)))[t], "z_um": z, "y_um": y, "x_um": x, "truth": b})
    return pd.DataFrame(rows)


def _ids(linked, bead):
    return linked.loc[linked["truth"] == bead, "particle"].nunique()


def _consistent(linked):
    return bool((linked.groupby("particle")["truth"].nunique() == 1).all())


def test_link_defaults_search_range_memory_and_jump_reach():
    """0.94 D is linked and 0.96 D is not (search range 0.95 D); a bead missing 3 taps keeps its id, missing 4 it
    does not (memory 3); with the second pass, 0.96 D and 1.99 D are joined and 2.01 D is not (jump_search_D
    2), and the bead missing 4 taps is not (the pass looks memory + 1 taps ahead)."""
    moves = {2: {0: (0, 564, 0), 1: (0, 0, 576), 2: (1194, 0, 0), 3: (0, -1206, 0)}}
    beads = _sparse(8, moves, absent={4: (1, 2, 3), 5: (1, 2, 3, 4)})
    plain = link_taps(beads.assign(z_um=beads["z_um"].astype(float)), diameter_um=D, jump_search_D=0.95)
    assert [_ids(plain, b) for b in range(6)] == [1, 2, 2, 2, 1, 2]
    assert plain["particle"].dtype == np.int64 and _consistent(plain)
    joined = link_taps(beads, diameter_um=D)
    assert [_ids(joined, b) for b in range(6)] == [1, 1, 1, 2, 1, 2]
    assert joined["particle"].dtype == np.int64 and _consistent(joined)
    assert joined["particle"].nunique() == 18 + 2


def test_link_frames_index_the_taps_and_memory_is_passed_on():
    beads = _sparse(4, absent={0: (1,)}, taps=[2, 5, 9, 14])
    out = link_taps(beads, diameter_um=D, memory=0, jump_search_D=0.95)
    assert dict(zip(out["tap"], out["frame"])) == {2: 0, 5: 1, 9: 2, 14: 3}
    assert _ids(out, 0) == 2 and out["particle"].nunique() == 19
    assert list(out.columns) == list(beads.columns) + ["frame", "particle"]


def test_link_removes_the_cumulative_stage_shift():
    """The stage moves by (1100, -1000, 900) um at taps 1 and 2 and not at tap 3 (no row for it), and the
    table carries an unused tap 7; its rows come in any order.  Bead 0 drops exactly 2 D at tap 3: joined
    (the reach is inclusive), which it would not be were the missing tap's shift taken as anything but 0."""
    beads = _sparse(5, {3: {0: (-1200, 0, 0)}})
    stage = np.array([[0, 0, 0], [1100, -1000, 900], [1100, -1000, 900], [0, 0, 0], [-300, 200, 100]])
    cum = np.cumsum(stage, axis=0)
    for ax, c in zip(("z_um", "y_um", "x_um"), cum.T):
        beads[ax] = beads[ax] + c[beads["tap"].to_numpy()]
    shifts = pd.DataFrame({"tap": [4, 1, 7, 2, 0], "shift_z_um": [-300.0, 1100, 5, 1100, 0],
                           "shift_y_um": [200.0, -1000, 5, -1000, 0], "shift_x_um": [100.0, 900, 5, 900, 0]})
    out = link_taps(beads, diameter_um=D, shifts=shifts)
    assert out["particle"].nunique() == 18 and _consistent(out)
    assert out[["z_um", "y_um", "x_um"]].equals(beads[["z_um", "y_um", "x_um"]])   # positions as given
    assert _ids(link_taps(beads, diameter_um=D, shifts=shifts, jump_search_D=1.9), 0) == 2
    # without the shifts nothing links across a tap where the stage moved
    assert link_taps(beads, diameter_um=D)["particle"].nunique() > 18


def test_link_joins_only_visible_ends_inside_the_wall(caplog):
    """Bead 0 jumps 1.5 D inwards at tap 2.  Joined where its rows are visible (>= 0.9) and its end lies more
    than 0.6 D inside the wall's radius (0.1 D clear of touching it); the second pass logs what it joined."""
    import logging

    from tapjump.tracking.detect import Container

    beads = _sparse(4, {2: {0: (0, 0, 900)}})
    end = beads[(beads.truth == 0) & (beads.tap == 1)].iloc[0]
    ay, ax = float(end.y_um), float(end.x_um) + 5640.0     # the end exactly 5640 um = 10 D - 0.6 D from the axis
    on_edge, inside = Container((ay, ax), 20 * D), Container((ay, ax - 1.0), 20 * D)

    def n_ids(visible=None, container=None):
        b = beads if visible is None else beads.assign(visible=np.where(beads.truth == 0, visible, 1.0))
        return _ids(link_taps(b, diameter_um=D, container=container), 0)

    with caplog.at_level(logging.INFO, logger="tapjump.tracking.link"):
        assert n_ids() == 1
    assert [r.getMessage() for r in caplog.records if r.name == "tapjump.tracking.link"] == \
        ["joined 1 trajectories broken by jumps longer than 0.95 D"]
    assert n_ids(visible=0.9) == 1 and n_ids(visible=0.89) == 2
    assert n_ids(container=inside) == 1 and n_ids(container=on_edge) == 2
    assert n_ids(visible=0.5, container=inside) == 2 and n_ids(visible=1.0, container=inside) == 1
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="tapjump.tracking.link"):
        link_taps(beads, diameter_um=D, container=on_edge)
    assert not [r for r in caplog.records if r.name == "tapjump.tracking.link"]


def test_the_wall_test_moves_with_the_stage():
    """The jump above with the stage moved -180 um in x from tap 1 on: the wall found in the first tap is
    compared with the registered positions, so the verdicts are the still stage's (the raw positions would
    put the end 180 um nearer the wall and refuse it)."""
    from tapjump.tracking.detect import Container

    beads = _sparse(4, {2: {0: (0, 0, 900)}})
    end = beads[(beads.truth == 0) & (beads.tap == 1)].iloc[0]
    ay, ax = float(end.y_um), float(end.x_um) + 5640.0
    on_edge, inside = Container((ay, ax), 20 * D), Container((ay, ax - 1.0), 20 * D)
    moved = beads.copy()
    moved.loc[moved.tap >= 1, "x_um"] -= 180.0
    shifts = pd.DataFrame({"tap": [1], "shift_z_um": [0.0], "shift_y_um": [0.0], "shift_x_um": [-180.0]})
    assert _ids(link_taps(moved, diameter_um=D, shifts=shifts, container=inside), 0) == 1
    assert _ids(link_taps(moved, diameter_um=D, shifts=shifts, container=on_edge), 0) == 2


def test_the_wall_test_reads_y_and_x_each_from_its_own_column():
    """The wall lies along +y of the jump's end (the axis 5640 um = 10 D - 0.6 D away in y, the same x), the
    scene moved 300 um in x so that the end's y and x differ: refused on the edge, joined 1 um inside."""
    from tapjump.tracking.detect import Container

    beads = _sparse(4, {2: {0: (0, 900, 0)}})
    beads["x_um"] = beads["x_um"] + 300.0
    end = beads[(beads.truth == 0) & (beads.tap == 1)].iloc[0]
    assert abs(float(end.y_um) - float(end.x_um)) > 100.0
    ay, ax = float(end.y_um) + 5640.0, float(end.x_um)
    assert _ids(link_taps(beads, diameter_um=D, container=Container((ay - 1.0, ax), 20 * D)), 0) == 1
    assert _ids(link_taps(beads, diameter_um=D, container=Container((ay, ax), 20 * D)), 0) == 2


def test_link_reads_columns_of_any_dtype():
    """Object columns (a table assembled from mixed records) are read as numbers: positions, visibility and
    shifts; the answer is the float table's."""
    from tapjump.tracking.detect import Container

    beads = _sparse(4, {2: {0: (0, 0, 900)}}).astype({"z_um": float, "y_um": float, "x_um": float})
    beads["visible"] = 1.0
    shifts = pd.DataFrame({"tap": [1, 2], "shift_z_um": [0.0, 0.0], "shift_y_um": [0.0, 0.0],
                           "shift_x_um": [0.0, 0.0]})
    wall = Container((4000.0, 4000.0), 40 * D)
    want = link_taps(beads, diameter_um=D, shifts=shifts, container=wall)
    got = link_taps(beads.astype(object), diameter_um=D, shifts=shifts.astype(object), container=wall)
    assert list(got["particle"]) == list(want["particle"]) and want["particle"].nunique() == 18


def _dense_plane(spacing_D, n=6, taps=3, seed=0):
    rng = np.random.default_rng(seed)
    g = np.array([(0.0, j * spacing_D * D, i * spacing_D * D) for j in range(n) for i in range(n)])
    rows = []
    for t in range(taps):
        p = g + rng.normal(0, 0.003 * D, g.shape) * np.array([0, 1, 1])
        rows += [{"tap": t, "z_um": z, "y_um": y, "x_um": x, "truth": b} for b, (z, y, x) in enumerate(p)]
    return pd.DataFrame(rows)


def test_link_shrinks_the_search_in_dense_clusters_down_to_a_twentieth_of_a_diameter():
    """Beads 0.2 D apart: every bead is within 0.95 D of dozens; the range shrinks where it must and the
    beads keep their ids.  At 0.04 D apart even 0.05 D is too wide: trackpy gives up."""
    import trackpy as tp

    out = link_taps(_dense_plane(0.2), diameter_um=D)
    assert out["particle"].nunique() == 36 and _consistent(out)
    # where the range shrank, a 0.5 D step is beyond it: the second pass joins the pieces, and only it (it is
    # off when jump_search_D is the search range)
    beads = _dense_plane(0.2)
    beads.loc[(beads.truth == 14) & (beads.tap >= 1), "z_um"] += 0.5 * D
    assert _ids(link_taps(beads, diameter_um=D, jump_search_D=0.95), 14) == 2
    out = link_taps(beads, diameter_um=D)
    assert _ids(out, 14) == 1 and out["particle"].nunique() == 36 and _consistent(out)
    with pytest.raises(tp.linking.SubnetOversizeException):
        link_taps(_dense_plane(0.04), diameter_um=D)
