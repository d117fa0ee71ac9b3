"""The ``tapjump paper`` subcommand (stdlib imports only here)."""

from __future__ import annotations

import argparse


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give a positive integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: give a positive integer")
    return v


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "paper", help="reproduce the paper's simulation results (figs. 2-5) in one report",
        description=("Simulate the tapping model with and without jump inhibition (eps 0.05, N 4096, 10^4 taps, "
                     "several seeds per mode, in parallel on dask; resumable: finished runs are skipped), render "
                     "and track a few taps around a jump, and write DIR/report.md with figures and a table "
                     "setting each of the paper's statements beside the measured value."))
    p.add_argument("--quick", action="store_true",
                   help="small CI version (N 256, 40 taps, 2 seeds; about a minute)")
    p.add_argument("--seeds", type=_positive_int, default=None, help="runs per mode (default 3; --quick 2)")
    p.add_argument("--taps", type=_positive_int, default=None, help="taps per run (default 10000; --quick 40)")
    p.add_argument("--compaction-seeds", type=_positive_int, default=None,
                   help="paired runs per mode for the early-compaction table (default 8; --quick 3); seeds beyond "
                        "--seeds run only the first 1000 taps")
    p.add_argument("--out", default="tapjump-paper", help="report directory (default ./tapjump-paper)")
    p.add_argument("--workers", type=_positive_int, default=None,
                   help="parallel simulations, one per dask worker process (default: CPU cores)")
    p.add_argument("--report-only", action="store_true",
                   help="simulate nothing: report from the runs already finished in DIR/runs")
    p.add_argument("--no-segment", action="store_true", help="skip rendering and tracking the imaged segment")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_paper)


def _paper(args) -> int:
    from tapjump.validation.paper.config import PaperConfig
    from tapjump.validation.paper.run import paper

    over = {}
    if args.seeds is not None:
        over["seeds"] = args.seeds
    if args.taps is not None:
        over["taps"] = args.taps
        over["render_search_taps"] = min(args.taps, 250 if not args.quick else args.taps)
        over["hist_taps"] = (1, min(args.taps, 250 if not args.quick else args.taps))
        over["trajectory_taps"] = min(args.taps, 100 if not args.quick else args.taps)
        base = PaperConfig.quick_config() if args.quick else PaperConfig()
        over["compaction_taps"] = min(args.taps, base.compaction_taps)
        over["compaction_at"] = tuple(t for t in base.compaction_at if t <= args.taps) or (over["compaction_taps"],)
    if args.compaction_seeds is not None:
        over["compaction_seeds"] = args.compaction_seeds
    cfg = PaperConfig.quick_config(**over) if args.quick else PaperConfig(**over)
    report = paper(cfg, args.out, workers=args.workers, progress=not args.no_progress,
                   simulate=not args.report_only, segment=not args.no_segment)
    print(f"report: {report}")
    return 0
