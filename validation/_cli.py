"""Subcommands owned by the validation package: ``bench`` (and later validate, paper, demo)."""

from __future__ import annotations

import argparse
import importlib

#: ``tapjump bench NAME`` -> module exposing ``add_arguments(parser)`` and ``run(args) -> int``.
BENCHMARKS = {
    "io": "acquisition.bench",
    "sim": "simulation.bench",
    "render": "simulation.render_bench",
    "track": "validation.bench_track",
    "stress": "validation.stress",
}


def _available_benchmarks():
    for name, modname in BENCHMARKS.items():
        try:
            module = importlib.import_module(modname)
        except ModuleNotFoundError as exc:
            if exc.name == modname:
                continue
            raise
        yield name, module


def _demo_placeholder(args) -> int:
    print("tapjump demo: the end-to-end demo (simulate -> render -> track -> score) is not built yet.\n"
          "What works today is listed below; see README.md.\n")
    from .cli import build_parser

    build_parser().print_help()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser("demo", help="the end-to-end demo (not built yet: prints what works)")
    d.set_defaults(func=_demo_placeholder)
    p = sub.add_parser("bench", help="run a benchmark (speed and accuracy figures, not a test)",
                       description="Benchmarks print and save their figures; run one by name.")
    bsub = p.add_subparsers(dest="benchmark", metavar="BENCHMARK")
    for name, module in _available_benchmarks():
        bp = bsub.add_parser(name, help=(module.__doc__ or "").strip().splitlines()[0])
        module.add_arguments(bp)
        bp.set_defaults(func=module.run)
    p.set_defaults(func=lambda args: p.print_help() or 0)
