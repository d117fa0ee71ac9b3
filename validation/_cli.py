"""Subcommands owned by the validation package: ``demo``, ``validate`` and ``bench``."""

from __future__ import annotations

import argparse
import importlib


#: ``tapjump bench NAME`` -> module exposing ``add_arguments(parser)`` and ``run(args) -> int``.
BENCHMARKS = {
    "io": "tapjump.validation.bench.io",
    "sim": "tapjump.validation.bench.sim",
    "render": "tapjump.validation.bench.render",
    "track": "tapjump.validation.bench.track",
    "stress": "tapjump.validation.bench.stress",
    "fuzz": "tapjump.validation.bench.fuzz",
    "dask": "tapjump.validation.bench.scaleout",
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


def _demo(args) -> int:
    from .demo import DemoConfig, format_report, run_demo

    cfg = DemoConfig(seed=args.seed)
    res, seconds = run_demo(cfg, args.out, progress=not args.quiet)
    print(format_report(res, seconds, args.out))
    return 0


def _validate(args) -> int:
    from tapjump.tracking import TrackConfig

    from .validate import markdown_table, validate

    from tapjump.tracking.config import preset_changes

    preset = preset_changes(fast=args.fast, fit_bin=args.fit_bin)
    cfg = TrackConfig(psf_sigma_um=args.psf_um, warm_start=not args.cold, workers=args.workers, stride=args.stride,
                      **preset)
    res = validate(args.seq, args.out, config=cfg, progress=not args.quiet, overwrite=args.overwrite)
    print(markdown_table(res.summary()))
    print(f"tracked in {res.seconds:.1f} s; wrote {res.out}/score.csv, score.md, matches.parquet, validation.png")
    return 0


def _ints(n):
    from tapjump.tracking._cli import _ints as parse

    return parse(n)


def _pair(text: str):
    from tapjump.errors import ParameterError

    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise ParameterError(f"--psf-um {text!r}: give two widths sigma_z,sigma_xy in um, e.g. 24,12") from None
    return (a, b)


def register(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser("demo", help="simulate a small packing, render it, track it and score it (< 2 min)",
                       description="The end-to-end demo: 256 beads tapped 30 times, the taps around a jump "
                                   "imaged with the realistic preset, tracked, and scored against the truth.")
    d.add_argument("--out", default="tapjump-demo", help="output folder (default ./tapjump-demo)")
    d.add_argument("--seed", type=int, default=1, help="simulation and noise seed (default 1)")
    d.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    d.set_defaults(func=_demo)
    v = sub.add_parser("validate", help="track a rendered sequence and score it against its truth.parquet",
                       description="Track a sequence written by `tapjump render` and score positions, links and "
                                   "jumps against its ground truth; prints and saves the table.")
    v.add_argument("seq", help="rendered sequence folder (with truth.parquet and render.json)")
    v.add_argument("--out", help="output folder (default SEQ-validate beside it)")
    v.add_argument("--overwrite", action="store_true",
                   help="replace an earlier output in --out tracked from other images or settings")
    v.add_argument("--psf-um", type=_pair, metavar="SZ,SXY", help="PSF widths in um (default: fitted)")
    v.add_argument("--cold", action="store_true", help="no warm start: detect every tap from scratch")
    v.add_argument("--stride", type=int, default=1, metavar="S",
                   help="refine on every S-th row and column (~S^2 faster refinement; default 1)")
    v.add_argument("--fast", action="store_true",
                   help="track with the fast preset (tapjump.tracking.config.FAST; as tapjump track --fast)")
    v.add_argument("--fit-bin", type=_ints(3), metavar="BZ,BY,BX",
                   help="refine on block means of BZ x BY x BX voxels (e.g. 2,4,4; default 1,1,1)")
    v.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    v.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=_validate)
    p = sub.add_parser("bench", help="run a benchmark (speed and accuracy figures, not a test)",
                       description="Benchmarks print and save their figures; run one by name. Without a name: "
                                   "the sim, render and track benchmarks on quick settings, repeated, in one "
                                   "markdown report (machine, date, medians).")
    p.add_argument("--report-out", dest="report_out", default="bench-report",
                   help="without a benchmark name: the report's folder (default ./bench-report)")
    p.add_argument("--repeats", dest="report_repeats", type=int, default=3,
                   help="without a benchmark name: repeats of each timing, the median reported (default 3)")
    p.add_argument("--minimal", dest="report_minimal", action="store_true",
                   help="without a benchmark name: tiny sizes (seconds; for tests)")
    bsub = p.add_subparsers(dest="benchmark", metavar="BENCHMARK")
    for name, module in _available_benchmarks():
        bp = bsub.add_parser(name, help=(module.__doc__ or "").strip().splitlines()[0])
        module.add_arguments(bp)
        bp.set_defaults(func=module.run)
    p.set_defaults(func=_bench_all)


def _bench_all(args) -> int:
    from tapjump.validation.bench.report import BenchReportConfig, run_all

    run_all(BenchReportConfig(out=args.report_out, repeats=args.report_repeats, minimal=args.report_minimal))
    return 0
