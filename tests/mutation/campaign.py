"""Mutation campaign: mutmut over the modules that decide answers, with a score and a survivor list.

Run from the repository root, the package installed editable with the test extra and mutmut::

    pip install mutmut==3.8.1
    python tests/mutation/campaign.py                          # every module in [tool.mutmut]
    python tests/mutation/campaign.py --only tracking/jumps.py # one module (repository path)
    python tests/mutation/campaign.py --budget-min 20          # stop after 20 minutes; run again to go on

What it does:

1. Stages the package in its installed layout under ``.mutation/stage/`` (``tracking/jumps.py`` becomes
   ``tapjump/tracking/jumps.py``, as ``[tool.setuptools.package-dir]`` maps it), with ``tests/`` and
   ``pyproject.toml``.  mutmut copies a source tree into ``mutants/`` and imports it from there, which
   the repository's own layout (one namespace over several root folders) does not allow directly.
2. Runs ``mutmut run`` there with the ``[tool.mutmut]`` settings of ``pyproject.toml``: the modules
   (``only_mutate``), the tests that judge them (``pytest_add_cli_args_test_selection``) and the lines
   left alone (``do_not_mutate_patterns``: the text of error messages and warnings, not the conditions
   that raise them).  Results are kept per mutant, so an interrupted or budget-limited run resumes;
   they are thrown away when a staged file changes.
3. Reads every mutant's verdict and writes ``.mutation/report.md``: per module the killed, survived
   and untested mutants, and each survivor's diff with its justification from
   ``tests/mutation/survivors/*.toml`` (equivalent mutants leave the denominator; accepted ones stay
   in it as survivors).  A survivor without a justification is listed as such.

The exit status is 1 when the score (killed / (all - equivalent)) is under ``--fail-under`` (90 %)
or a survivor has no justification.  Only ``.mutation/`` is written; an existing ``.mutation/`` that
this script did not make is refused.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MARKER = ".tapjump-mutation"
STATUS = {1: "killed", 3: "killed", 0: "survived", 5: "no tests", 33: "no tests", 34: "skipped",
          36: "timeout", -24: "timeout", 24: "timeout", 152: "timeout", 255: "timeout",
          -11: "segfault", -9: "segfault", None: "not checked"}


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def repo_to_stage(rel: str, mapping: dict[str, str]) -> str:
    """``tracking/jumps.py`` -> ``tapjump/tracking/jumps.py`` (the installed layout)."""
    best = max((d for d in mapping.values() if rel.startswith(d.rstrip("/") + "/")), key=len, default=None)
    if best is None:
        raise SystemExit(f"{rel}: not under a package folder of [tool.setuptools.package-dir]")
    pkg = next(p for p, d in mapping.items() if d == best)
    return pkg.replace(".", "/") + rel[len(best.rstrip("/")):]


def stage_to_repo(rel: str, mapping: dict[str, str]) -> str:
    pkgs = sorted(mapping, key=len, reverse=True)
    for pkg in pkgs:
        prefix = pkg.replace(".", "/") + "/"
        if rel.startswith(prefix):
            return mapping[pkg].rstrip("/") + "/" + rel[len(prefix):]
    return rel


def _ignore(_dir, names):
    """Caches, and this folder (the campaign's own files do not change a mutant's verdict)."""
    skip = ("__pycache__", ".pytest_cache", ".hypothesis")
    return [n for n in names if n in skip or n.endswith((".pyc", ".nbi", ".nbc"))
            or (n == "mutation" and Path(_dir or "").resolve() == ROOT / "tests")]


def _skipped(path: Path) -> bool:
    rel = path.relative_to(ROOT)
    return (any(_ignore(ROOT.joinpath(*rel.parts[:i]), [part]) for i, part in enumerate(rel.parts)))


def _tree_digest(paths: list[Path]) -> str:
    h = hashlib.sha256()
    for top in paths:
        files = [top] if top.is_file() else sorted(p for p in top.rglob("*") if p.is_file() and not _skipped(p))
        for p in files:
            h.update(str(p.relative_to(ROOT)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def build_stage(work: Path, only: list[str] | None, tests: list[str] | None) -> Path:
    """Copy the package (installed layout), the tests and a pyproject with the chosen mutmut settings."""
    data = _pyproject()
    mapping = data["tool"]["setuptools"]["package-dir"]
    if work.exists() and not (work / MARKER).exists():
        raise SystemExit(f"{work} exists and was not made by this script: choose another --work folder")
    work.mkdir(parents=True, exist_ok=True)
    (work / MARKER).write_text("made by tests/mutation/campaign.py; safe to delete\n")
    stage = work / "stage"
    sources = [ROOT / d for d in sorted(set(mapping.values()))] + [ROOT / "tests", ROOT / "pyproject.toml"]
    cfg = dict(data["tool"]["mutmut"])
    if only:
        cfg["only_mutate"] = [repo_to_stage(p, mapping) for p in only]
    if tests:
        cfg["pytest_add_cli_args_test_selection"] = tests
    digest = hashlib.sha256((_tree_digest(sources) + json.dumps(cfg, sort_keys=True)).encode()).hexdigest()
    stamp = work / "stage.sha256"
    if stage.exists() and stamp.exists() and stamp.read_text() == digest:
        return stage                                       # same sources and settings: resume
    if stage.exists():
        shutil.rmtree(stage)                               # ours (inside the marked folder)
    stage.mkdir()
    for pkg, d in sorted(mapping.items(), key=lambda kv: kv[0].count(".")):
        shutil.copytree(ROOT / d, stage / pkg.replace(".", "/"), ignore=_ignore, dirs_exist_ok=True)
    shutil.copytree(ROOT / "tests", stage / "tests", ignore=_ignore)
    text = (ROOT / "pyproject.toml").read_text()
    start = text.index("[tool.mutmut]")
    end = text.find("\n[", start + 1)
    block = "[tool.mutmut]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in cfg.items())
    (stage / "pyproject.toml").write_text(text[:start] + block + (text[end:] if end >= 0 else ""))
    stamp.write_text(digest)
    return stage


def run_mutmut(stage: Path, jobs: int, budget_s: float | None) -> bool:
    """Run ``mutmut run`` in the stage; False when the budget ran out first (results so far are kept)."""
    # mutmut forks a worker per mutant from a process that has run the tests: numba's OpenMP layer
    # refuses that (it ends the child with SIGTERM), its workqueue layer does not.
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1", NUMBA_THREADING_LAYER="workqueue")
    log = (stage.parent / "mutmut.log").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "mutmut", "run", "--max-children", str(jobs)], cwd=stage,
                            stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    t0 = time.monotonic()
    try:
        while proc.poll() is None:
            if budget_s is not None and time.monotonic() - t0 > budget_s:
                os.killpg(proc.pid, 2)                     # SIGINT: mutmut stops and keeps its results
                proc.wait(timeout=60)
                return False
            time.sleep(2)
    except KeyboardInterrupt:
        os.killpg(proc.pid, 2)
        proc.wait(timeout=60)
        raise
    finally:
        log.close()
    if proc.returncode != 0:
        tail = (stage.parent / "mutmut.log").read_text(errors="replace")[-3000:]
        raise SystemExit(f"mutmut failed (exit {proc.returncode}); the end of .mutation/mutmut.log:\n{tail}")
    return True


def verdicts(stage: Path) -> dict[str, dict[str, str]]:
    """{staged module path: {mutant name: status}} from mutmut's .meta files."""
    out = {}
    for meta in sorted((stage / "mutants").rglob("*.py.meta")):
        rel = str(meta.relative_to(stage / "mutants"))[: -len(".meta")]
        codes = json.loads(meta.read_text()).get("exit_code_by_key", {})
        out[rel] = {k: STATUS.get(v, "suspicious") for k, v in codes.items()}
    return out


