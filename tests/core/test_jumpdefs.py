"""The jump definitions of tapjump.jumpdefs on hand-made displacements with known answers."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tapjump.jumpdefs import (DEFINITIONS, PAPER_JUMP, JumpDefinition, classify, count_per_tap, definitions_table,
                              regions)


def test_each_condition_of_a_definition_on_its_boundary():
    d = JumpDefinition("x", 0.25)
    #                      at the threshold, below, upward, sideways-but-down
    assert d.mask([0.25, 0.2499, 0.3, 0.3], [-0.01, -0.2, 0.1, -0.01], ["any"] * 4).tolist() == \
        [True, False, False, True]
    down = JumpDefinition("x", 0.25, mostly_down=True)
    # d = 0.5: |dz| = 0.36 > horizontal 0.347, |dz| = 0.35 < horizontal 0.357
    assert down.mask([0.5, 0.5], [-0.36, -0.35], ["any", "any"]).tolist() == [True, False]
    drop = JumpDefinition("x", 0.40, measure="drop")
    assert drop.mask([0.9, 0.9, 0.41], [-0.40, -0.399, -0.41], ["any"] * 3).tolist() == [True, False, True]
    bulk = JumpDefinition("x", 0.25, region="bulk")
    assert bulk.mask([0.3, 0.3, 0.3], [-0.3] * 3, ["bulk", "surface", "floor"]).tolist() == [True, False, False]


def test_bad_definitions_are_refused():
    with pytest.raises(ValueError, match="measure"):
        JumpDefinition("x", 0.25, measure="dx")
    with pytest.raises(ValueError, match="region"):
        JumpDefinition("x", 0.25, region="middle")
    with pytest.raises(ValueError, match="threshold"):
        JumpDefinition("x", 0.0)


def test_regions_include_the_slab_bounds_and_need_a_pile():
    assert regions([3.99, 4.0, 10.0, 20.0, 20.01], 4.0, 20.0).tolist() == \
        ["floor", "bulk", "bulk", "bulk", "surface"]
    assert regions([5.0], np.nan, 20.0).tolist() == ["any"]


def test_the_paper_reading_is_a_bulk_fall_of_a_quarter_diameter():
    assert PAPER_JUMP.region == "bulk" and PAPER_JUMP.mostly_down and PAPER_JUMP.threshold_D == 0.25
    assert PAPER_JUMP.measure == "d" and sum(d == PAPER_JUMP for d in DEFINITIONS) == 1
    assert len({d.name for d in DEFINITIONS}) == len(DEFINITIONS)


def test_classify_reads_the_pile_before_the_tap_and_counts_per_tap():
    # the bulk slab is [4, 20] R before tap 1 and [4, 10] R before tap 2
    phi = pd.DataFrame({"tap": [0, 1, 2], "bulk_lo_R": [4.0, 4.0, 4.0], "bulk_hi_R": [20.0, 10.0, 10.0]})
    jumps = pd.DataFrame({"tap": [1, 2, 2, 2], "sphere": [0, 1, 2, 3],
                          "z_before": [15.0, 15.0, 5.0, 2.0],
                          "d_D": [0.30, 0.50, 0.26, 0.46], "dz_D": [-0.29, -0.20, -0.25, -0.45]})
    f = classify(jumps, phi)
    assert f["region"].tolist() == ["bulk", "surface", "bulk", "floor"]
    assert f["bulk_fall025"].tolist() == [True, False, True, False]
    assert f["d045"].tolist() == [False, True, False, True]
    assert f["bulk_drop040"].tolist() == [False, False, False, False]   # the 0.45 D drop starts at the floor
    c = count_per_tap(f, 2)
    assert c["d025"].tolist() == [0, 1, 3] and c["bulk_fall025"].tolist() == [0, 1, 1]
    assert c["floor_d025"].tolist() == [0, 0, 1] and c["surface_d025"].tolist() == [0, 0, 1]
    t = definitions_table(c, early_taps=1).set_index("definition")
    assert t.loc["d025", "count"] == 4 and t.loc["d025", "early"] == 1
    assert t.loc["d025", "early_share"] == pytest.approx(0.25)
    assert t.loc["bulk_fall025", "paper"] and not t.loc["d025", "paper"]
    assert np.isnan(t.loc["bulk_drop040", "early_share"])                # no jump: no share


def test_without_a_pile_region_definitions_count_nothing():
    jumps = pd.DataFrame({"tap": [1], "z_before": [10.0], "d_D": [0.5], "dz_D": [-0.5]})
    f = classify(jumps)
    assert f["region"].tolist() == ["any"] and f["d025"].all() and not f["bulk_d025"].any()
