"""Stage 4 pieces with answers known by hand or from plain references: the steps between consecutive
frames (_steps), the joining of trajectories broken by long jumps (stitch_jumps: ends and starts, the
memory window, the reach, eligibility, closest pairs first, chains; and a pure-Python greedy reference on
random tracks), the FFT-friendly crop (_fast_shape against 5-smooth numbers, _central) and the spectrum
the registration correlates (phase_spectrum against numpy)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tapjump.tracking.link import _central, _fast_shape, _steps, phase_spectrum, stitch_jumps

D = 600.0


# ---------------------------------------------------------------------------------------------------------------
# _steps


def test_steps_pair_consecutive_frames_of_each_particle():
    """Particle 7 is seen in frames 0, 1, 2 and 4 (a gap: no step 2 -> 4); particle 3 in 1 and 2; particle 5
    once.  Taps 10, 11, 12, 15, 16 are frames 0-4; a step is reported at the tap of its second image."""
    rows = [  # tap, frame, particle, x, y, z
        (12, 2, 7, 2.0, 20.0, 200.0), (10, 0, 7, 0.0, 0.0, 0.0), (11, 1, 3, 5.0, 6.0, 7.0),
        (11, 1, 7, 1.0, 10.0, 100.0), (16, 4, 7, 4.0, 40.0, 400.0), (12, 2, 3, 4.5, 7.0, 9.5),
        (15, 3, 5, 9.0, 9.0, 9.0),
    ]
    traj = pd.DataFrame(rows, columns=["tap", "frame", "particle", "x_um", "y_um", "z_um"])
    st = _steps(traj)
    assert list(st.columns) == ["tap", "particle", "x_before_um", "y_before_um", "z_before_um", "x_um", "y_um",
                                "z_um", "dx_um", "dy_um", "dz_um"]
    want = pd.DataFrame([
        (12, 3, 5.0, 6.0, 7.0, 4.5, 7.0, 9.5, -0.5, 1.0, 2.5),
        (11, 7, 0.0, 0.0, 0.0, 1.0, 10.0, 100.0, 1.0, 10.0, 100.0),
        (12, 7, 1.0, 10.0, 100.0, 2.0, 20.0, 200.0, 1.0, 10.0, 100.0),
    ], columns=st.columns)
    pd.testing.assert_frame_equal(st.reset_index(drop=True), want, check_dtype=False)


def test_steps_of_an_unlinked_table_are_empty():
    traj = pd.DataFrame({"tap": [0, 1], "frame": [0, 1], "particle": [1, 2], "x_um": [0.0, 0.0],
                         "y_um": [0.0, 0.0], "z_um": [0.0, 0.0]})
    assert _steps(traj).empty


# ---------------------------------------------------------------------------------------------------------------
# stitch_jumps by hand


def _stitch(frame, particle, z, eligible=None, max_D=2.0, memory=0):
    pos = np.c_[np.asarray(z, float), np.zeros(len(z)), np.zeros(len(z))]
    return list(stitch_jumps(np.asarray(frame), np.asarray(particle), pos, eligible, diameter_um=D, max_D=max_D,
                             memory=memory))


def test_stitch_reach_is_inclusive_and_in_diameters():
    # track 1 ends at frame 0 at z = 0; track 2 starts at frame 1 exactly 2 D away; track 3 stays put
    frame, particle = [0, 1, 0, 1], [1, 2, 3, 3]
    assert _stitch(frame, particle, [0.0, 1200.0, 5000.0, 5000.0]) == [1, 1, 3, 3]
    assert _stitch(frame, particle, [0.0, 1200.5, 5000.0, 5000.0]) == [1, 2, 3, 3]
    assert _stitch(frame, particle, [0.0, 1200.0, 5000.0, 5000.0], max_D=1.5) == [1, 2, 3, 3]


def test_stitch_memory_window_is_memory_plus_one_frames():
    # track 1 ends at frame 0; track 2 starts ``gap`` frames later; track 3 spans every frame
    def run(gap, memory):
        frame = [0, gap] + list(range(gap + 1))
        particle = [1, 2] + [3] * (gap + 1)
        z = [0.0, 700.0] + [9000.0] * (gap + 1)
        return _stitch(frame, particle, z, memory=memory)[:2]

    assert run(1, 0) == [1, 1]
    assert run(2, 0) == [1, 2]
    assert run(4, 3) == [1, 1]          # a gap of memory + 1 frames is joined
    assert run(5, 3) == [1, 2]          # one more is not


def test_stitch_never_joins_tracks_that_overlap():
    # track 1 ends at frame 1; track 2 starts at frame 1 (two beads in the same image), 700 um away
    assert _stitch([0, 1, 1, 2], [1, 1, 2, 2], [0.0, 0.0, 700.0, 700.0], memory=2) == [1, 1, 2, 2]
    # a track that ends in the last frame or starts in the first is complete there
    assert _stitch([0, 1, 0, 1], [1, 1, 2, 2], [0.0, 0.0, 700.0, 700.0], memory=2) == [1, 1, 2, 2]


def test_stitch_only_joins_eligible_ends_and_starts():
    frame, particle, z = [0, 0, 1, 1, 2, 2], [1, 5, 2, 5, 2, 5], [0.0, 8000.0, 700.0, 8000.0, 700.0, 8000.0]
    assert _stitch(frame, particle, z) == [1, 5, 1, 5, 1, 5]
    ok = np.ones(6, bool)
    assert _stitch(frame, particle, z, eligible=ok) == [1, 5, 1, 5, 1, 5]
    assert _stitch(frame, particle, z, eligible=np.array([0, 1, 1, 1, 1, 1], bool)) == [1, 5, 2, 5, 2, 5]  # end
    assert _stitch(frame, particle, z, eligible=np.array([1, 1, 0, 1, 1, 1], bool)) == [1, 5, 2, 5, 2, 5]  # start
    # only the end and the start rows count: the later rows of the new track may be ineligible
    assert _stitch(frame, particle, z, eligible=np.array([1, 1, 1, 1, 0, 1], bool)) == [1, 5, 1, 5, 1, 5]


def test_stitch_takes_each_end_and_each_start_once_closest_first():
    # one end (track 1), two starts at frame 1: 300 um (track 2) and 500 um (track 3): only the closest joins
    assert _stitch([0, 1, 1], [1, 2, 3], [0.0, 300.0, -500.0]) == [1, 1, 3]
    # two ends, one start: the closer end (track 4, 200 um) gets it
    assert _stitch([0, 0, 1], [3, 4, 9], [0.0, 900.0, 700.0]) == [3, 4, 4]


def test_stitch_ends_and_starts_of_any_track_id():
    """The end may be the track with the highest id and the start the one with the lowest."""
    assert _stitch([0, 1], [9, 2], [0.0, 700.0]) == [9, 9]
    assert _stitch([1, 0, 1, 0], [9, 9, 2, 5], [0.0, 0.0, 5000.0, 5700.0]) == [9, 9, 5, 5]


def test_stitch_goes_on_past_a_start_with_no_end_before_it():
    """Track 2 starts at frame 1 with no track ended before it; track 3 starts at frame 3 next to where track 1
    ended at frame 2, and is joined to it."""
    frame = [0, 1, 2, 1, 2, 3, 3]
    particle = [1, 1, 1, 2, 2, 2, 3]
    z = [0.0, 0.0, 0.0, 9000.0, 9000.0, 9000.0, 700.0]
    assert _stitch(frame, particle, z) == [1, 1, 1, 2, 2, 2, 1]


def test_stitch_eligibility_may_be_given_as_zeros_and_ones():
    frame, particle, z = [0, 0, 1, 1, 2, 2], [1, 5, 2, 5, 2, 5], [0.0, 8000.0, 700.0, 8000.0, 700.0, 8000.0]
    assert _stitch(frame, particle, z, eligible=[0, 1, 1, 1, 1, 1]) == [1, 5, 2, 5, 2, 5]
    assert _stitch(frame, particle, z, eligible=[1, 1, 1, 1, 0, 1]) == [1, 5, 1, 5, 1, 5]


def test_stitch_follows_chains_and_keeps_the_input():
    frame = np.array([2, 0, 1, 3])
    particle = np.array([8, 6, 7, 9], np.int64)
    z = np.array([1400.0, 0.0, 700.0, 2100.0])
    pos = np.c_[z, np.zeros(4), np.zeros(4)]
    out = stitch_jumps(frame, particle, pos, None, diameter_um=D, max_D=2.0, memory=0)
    assert out.dtype == np.int64 and list(out) == [6, 6, 6, 6]
    assert list(particle) == [8, 6, 7, 9]
    # nothing to join (empty input, no end, nothing in reach): the ids come back as a new array
    for fr, p, zz in (([], [], []), ([0, 1], [4, 4], [0.0, 1.0]), ([0, 1], [4, 5], [0.0, 5000.0])):
        part = np.array(p, np.int64)
        got = stitch_jumps(np.array(fr, np.int64), part, np.c_[zz, np.zeros(len(zz)), np.zeros(len(zz))].reshape(-1, 3),
                           None, diameter_um=D, max_D=2.0, memory=1)
        assert list(got) == p and got is not part and not np.shares_memory(got, part)


# ---------------------------------------------------------------------------------------------------------------
# stitch_jumps against a pure-Python greedy reference


def reference_stitch(frame, particle, pos, eligible, diameter_um, max_D, memory):
    rows = {}
    for i, p in enumerate(particle):
        rows.setdefault(int(p), []).append(i)
    first = {p: min(r, key=lambda i: frame[i]) for p, r in rows.items()}
    last = {p: max(r, key=lambda i: frame[i]) for p, r in rows.items()}
    fmin, fmax = min(frame), max(frame)
    ends = [i for i in last.values() if frame[i] < fmax and eligible[i]]
    starts = [i for i in first.values() if frame[i] > fmin and eligible[i]]
    pairs = []
    for e in ends:
        for s in starts:
            dist = float(np.sqrt(sum((pos[s][a] - pos[e][a]) ** 2 for a in range(3))))
            if 1 <= frame[s] - frame[e] <= memory + 1 and dist <= max_D * diameter_um:
                pairs.append((dist, e, s))
    parent, used_e, used_s = {}, set(), set()
    for _, e, s in sorted(pairs):
        if e not in used_e and s not in used_s:
            used_e.add(e)
            used_s.add(s)
            parent[int(particle[s])] = int(particle[e])
    out = []
    for p in particle:
        p = int(p)
        while p in parent:
            p = parent[p]
        out.append(p)
    return out


@pytest.mark.parametrize("seed,memory,max_D", [(0, 0, 2.0), (1, 2, 1.5), (2, 1, 3.0)])
def test_stitch_equals_a_greedy_reference_on_random_broken_tracks(seed, memory, max_D):
    """Forty beads over eight frames, each track cut into pieces at random frames and the pieces moved
    (as a jump would) and relabelled; some rows missing; some rows ineligible."""
    rng = np.random.default_rng(seed)
    frame, particle, pos = [], [], []
    nxt = 1000
    for _ in range(40):
        p = rng.uniform(0, 6000, 3)
        label = nxt
        nxt += 1
        for f in range(8):
            if rng.random() < 0.25:
                p = p + rng.normal(0, 1.0, 3) * D         # a long jump: the linker started a new track
                label = nxt
                nxt += 1
            if rng.random() < 0.1:
                continue                                  # not seen in this frame
            frame.append(f)
            particle.append(label)
            pos.append(p + rng.normal(0, 5.0, 3))
    frame, particle, pos = np.array(frame), np.array(particle), np.array(pos)
    order = rng.permutation(len(frame))
    frame, particle, pos = frame[order], particle[order], pos[order]
    eligible = rng.random(len(frame)) > 0.15
    got = stitch_jumps(frame, particle, pos, eligible, diameter_um=D, max_D=max_D, memory=memory)
    want = reference_stitch(frame, particle, pos, eligible, D, max_D, memory)
    assert list(got) == want
    assert len(set(want)) < len(set(particle.tolist()))       # something was joined
    # and with every row eligible (None)
    got = stitch_jumps(frame, particle, pos, None, diameter_um=D, max_D=max_D, memory=memory)
    assert list(got) == reference_stitch(frame, particle, pos, np.ones(len(frame), bool), D, max_D, memory)


# ---------------------------------------------------------------------------------------------------------------
# the crop the registration transforms, and its spectrum


def _five_smooth(m):
    for p in (2, 3, 5):
        while m % p == 0:
            m //= p
    return m == 1


def test_fast_shape_is_the_largest_five_smooth_size():
    """scipy's fast sizes for a real FFT are those whose prime factors are 2, 3 and 5: 166 -> 162 as the
    docstring says, but 86 -> 81 (the docstring's 84 = 2^2 3 7 is not one)."""
    sizes = list(range(1, 400))
    want = [max([m for m in range(1, n + 1) if _five_smooth(m)]) for n in sizes]
    assert list(_fast_shape(sizes)) == want
    assert _fast_shape((240, 166, 166)) == (240, 162, 162) and _fast_shape((86,)) == (81,)
    assert _fast_shape((7, 11, 13, 14)) == (6, 10, 12, 12)       # 7, 11, 13 and 14 are not fast for a real FFT
    assert _fast_shape((0, 1)) == (1, 1)
    assert all(type(m) is int for m in _fast_shape(np.array([9, 17])))


def test_central_takes_the_middle_block():
    a = np.arange(7 * 10 * 4).reshape(7, 10, 4)
    np.testing.assert_array_equal(_central(a, (4, 5, 4)), a[1:5, 2:7, 0:4])
    np.testing.assert_array_equal(_central(a, (7, 10, 4)), a)
    np.testing.assert_array_equal(_central(a, (1, 1, 1)), a[3:4, 4:5, 1:2])


def test_phase_spectrum_is_the_real_fft_of_the_mean_free_central_crop():
    rng = np.random.default_rng(0)
    img = rng.normal(3.0, 1.0, (9, 14, 13))
    got = phase_spectrum(img)
    crop = img[0:9, 1:13, 0:12].astype(np.float32)        # 9, 12, 12: the fast shape of 9, 14, 13, centred
    want = np.fft.rfftn(crop - crop.mean())
    assert got.shape == want.shape == (9, 12, 7) and got.dtype == np.complex64
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-4)
    assert abs(got[0, 0, 0]) < 1e-3                        # the mean is removed
