"""Stage 5 on planted displacements: relative jumps in quiet layers, absolute ones in flowing layers."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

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
