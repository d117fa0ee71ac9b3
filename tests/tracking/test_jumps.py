"""Stage 5 on planted displacements: relative jumps in quiet layers, absolute ones in flowing layers; the
thresholds at their exact values on a hand-made layer whose medians and means are exact (ratio > 10,
d_res > 0.15 D, d_D >= 0.25 D, trim <= 5 x median), the documented defaults, the layers of 1 D from the
lowest centre, the columns and the reason of every empty catalogue."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from tapjump.conventions import JUMP_COLUMNS
from tapjump.tracking.jumps import catalogue_jumps

D = 600.0


def _two_layers(rng, n_side=5):
    """A quiet bottom layer and a top layer that flows 0.12 D per tap (the free surface of an early tap)."""
    xy = np.array([(i * D, j * D) for i in range(n_side) for j in range(n_side)], float)
    before = np.vstack([np.c_[xy, np.full(len(xy), 0.5 * D)], np.c_[xy + 0.5 * D, np.full(len(xy), 1.4 * D)]])
    after = before + rng.normal(0, 0.003 * D / np.sqrt(3), before.shape)  # cage motion ~0.003 D
    top = np.arange(len(xy), 2 * len(xy))
    # the top layer flows: every bead there moves 0.08-0.16 D in its own direction
    u = rng.normal(size=(len(top), 3))
    after[top] += (rng.uniform(0.08, 0.16, len(top)) * D)[:, None] * u / np.linalg.norm(u, axis=1)[:, None]
    return before, after, top


def _table(before, after):
    rows = []
    for tap, pos in ((0, before), (1, after)):
        rows.append(pd.DataFrame({"tap": tap, "frame": tap, "particle": np.arange(len(pos)),
                                  "x_um": pos[:, 0], "y_um": pos[:, 1], "z_um": pos[:, 2]}))
    return pd.concat(rows, ignore_index=True)


def test_a_drop_of_a_third_of_a_bead_in_a_flowing_layer_is_a_jump():
    rng = np.random.default_rng(3)
    before, after, top = _two_layers(rng)
    big, medium = top[7], top[12]
    after[big] = before[big] + np.array([0.1, 0.05, -0.33]) * D     # 0.35 D: a jump by the shared definition
    after[medium] = before[medium] + np.array([0.0, 0.1, -0.16]) * D  # 0.19 D: ~1.5x its layer's mean
    cat, reason = catalogue_jumps(_table(before, after), diameter_um=D)
    assert reason == ""
    assert set(cat.particle) == {big}
    row = cat.iloc[0]
    assert row.d_D > 0.34 and row.downward and row.ratio < 10  # under the relative threshold: caught as >= 0.25 D


def test_a_small_jump_in_a_quiet_layer_is_caught_by_the_relative_criterion():
    rng = np.random.default_rng(4)
    before, after, top = _two_layers(rng)
    quiet = 6
    after[quiet] = before[quiet] + np.array([0.0, 0.12, -0.15]) * D   # 0.19 D: below 0.25 D, ~60x its layer
    cat, _ = catalogue_jumps(_table(before, after), diameter_um=D, cage_min_change=0)
    assert quiet in set(cat.particle)
    assert set(cat.particle) <= {quiet}  # the flowing layer's 0.08-0.16 D moves are not jumps


def test_the_absolute_threshold_sits_at_a_quarter_diameter():
    """In a flowing layer (the relative test cannot fire) 0.27 D is a jump and 0.22 D is not."""
    rng = np.random.default_rng(5)
    before, after, top = _two_layers(rng)
    above, below = top[3], top[17]
    after[above] = before[above] + np.array([0.0, 0.0, -0.27]) * D
    after[below] = before[below] + np.array([0.0, 0.0, -0.22]) * D
    for cage in (2, 100):     # 100: no cage can break, 0.25 D alone makes the jump
        cat, reason = catalogue_jumps(_table(before, after), diameter_um=D, cage_min_change=cage)
        assert reason == "" and set(cat.particle) == {above}
        row = cat.iloc[0]
        assert row.d_D == pytest.approx(0.27, abs=0.005) and row.ratio < 10


def _neighbour_changes(before, after, k):
    """Delaunay neighbours of bead k lost plus gained, from scipy directly (the reference)."""
    from scipy.spatial import Delaunay

    def nb(points):
        tri = Delaunay(points)
        indptr, indices = tri.vertex_neighbor_vertices
        return set(indices[indptr[k]:indptr[k + 1]].tolist())

    a, b = nb(before[:, ::-1]), nb(after[:, ::-1])
    return len(a - b), len(b - a)


def test_a_relative_candidate_below_a_quarter_diameter_needs_a_broken_cage():
    rng = np.random.default_rng(4)
    before, after, top = _two_layers(rng)
    quiet = 6
    after[quiet] = before[quiet] + np.array([0.0, 0.14, -0.17]) * D   # 0.22 D: ~70x its layer's mean
    table = _table(before, after)
    lost, gained = _neighbour_changes(before, after, quiet)
    assert lost + gained >= 2                          # this move changes the bead's cage
    cat, _ = catalogue_jumps(table, diameter_um=D)
    row = cat.set_index("particle").loc[quiet]
    assert (row.neighbours_lost, row.neighbours_gained) == (lost, gained)
    # the same move, asked for more cage change than it makes: a candidate, but no jump
    cat, reason = catalogue_jumps(table, diameter_um=D, cage_min_change=lost + gained + 1)
    assert quiet not in set(cat.particle)
    assert cat.empty and reason == "displacement candidates found, but none broke its cage"


# ---------------------------------------------------------------------------------------------------------------
# thresholds at their exact values, on a hand-made layer whose statistics are exact in floating point
#
# One layer of 17 beads (positions and steps multiples of 1/8 um, so every difference is exact).  Per tap the
# layer drifts by ``drift``; on top of it bead k moves by its residual: beads 1-12 by b along +-x, +-y, +-z
# (two each way), beads 13-16 and 0 not at all, unless the tap's ``subject`` says otherwise.  Per axis at most
# five of 17 residuals are non-zero, so the layer's median step is exactly the drift; the median residual
# length is b; the layer mean is the mean of the residual lengths up to 5 b.

_CAGE = {1: (b := np.eye(3))[0], 2: b[0], 3: -b[0], 4: -b[0], 5: b[1], 6: b[1], 7: -b[1], 8: -b[1],
         9: b[2], 10: b[2], 11: -b[2], 12: -b[2]}


def _exact_layer(taps):
    """``taps``: one (b, drift (x, y, z), {bead: residual (x, y, z)}) per tap after the first image."""
    rng = np.random.default_rng(0)
    sites = [(i, j) for i in range(5) for j in range(4)][:17]
    pos = np.array([(i * D, j * D, 300.0) for i, j in sites]) + rng.integers(-320, 320, (17, 3)) / 8.0
    rows = [pos.copy()]
    for b_um, drift, subject in taps:
        res = np.zeros((17, 3))
        for k, u in _CAGE.items():
            res[k] = b_um * u
        for k, r in subject.items():
            res[k] = r
        pos = pos + np.asarray(drift, float) + res
        rows.append(pos.copy())
    return pd.concat([pd.DataFrame({"tap": t, "frame": t, "particle": np.arange(17), "x_um": p[:, 0],
                                    "y_um": p[:, 1], "z_um": p[:, 2]}) for t, p in enumerate(rows)],
                     ignore_index=True)


_SCENARIOS = [
    (16.0, (0.0, 8.0, -4.0), {0: (120.0, 0.0, 0.0)}),   # tap 1: ratio exactly 10 (120 / 12), 0.2 D: no candidate
    (16.0, (0.0, 8.0, 0.0), {0: (123.0, 0.0, 0.0)}),    # tap 2: ratio 10.25, level (dz = 0): a candidate
    (8.0, (0.0, 0.0, 0.0), {0: (0.0, -90.0, 0.0)}),     # tap 3: ratio 15 but exactly 0.15 D: no candidate
    (8.0, (0.0, 0.0, 0.0), {0: (0.0, -90.5, 0.0)}),     # tap 4: ratio 15.08, just above 0.15 D: a candidate
    (32.0, (0.0, 0.0, -6.0), {0: (0.0, 0.0, -144.0)}),  # tap 5: exactly 0.25 D, ratio 4.6: a jump by the 0.25 D rule
    # tap 6: bead 13 moves exactly 5 b (80) and stays in the layer mean; bead 14 drops 0.25 D (90 in the frame
    # of its layer, which sinks by 60) and is left out of it: mean (12 x 16 + 80) / 16 = 17
    (16.0, (0.0, 0.0, -60.0), {13: (80.0, 0.0, 0.0), 14: (0.0, 0.0, -90.0)}),
]


def test_the_thresholds_at_their_exact_values():
    """ratio > jump_ratio (10) and d_res > jump_min_D (0.15 D) strictly; d_D >= 0.25 D; trim <= 5 x median."""
    table = _exact_layer(_SCENARIOS)
    cat, reason = catalogue_jumps(table, diameter_um=D, cage_min_change=0)   # every candidate is a jump
    assert reason == ""
    assert sorted(zip(cat["tap"], cat["particle"])) == [(2, 0), (4, 0), (5, 0), (6, 14)]
    rows = {int(t): r for t, r in zip(cat["tap"], cat.itertuples())}
    assert rows[2].ratio == 10.25 and rows[2].layer_mean_d_um == 12.0
    assert rows[4].ratio == 90.5 / 6.0 and rows[4].layer_mean_d_um == 6.0
    # the score of each: ratio * (1 + 0.1 x neighbour changes); it decides the order above
    for r in rows.values():
        assert r.score == pytest.approx(r.ratio * (1 + 0.1 * (r.neighbours_lost + r.neighbours_gained)), rel=1e-12)
    assert list(cat["score"]) == sorted(cat["score"], reverse=True)       # highest score first
    assert rows[5].d_D == 0.25 and rows[5].d_um == 150.0 and rows[5].layer_mean_d_um == (12 * 32.0 + 144.0) / 17
    assert rows[5].ratio == 144.0 / ((12 * 32.0 + 144.0) / 17)
    assert rows[6].d_D == 0.25 and rows[6].layer_mean_d_um == 17.0 and rows[6].ratio == 90.0 / 17.0
    # raw step, before and after, and the level jump is not downward
    assert (rows[2].dx_um, rows[2].dy_um, rows[2].dz_um) == (123.0, 8.0, 0.0) and not rows[2].downward
    assert rows[2].d_um == math.hypot(123.0, 8.0) and rows[2].d_D == math.hypot(123.0, 8.0) / D
    assert rows[5].downward and rows[6].downward and rows[6].dz_um == -150.0
    before = table[(table.tap == 1) & (table.particle == 0)].iloc[0]
    after = table[(table.tap == 2) & (table.particle == 0)].iloc[0]
    assert (rows[2].x_before_um, rows[2].y_before_um, rows[2].z_before_um) == (before.x_um, before.y_um, before.z_um)
    assert (rows[2].x_um, rows[2].y_um, rows[2].z_um) == (after.x_um, after.y_um, after.z_um)
    assert set(cat["layer"]) == {0}
    # no cage can break: only the steps of 0.25 D or more are jumps
    cat, reason = catalogue_jumps(table, diameter_um=D, cage_min_change=100)
    assert reason == "" and sorted(zip(cat["tap"], cat["particle"])) == [(5, 0), (6, 14)]


def test_the_default_thresholds_are_the_documented_ones():
    """jump_ratio 10 (not 11), trim 5 (not 6), layer 1 D: the defaults and the explicit documented values agree."""
    table = _exact_layer(_SCENARIOS)
    explicit = {"jump_ratio": 10.0, "jump_min_D": 0.15, "layer_D": 1.0, "trim": 5.0}
    a, _ = catalogue_jumps(table, diameter_um=D, cage_min_change=0)
    b, _ = catalogue_jumps(table, diameter_um=D, cage_min_change=0, **explicit)
    pd.testing.assert_frame_equal(a, b)
    # the ratio-10.25 step is a candidate at 10 but not at 10.5; trimming at 6 x median keeps bead 14's 90
    c, _ = catalogue_jumps(table, diameter_um=D, cage_min_change=0, jump_ratio=10.5)
    assert (2, 0) not in set(zip(c["tap"], c["particle"]))
    c, _ = catalogue_jumps(table, diameter_um=D, cage_min_change=0, trim=6.0)
    assert c.set_index("tap").loc[6, "layer_mean_d_um"] == (12 * 16.0 + 80.0 + 90.0) / 17


def test_layers_are_one_diameter_thick_from_the_lowest_centre():
    """A second layer of the same beads one diameter up, sinking by 0.2 D as a whole while one bead moves
    123 um sideways: in its own layer that bead is a jump (ratio 10.25), the sinking is no jump."""
    lower = _exact_layer(_SCENARIOS[1:2])
    upper = lower.copy()
    upper["particle"] += 100
    upper["z_um"] += D + 40.0          # every upper bead at least 1 D above the lowest centre of the table
    upper.loc[upper.tap == 1, "z_um"] -= 120.0
    table = pd.concat([lower, upper], ignore_index=True)
    cat, _ = catalogue_jumps(table, diameter_um=D, cage_min_change=0)
    assert list(zip(cat["particle"], cat["layer"])) in ([(0, 0), (100, 1)], [(100, 1), (0, 0)])
    assert (cat["ratio"] == 10.25).all() and cat["layer"].dtype == np.int64
    # layers of 2 D: one layer, half of it sinking, with a median z step of -60 um; every residual is ~60 um
    # and bead 0's 123 um is no candidate; bead 100 (raw 172 um) still is one by the 0.25 D rule
    cat, _ = catalogue_jumps(table, diameter_um=D, cage_min_change=0, layer_D=2.0)
    assert list(zip(cat["particle"], cat["layer"])) == [(100, 0)] and cat["ratio"].iloc[0] < 10


# ---------------------------------------------------------------------------------------------------------------
# why a catalogue is empty


def test_empty_catalogues_say_why():
    cols = JUMP_COLUMNS
    cat, reason = catalogue_jumps(pd.DataFrame(columns=["tap", "frame", "particle", "x_um", "y_um", "z_um"]),
                                  diameter_um=D)
    assert reason == "no beads found" and list(cat.columns) == cols and cat.empty
    one = pd.DataFrame({"tap": [3], "frame": [0], "particle": [1], "x_um": [0.0], "y_um": [0.0], "z_um": [0.0]})
    cat, reason = catalogue_jumps(one, diameter_um=D)
    assert reason == "only one tap: a jump compares two consecutive images" and list(cat.columns) == cols
    cat, reason = catalogue_jumps(pd.concat([one] * 3, ignore_index=True), diameter_um=D)
    assert reason == "only one tap: a jump compares two consecutive images"
    # two taps, but no bead in both (or only across a gap of two frames)
    two = pd.concat([one, one.assign(tap=4, frame=1, particle=2)], ignore_index=True)
    cat, reason = catalogue_jumps(two, diameter_um=D)
    assert reason == "no bead was linked across two consecutive taps" and list(cat.columns) == cols and cat.empty
    gap = pd.concat([one, one.assign(tap=5, frame=2)], ignore_index=True)
    assert catalogue_jumps(gap, diameter_um=D)[1] == "no bead was linked across two consecutive taps"
    # linked, but nothing moved enough: the message names the thresholds used
    quiet = _exact_layer([(16.0, (0.0, 8.0, -4.0), {})])
    cat, reason = catalogue_jumps(quiet, diameter_um=D)
    assert reason == "no displacement above 10 x its layer mean and 0.15 D, nor of 0.25 D or more"
    assert list(cat.columns) == cols and cat.empty
    _, reason = catalogue_jumps(quiet, diameter_um=D, jump_ratio=12.5, jump_min_D=0.2)
    assert reason == "no displacement above 12.5 x its layer mean and 0.2 D, nor of 0.25 D or more"
    cat, reason = catalogue_jumps(_exact_layer(_SCENARIOS[1:2]), diameter_um=D, cage_min_change=100)
    assert reason == "displacement candidates found, but none broke its cage" and list(cat.columns) == cols
