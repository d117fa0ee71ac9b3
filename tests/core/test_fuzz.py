"""The fuzz campaign's fast subset: generated malformed inputs against every reader and command.

Each family's invariants (no traceback, no silent wrong answer, no file of the user's touched, no
partial file, resume = uninterrupted) are checked by :mod:`tapjump.validation.bench.fuzz`; here
hypothesis shrinks any failure to its smallest case.  ``tapjump bench fuzz`` runs the long campaign.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from tapjump.validation.fuzzing import FAMILIES, FuzzConfig, InvariantBroken, _compare, run_campaign, run_family

CASES = {"tiff": 400, "sidecar": 150, "zarr": 150, "taplog": 150, "cli": 80, "resume": 8}


@pytest.mark.parametrize("family", sorted(CASES))
def test_family_keeps_its_invariants(family, tmp_path):
    camp = run_family(family, CASES[family], seed=1, raise_on_failure=True, work=tmp_path)
    assert camp.cases >= CASES[family] and not camp.failures
    assert sum(camp.outcomes.values()) == camp.cases
    if family in ("tiff", "sidecar", "zarr", "cli"):
        # both kinds of case were drawn: inputs that read and inputs that were refused
        assert len(camp.outcomes) >= 2, camp.outcomes


def test_the_checks_catch_a_wrong_read():
    a = np.arange(12).reshape(3, 4)
    _compare([a.copy()], [a], 0, "same")
    b = a.copy()
    b[1, 1] += 1
    _compare([b], [a], 1, "one flipped pixel allowed")
    with pytest.raises(InvariantBroken, match="1 voxels read differ"):
        _compare([b], [a], 0, "none allowed")
    with pytest.raises(InvariantBroken, match="shape"):
        _compare([a[:2]], [a], 5, "cut")


def test_the_bench_writes_its_counts(tmp_path):
    out = tmp_path / "fz"
    camps = run_campaign(FuzzConfig(cases=12, seed=2, families=("tiff", "taplog")), out, progress=False)
    rep = json.loads((out / "fuzz.json").read_text())
    assert [r["family"] for r in rep["families"]] == ["tiff", "taplog"]
    assert rep["total"]["cases"] == sum(c.cases for c in camps) >= 12
    assert rep["total"]["tracebacks"] == 0 and (out / "failures.txt").read_text() == "no failure\n"


def test_the_command_names_every_family():
    from tapjump.validation.bench.fuzz import FAMILY_NAMES

    assert FAMILY_NAMES == tuple(FAMILIES)
