"""Subcommands of the simulation package: ``simulate`` and ``randomwalk`` (stdlib imports only here)."""

from __future__ import annotations

import argparse


def _floats(text: str) -> list[float]:
    try:
        return [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give numbers separated by commas, e.g. 0.01,0.05")


def _ints(text: str) -> list[int]:
    out: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part[1:]:
                a, b = part.split("-", 1) if not part.startswith("-") else (part, part)
                out.extend(range(int(a), int(b) + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give integers or ranges, e.g. 0-3 or 1,5,7")
    return out


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate", help="run the tapping model (dilation + nonsequential redeposition)",
        description=("Simulate N hard spheres tapped by dilation and nonsequential steric "
                     "redeposition; writes a run directory (run.json, phi.csv, positions.zarr, "
                     "jumps.parquet, checkpoint). Several --eps or --seeds run as a sweep on dask."))
    p.add_argument("--n", type=int, default=4096, help="number of spheres (default 4096)")
    p.add_argument("--taps", type=int, default=10000, help="number of taps (default 10000)")
    p.add_argument("--eps", type=_floats, default=[0.05],
                   help="dilation parameter(s), comma separated (default 0.05)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    p.add_argument("--seeds", type=_ints, default=None, help="seeds for a sweep, e.g. 0-3")
    p.add_argument("--box", type=float, default=32.0, help="floor side L in R (default 32)")
    p.add_argument("--step", type=float, default=None, help="redeposition step in R (default 0.02)")
    p.add_argument("--noise", type=float, default=None,
                   help="relative random perturbation of each move (default 0.01; 0: a deterministic tap map)")
    p.add_argument("--roll", choices=("constant", "proportional"), default=None,
                   help=("rolling speed: 'constant' (default: every moving sphere advances by the step, "
                         "whatever its slope) or 'proportional' (by step * |v*|, in proportion to "
                         "gravity's tangential component; the noise ball scaled alike)"))
    p.add_argument("--inhibit-jumps", action="store_true", help="apply the PRL's jump inhibition")
    p.add_argument("--max-sweeps", type=int, default=5000, help="sweep cap per tap (default 5000)")
    p.add_argument("--skin", type=float, default=None,
                   help="Verlet-list skin in R (default 0 = cell lists; e.g. 0.6)")
    p.add_argument("--gas-phi", type=float, default=0.10,
                   help="packing fraction of the initial random gas (default 0.10)")
    p.add_argument("--save-every", type=int, default=1, help="store positions every k taps (default 1)")
    p.add_argument("--checkpoint-every", type=int, default=100,
                   help="flush outputs and checkpoint every k taps (default 100)")
    p.add_argument("--out", default=None, help="run directory (parent directory for a sweep)")
    p.add_argument("--resume", default=None, metavar="DIR",
                   help="continue the interrupted run in DIR (its run.json gives the parameters)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="dask scheduler address for a sweep (default: local processes)")
    p.add_argument("--workers", type=int, default=None, help="local dask workers for a sweep")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_simulate)

    r = sub.add_parser(
        "randomwalk", help="the PRL's modified 3D random walk fed with a run's Phi(t)",
        description=("Run the modified random walk (step alpha (1/Phi - 1)^(1/3), anticorrelated "
                     "polar angle with noise variance pi (Phi_max - Phi)/(Phi_max - Phi_0)) on the "
                     "Phi(t) of a simulation run; writes the MSD next to the run."))
    r.add_argument("run", metavar="DIR", help="simulation run directory")
    r.add_argument("--walkers", type=int, default=4096, help="number of walkers (default 4096)")
    r.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    r.add_argument("--alpha", type=float, default=None,
                   help="step prefactor in D (default: fitted to the run's mean displacement)")
    r.add_argument("--out", default=None, help="output CSV (default DIR/randomwalk_msd.csv)")
    r.set_defaults(func=_randomwalk)


def _config_from_args(args, eps: float, seed: int):
    from .tap import SimConfig

    kw = dict(n=args.n, taps=args.taps, eps=eps, seed=seed, box=args.box,
              inhibit_jumps=args.inhibit_jumps, max_sweeps=args.max_sweeps, gas_phi=args.gas_phi,
              save_every=args.save_every, checkpoint_every=args.checkpoint_every)
    if args.step is not None:
        kw["step"] = args.step
    if args.noise is not None:
        kw["noise"] = args.noise
    if args.skin is not None:
        kw["skin"] = args.skin
    if args.roll is not None:
        kw["roll"] = args.roll
    return SimConfig(**kw)


def _simulate(args) -> int:
    from tapjump.errors import ParameterError

    if args.resume:
        from .run import simulate
        out = simulate(None, args.resume, resume=True, progress=not args.no_progress,
                       taps=None)
        print(out)
        return 0
    if args.out is None:
        raise ParameterError("--out: no output directory given; add --out DIR (or --resume DIR)")
    seeds = args.seeds if args.seeds is not None else [0 if args.seed is None else args.seed]
    configs = [_config_from_args(args, e, s) for e in args.eps for s in seeds]
    for c in configs:
        c.validate()
    if len(configs) == 1:
        from .run import simulate
        print(simulate(configs[0], args.out, progress=not args.no_progress))
        return 0
    from .sweep import run_sweep
    summary = run_sweep(configs, args.out, scheduler=args.scheduler, workers=args.workers)
    print(summary.to_string(index=False))
    return 0


def _randomwalk(args) -> int:
    from pathlib import Path

    from .randomwalk import random_walk_from_run

    res = random_walk_from_run(args.run, walkers=args.walkers, seed=args.seed, alpha_D=args.alpha)
    out = Path(args.out) if args.out else Path(args.run) / "randomwalk_msd.csv"
    from tapjump.files import atomic_write_text
    atomic_write_text(out, res.to_csv(index=False))
    print(f"alpha = {res.attrs['alpha_D']:.6g} D ({res.attrs['alpha_fit']}); MSD written to {out}")
    return 0
