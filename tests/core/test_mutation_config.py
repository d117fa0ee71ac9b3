"""The mutation-testing configuration stays in step with the code it judges.

``tests/mutation/probes.py`` and ``tests/mutation/campaign.py`` run outside the suite (they take
minutes); these checks make sure a refactor cannot silently disarm them: every probe's text is in
its file exactly once, every module and test file named in ``[tool.mutmut]`` exists, the installed
layout mapping round-trips, and every survivor justification is complete.
"""

from __future__ import annotations

import importlib.util
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _load(name):
    spec = importlib.util.spec_from_file_location(f"_mutation_{name}", ROOT / "tests" / "mutation" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def campaign():
    return _load("campaign")


@pytest.fixture(scope="module")
def cfg():
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]


def test_every_probe_text_is_in_its_file_once():
    probes = _load("probes").PROBES
    assert len(probes) >= 10
    for name, rel, old, new, tests in probes:
        text = (ROOT / rel).read_text()
        assert text.count(old) == 1, f"probe {name!r}: its text is not (once) in {rel}"
        assert old != new
        for t in tests:
            assert (ROOT / t).is_file(), f"probe {name!r}: {t} does not exist"


def test_mutmut_modules_and_tests_exist(campaign, cfg):
    mapping = cfg["setuptools"]["package-dir"]
    mm = cfg["mutmut"]
    assert mm["source_paths"] == ["tapjump"]
    assert len(mm["only_mutate"]) >= 9
    for staged in mm["only_mutate"]:
        rel = campaign.stage_to_repo(staged, mapping)
        assert (ROOT / rel).is_file(), f"[tool.mutmut] only_mutate names {staged}, but {rel} does not exist"
        assert campaign.repo_to_stage(rel, mapping) == staged
        assert "_kernels" not in rel          # numba kernels cannot be mutated through mutmut's trampolines
    for t in mm["pytest_add_cli_args_test_selection"]:
        path = t.split("=", 1)[1].split("::")[0] if t.startswith("--deselect=") else t
        assert (ROOT / path).is_file(), f"[tool.mutmut] names {t}, whose file does not exist"


def test_installed_layout_mapping(campaign, cfg):
    mapping = cfg["setuptools"]["package-dir"]
    assert campaign.repo_to_stage("tracking/jumps.py", mapping) == "tapjump/tracking/jumps.py"
    assert campaign.repo_to_stage("tapjump/files.py", mapping) == "tapjump/files.py"
    assert campaign.repo_to_stage("simulation/simulator/tap.py", mapping) == "tapjump/simulation/simulator/tap.py"
    assert campaign.stage_to_repo("tapjump/simulation/simulator/tap.py", mapping) == "simulation/simulator/tap.py"
    with pytest.raises(SystemExit, match="not under a package folder"):
        campaign.repo_to_stage("docs/jumps.md", mapping)


def test_survivor_matching_needs_function_and_both_lines(campaign):
    diff = "--- a\n+++ b\n@@ -1 +1 @@\n-    x = 1.0\n+    x = 2.0\n"
    e = {"function": "tapjump.files.atomic_path", "before": "x = 1.0", "after": "x = 2.0", "kind": "accepted",
         "why": "w"}
    assert campaign.justify("tapjump.files.x_atomic_path__mutmut_7", diff, [e]) is e
    assert campaign.justify("tapjump.files.x__umask__mutmut_7", diff, [e]) is None
    assert campaign.justify("tapjump.files.x_atomic_path__mutmut_7", diff.replace("2.0", "3.0"), [e]) is None
    method = "tapjump.validation.isbi.xǁIsbiScoresǁsummary__mutmut_2"
    assert campaign._function(method) == "tapjump.validation.isbi.IsbiScores.summary"


def test_survivor_justifications_are_complete():
    for path in sorted((ROOT / "tests" / "mutation" / "survivors").glob("*.toml")):
        for e in tomllib.loads(path.read_text()).get("survivor", []):
            where = f"{path.name}: {e.get('function')}"
            assert set(e) >= {"function", "before", "after", "kind", "why"}, where
            assert e["kind"] in ("equivalent", "accepted"), where
            assert len(e["why"].strip()) > 10, where
            assert e["function"].startswith("tapjump."), where