def diff_of(stage: Path, name: str) -> str:
    res = subprocess.run([sys.executable, "-m", "mutmut", "show", name], cwd=stage, capture_output=True, text=True)
    return "\n".join(line for line in res.stdout.splitlines() if not line.startswith("#"))


def changed_lines(diff: str) -> tuple[str, str]:
    minus = " ".join(l[1:].strip() for l in diff.splitlines() if l.startswith("-") and not l.startswith("---"))
    plus = " ".join(l[1:].strip() for l in diff.splitlines() if l.startswith("+") and not l.startswith("+++"))
    return minus, plus


def load_survivors() -> list[dict]:
    """Every ``[[survivor]]`` entry of ``tests/mutation/survivors/*.toml`` (one file per module)."""
    out = []
    for path in sorted((ROOT / "tests" / "mutation" / "survivors").glob("*.toml")):
        out += tomllib.loads(path.read_text()).get("survivor", [])
    return out


def _function(name: str) -> str:
    """``tapjump.files.x_atomic_path__mutmut_3`` -> ``tapjump.files.atomic_path``."""
    mod, _, fn = name.rpartition(".")
    fn = re.sub(r"__mutmut_\d+$", "", fn)
    fn = fn[2:] if fn.startswith("x_") else re.sub(r"^x[ǁ](\w+)[ǁ]", r"\1.", fn)
    return f"{mod}.{fn}"


