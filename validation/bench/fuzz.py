"""``tapjump bench fuzz``: the fuzz campaign of :mod:`tapjump.validation.fuzzing` from the command line.

Only argparse is imported here, so that ``tapjump --help`` stays light.
"""

from __future__ import annotations

import argparse

FAMILY_NAMES = ("tiff", "sidecar", "zarr", "taplog", "cli", "resume")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cases", type=int, default=10_000, help="generated cases in all (default 10000)")
    p.add_argument("--seed", type=int, default=0, help="hypothesis seed (default 0)")
    p.add_argument("--families", default=",".join(FAMILY_NAMES),
                   help=f"comma-separated families (default all: {','.join(FAMILY_NAMES)})")
    p.add_argument("--out", default="bench-fuzz", help="report folder (default ./bench-fuzz)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    from tapjump.errors import ParameterError
    from tapjump.validation.fuzzing import FAMILIES, FuzzConfig, run_campaign

    try:
        import hypothesis  # noqa: F401
    except ImportError:
        raise ParameterError("tapjump bench fuzz generates its cases with hypothesis: pip install -e '.[test]'") \
            from None
    fams = tuple(f.strip() for f in args.families.split(",") if f.strip())
    bad = [f for f in fams if f not in FAMILIES]
    if bad or args.cases < 1:
        raise ParameterError(f"--families {args.families!r} / --cases {args.cases}: families are "
                             f"{', '.join(FAMILIES)}; cases at least 1")
    camps = run_campaign(FuzzConfig(cases=args.cases, seed=args.seed, families=fams), args.out,
                         progress=not args.quiet)
    width = max(len(f) for f in fams)
    print(f"{'family':<{width}}  cases  outcomes                         tracebacks  broken  timeouts  seconds")
    for c in camps:
        r = c.row()
        outs = ", ".join(f"{k} {v}" for k, v in sorted(c.outcomes.items()))
        print(f"{c.family:<{width}}  {r['cases']:>5}  {outs:<32} {r['tracebacks']:>10}  {r['broken_invariants']:>6}"
              f"  {r['timeouts']:>8}  {r['seconds']:>7.0f}")
    bad = sum(len(c.failures) for c in camps)
    print(f"wrote {args.out}/fuzz.json and failures.txt: {sum(c.cases for c in camps)} cases, {bad} failures")
    return 1 if bad else 0
