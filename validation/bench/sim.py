"""Tap simulator speed: cost per tap against N (floor grown with N) and against pile height."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default="1024:16,4096:32,16384:64",
                        help="N:floor pairs at constant pile height (default 1024:16,4096:32,16384:64)")
    parser.add_argument("--heights", default="512,1024,2048,4096",
                        help="N values on the fixed --height-floor for cost vs pile height")
    parser.add_argument("--height-floor", type=float, default=16.0, help="floor side for --heights (R)")
    parser.add_argument("--taps", type=int, default=20, help="timed taps per repeat (default 20)")
    parser.add_argument("--warmup", type=int, default=10, help="untimed taps first (default 10)")
    parser.add_argument("--repeats", type=int, default=3, help="repeats; the median is reported")
    parser.add_argument("--eps", type=float, default=0.05, help="dilation (default 0.05)")
    parser.add_argument("--step", type=float, default=None, help="redeposition step R (default: model's)")
    parser.add_argument("--noise", type=float, default=None, help="move noise (default: model's)")
    parser.add_argument("--out", default=None, help="also write the figures as JSON here")


def _cost(n, box, args, seed=0):
    import time

    import numpy as np

    from tapjump.simulation.simulator.tap import SimConfig, do_tap, initial_packing

    kw = {}
    if args.step is not None:
        kw["step"] = args.step
    if args.noise is not None:
        kw["noise"] = args.noise
    cfg = SimConfig(n=n, box=box, eps=args.eps, seed=seed, gas_phi=0.3, **kw)
    st, _ = initial_packing(cfg)
    for _ in range(args.warmup):
        do_tap(cfg, st)
    per = []
    sweeps = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        for _ in range(args.taps):
            r = do_tap(cfg, st)
            sweeps.append(r.row["sweeps"])
        per.append((time.perf_counter() - t0) / args.taps)
    return float(np.median(per)), float(np.median(sweeps)), per


def run(args) -> int:
    import json
    import platform

    import numpy as np

    from tapjump.simulation.simulator.tap import SimConfig, do_tap, initial_packing

    # compile once outside the timings
    c = SimConfig(n=64, box=8.0, gas_phi=0.3)
    s, _ = initial_packing(c)
    do_tap(c, s)
    res = {"machine": platform.platform(), "cpus": __import__("os").cpu_count(),
           "taps": args.taps, "repeats": args.repeats, "eps": args.eps, "scaling": [], "height": []}
    print(f"{'N':>7} {'floor R':>8} {'s/tap':>9} {'us/tap/sphere':>14} {'sweeps':>7}")
    for item in args.sizes.split(","):
        n, box = item.split(":")
        t, sw, per = _cost(int(n), float(box), args)
        res["scaling"].append({"N": int(n), "floor_R": float(box), "s_per_tap": t, "sweeps": sw,
                               "repeats_s_per_tap": per})
        print(f"{int(n):>7} {float(box):>8.0f} {t:>9.4f} {1e6 * t / int(n):>14.2f} {sw:>7.0f}", flush=True)
    if len(res["scaling"]) >= 2:
        ns = np.log([r["N"] for r in res["scaling"]])
        ts = np.log([r["s_per_tap"] for r in res["scaling"]])
        res["exponent"] = float(np.polyfit(ns, ts, 1)[0])
        print(f"fitted exponent: cost per tap ~ N^{res['exponent']:.2f} (target 1)")
    if args.heights:
        print(f"\ncost vs pile height at floor {args.height_floor:g} R")
        print(f"{'N':>7} {'height R':>9} {'s/tap':>9} {'sweeps':>7}")
        for n in [int(x) for x in args.heights.split(",")]:
            t, sw, per = _cost(n, args.height_floor, args)
            h = n * 4.0 / 3.0 * np.pi / (args.height_floor ** 2 * 0.56)
            res["height"].append({"N": n, "height_R": h, "s_per_tap": t, "sweeps": sw})
            print(f"{n:>7} {h:>9.1f} {t:>9.4f} {sw:>7.0f}", flush=True)
    if args.out:
        from tapjump.files import atomic_write_text
        atomic_write_text(args.out, json.dumps(res, indent=2))
    return 0