def justify(name: str, diff: str, entries: list[dict]) -> dict | None:
    """The survivors.toml entry for this mutant: same function, same line before and after."""
    minus, plus = changed_lines(diff)
    for e in entries:
        if e["function"] == _function(name) and e["before"].strip() == minus and e["after"].strip() == plus:
            return e
    return None


def report(stage: Path, fail_under: float, out: Path, elapsed_s: float, finished: bool) -> int:
    mapping = _pyproject()["tool"]["setuptools"]["package-dir"]
    entries = load_survivors()
    rows, survivors = [], []
    tot = {"mutants": 0, "killed": 0, "equivalent": 0, "survived": 0, "unjustified": 0}
    for mod, v in verdicts(stage).items():
        n = len(v)
        killed = sum(s in ("killed", "timeout") for s in v.values())
        eq = unj = 0
        for name, s in sorted(v.items()):
            if s in ("killed", "timeout"):
                continue
            d = diff_of(stage, name)
            e = justify(name, d, entries)
            kind = e["kind"] if e else "UNJUSTIFIED"
            eq += kind == "equivalent"
            unj += e is None
            survivors.append((stage_to_repo(mod, mapping), name, s, kind, e["why"] if e else "", d))
        score = killed / max(n - eq, 1)
        rows.append((stage_to_repo(mod, mapping), n, killed, eq, n - killed - eq, unj, score))
        for k, x in zip(tot, (n, killed, eq, n - killed - eq, unj)):
            tot[k] += x
    score = tot["killed"] / max(tot["mutants"] - tot["equivalent"], 1)
    lines = ["# Mutation campaign", "", f"`python tests/mutation/campaign.py` (mutmut, {elapsed_s / 60:.1f} min"
             f"{'' if finished else ', stopped by the budget: run again to go on'})", "",
             "| module | mutants | killed | equivalent | survived | unjustified | score |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {m} | {n} | {k} | {e} | {s} | {u} | {sc:.1%} |" for m, n, k, e, s, u, sc in rows]
    lines += [f"| **all** | {tot['mutants']} | {tot['killed']} | {tot['equivalent']} | {tot['survived']} | "
              f"{tot['unjustified']} | **{score:.1%}** |", "", "## Survivors", ""]
    for mod, name, status, kind, why, d in survivors:
        lines += [f"### {name} ({status}, {kind})", "", why or "no justification in tests/mutation/survivors/",
                  "", "```diff", d.strip(), "```", ""]
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines[: 6 + len(rows) + 1]))
    print(f"\nreport: {out.relative_to(ROOT) if out.is_relative_to(ROOT) else out}")
    if not finished:
        print("not finished: run the same command again to go on")
        return 1
    return 0 if score >= fail_under / 100 and tot["unjustified"] == 0 else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", action="append", help="a module to mutate (repository path); repeatable")
    ap.add_argument("--tests", action="append", help="a test file to judge with (default: [tool.mutmut]); repeatable")
    ap.add_argument("--work", type=Path, default=ROOT / ".mutation", help="working folder (default .mutation/)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 2, help="mutants tested at once")
    ap.add_argument("--budget-min", type=float, help="stop after this many minutes (results so far are kept)")
    ap.add_argument("--fail-under", type=float, default=90.0, help="minimum score in percent (default 90)")
    ap.add_argument("--report-only", action="store_true", help="report the last run's results without running")
    a = ap.parse_args(argv)
    work = a.work.resolve()
    t0 = time.monotonic()
    stage = build_stage(work, a.only, a.tests) if not a.report_only else work / "stage"
    finished = True
    if not a.report_only:
        finished = run_mutmut(stage, a.jobs, None if a.budget_min is None else a.budget_min * 60)
    return report(stage, a.fail_under, work / "report.md", time.monotonic() - t0, finished)


if __name__ == "__main__":
    raise SystemExit(main())
