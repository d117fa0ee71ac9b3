"""The import graph of tapjump: no circles, and sibling modules imported at the top of each file."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FOLDERS = {"tapjump": "tapjump", "tapjump.acquisition": "acquisition", "tapjump.tracking": "tracking",
           "tapjump.analysis": "analysis", "tapjump.simulation": "simulation", "tapjump.validation": "validation"}


def _modules() -> dict[str, tuple[Path, bool]]:
    mods = {}
    for name, folder in FOLDERS.items():
        for path in (ROOT / folder).rglob("*.py"):
            rel = path.relative_to(ROOT / folder).with_suffix("").parts
            is_pkg = rel[-1] == "__init__"
            parts = (name,) + (rel[:-1] if is_pkg else rel)
            mods[".".join(parts)] = (path, is_pkg)
    return mods


def _imports(mod: str, path: Path, is_pkg: bool, mods: dict) -> list[tuple[str, int, bool]]:
    """(imported tapjump module, line, at module level) for every import in the file."""
    tree = ast.parse(path.read_text(), str(path))
    top = {id(n) for n in tree.body}
    for n in tree.body:        # imports under a module-level `if`/`try` count as top level
        if isinstance(n, (ast.If, ast.Try)):
            top |= {id(m) for m in ast.walk(n)}
    out = []
    for node in ast.walk(tree):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                parent = ".".join(base + ([node.module] if node.module else []))
            else:
                parent = node.module or ""
            targets = [f"{parent}.{a.name}" if f"{parent}.{a.name}" in mods else parent for a in node.names]
        for t in targets:
            while t and t not in mods:
                t = t.rpartition(".")[0]
            if t and t != mod and t.startswith("tapjump"):
                out.append((t, node.lineno, id(node) in top))
    return out


def _graph():
    mods = _modules()
    return mods, {m: _imports(m, p, pkg, mods) for m, (p, pkg) in mods.items()}


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def _is_parent(a: str, b: str) -> bool:
    return b.startswith(a + ".")


def test_no_import_circle():
    mods, imports = _graph()
    # a package's __init__ re-exporting its own submodules is not a circle with them; any other edge counts
    edges = {m: {t for t, _, _ in imp if not _is_parent(m, t) and not (mods[t][1] and _is_parent(t, m))}
             for m, imp in imports.items()}
    assert _cycles(edges) == []


def test_sibling_modules_are_imported_at_the_top():
    """Only the command-line modules (``_cli``, ``tapjump.cli``) import lazily, for a fast ``--help``."""
    mods, imports = _graph()
    late = []
    for m, imp in imports.items():
        if m.rpartition(".")[2] == "_cli" or m == "tapjump.cli":
            continue
        pkg = m if mods[m][1] else m.rpartition(".")[0]
        for t, line, top in imp:
            if not top and t.rpartition(".")[0] == pkg and t != pkg:
                late.append(f"{m}:{line} imports {t} inside a function")
    assert late == []


def test_help_imports_no_heavy_library():
    code = ("import sys; from tapjump.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('numpy', 'numba', 'pandas', 'dask', 'zarr', 'scipy', 'matplotlib') "
            "if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "[]"
