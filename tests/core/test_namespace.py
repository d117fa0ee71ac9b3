"""One import namespace: every stage installs under ``tapjump``; the generic names stay free."""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
STAGES = ("acquisition", "tracking", "analysis", "simulation", "validation")


def _pyproject():
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _source_files():
    for top in ("tapjump", "tests") + STAGES:
        yield from sorted((ROOT / top).rglob("*.py"))


def test_every_package_folder_is_installed_and_mapped():
    tool = _pyproject()["tool"]["setuptools"]
    listed = set(tool["packages"])
    mapping = tool["package-dir"]
    found = set()
    for name, folder in mapping.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join((name,) + rel))
    assert found == listed
    assert {f"tapjump.{s}" for s in STAGES} <= set(mapping)


@pytest.mark.parametrize("where", ["/", "repo"])
def test_tapjump_imports_from_anywhere_and_bare_stage_names_do_not(where):
    cwd = "/" if where == "/" else ROOT
    ok = subprocess.run([sys.executable, "-c", "import tapjump.tracking, tapjump.simulation, tapjump.acquisition, "
                         "tapjump.validation, tapjump.analysis; print(tapjump.tracking.__name__)"],
                        cwd=cwd, capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.strip() == "tapjump.tracking"
    if where == "/":
        for stage in STAGES:
            bad = subprocess.run([sys.executable, "-c", f"import {stage}"], cwd=cwd, capture_output=True, text=True)
            assert bad.returncode != 0 and "ModuleNotFoundError" in bad.stderr


def test_no_source_file_imports_a_bare_stage_name():
    offenders = []
    for path in _source_files():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            offenders += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names
                          if n.split(".")[0] in STAGES]
    assert offenders == []
