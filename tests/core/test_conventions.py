"""tapjump.conventions: one definition of each default, threshold, layer index and column list."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest

from tapjump import conventions as C

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("tapjump", "acquisition", "tracking", "analysis", "simulation", "validation")
#: parameter names whose default must come from tapjump.conventions, never a number written out
SHARED_NAMES = re.compile(r"^(diameter_um|jump_D|jump_min_D|ambiguous_D|jump_threshold_D|threshold_D|layer_D|"
                          r"JUMP_D|JUMP_THRESHOLDS?_D|AMBIGUOUS_D|DIAMETER_UM|D_UM|DEFAULT_DIAMETER_UM)$")


def test_layer_index_bins_heights_from_z0():
    z = np.array([-0.1, 0.0, 0.99, 1.0, 2.5, 3.0])
    np.testing.assert_array_equal(C.layer_index(z, 0.0, 1.0), [-1, 0, 0, 1, 2, 3])
    np.testing.assert_array_equal(C.layer_index([600.0, 1199.0, 1200.0], 600.0, 600.0), [0, 0, 1])
    assert C.layer_index(z, 0.0, 1.0).dtype == np.int64


def test_the_simulators_inhibition_layers_count_from_the_floor_contact():
    from tapjump.simulation.simulator.tap import _layers

    rng = np.random.default_rng(0)
    z = np.r_[rng.uniform(0.5, 40.0, 1000), 1.0, 3.0, 5.0, 0.999]
    want = np.maximum(((z - 1.0) / 2.0).astype(np.int64), 0)   # truncation == floor above z = 1, 0 below
    np.testing.assert_array_equal(_layers(z, 2.0), want)


def test_thresholds_are_consistent():
    assert 0 < C.AMBIGUOUS_D < C.JUMP_D < 1
    assert C.JUMP_D in C.SIM_JUMP_THRESHOLDS_D
    assert [f"jumps_{round(100 * t):03d}" for t in C.SIM_JUMP_THRESHOLDS_D] == list(C.PHI_COLUMNS[3:6])
    assert set(C.CATALOGUE_CORE_COLUMNS) <= set(C.JUMP_COLUMNS)
    assert set(C.XYZ_UM) <= set(C.POSITION_COLUMNS) and set(C.XYZ_UM) <= set(C.TRUTH_COLUMNS)


def _numeric(node) -> bool:
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        node = node.operand
    return isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool)


def _literal_defaults(path: Path):
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            pos = a.posonlyargs + a.args
            pairs = list(zip(pos[len(pos) - len(a.defaults):], a.defaults))
            pairs += [(k, d) for k, d in zip(a.kwonlyargs, a.kw_defaults) if d is not None]
            for arg, d in pairs:
                if SHARED_NAMES.match(arg.arg) and _numeric(d):
                    yield node.lineno, arg.arg
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.value is not None:
            if SHARED_NAMES.match(node.target.id) and _numeric(node.value):
                yield node.lineno, node.target.id
        elif isinstance(node, ast.Assign):
            for t in node.targets:
                if isinstance(t, ast.Name) and SHARED_NAMES.match(t.id) and _numeric(node.value):
                    yield node.lineno, t.id


def test_no_module_but_conventions_writes_out_a_shared_default():
    offenders = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if path == ROOT / "tapjump" / "conventions.py":
                continue
            offenders += [f"{path.relative_to(ROOT)}:{line} {name}" for line, name in _literal_defaults(path)]
    assert offenders == []


@pytest.mark.parametrize("name", ["DIAMETER_UM", "JUMP_D", "AMBIGUOUS_D", "LAYER_D"])
def test_defaults_reach_the_stages(name):
    from tapjump.analysis.config import AnalysisConfig
    from tapjump.simulation.render import RenderParams
    from tapjump.tracking.config import TrackConfig

    value = getattr(C, name)
    if name == "DIAMETER_UM":
        assert RenderParams().diameter_um == value
    elif name == "JUMP_D":
        assert AnalysisConfig().jump_D == value and RenderParams().jump_threshold_D == value
    elif name == "AMBIGUOUS_D":
        assert AnalysisConfig().ambiguous_D == value and TrackConfig().jump_min_D == value
    else:
        assert AnalysisConfig().layer_D == value and TrackConfig().layer_D == value
