"""Tracker run time against error on rendered sequences, with trackpy's 3D locate + link on the same stacks."""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

__all__ = ["trackpy_baseline", "run_tracker", "add_arguments", "run"]


def _odd(v: float) -> int:
    """The odd integer nearest ``v`` (ties go up)."""
    k = int(math.floor(v))
    if k % 2 == 1:
        return k if v - k <= 1 else k + 2
    return k + 1


def trackpy_baseline(seq, *, diameter_um: float, mass_percentile: float = 30.0, search_range_D: float = 0.6):
    """trackpy 0.7 ``locate`` on the inverted stacks and ``link`` in micrometres, as the tracker issue fixes it.

    Diameter: the odd integer nearest D/voxel per axis; separation 0.8 D;
    ``minmass`` the ``mass_percentile`` of the first tap's masses with no
    threshold (tuning: the percentile is the one knob; 30 keeps the beads and
    drops the fluid pockets between them on the realistic preset).

    Returns
    -------
    positions : DataFrame
        ``tap, particle, x_um, y_um, z_um`` (+ trackpy's columns).
    seconds : list of float
        ``locate`` time per tap.
    """
    import warnings

    import numpy as np
    import pandas as pd
    import trackpy as tp

    tp.quiet()
    dz, dy, dx = seq.voxel_um
    oz, oy, ox = seq.origin_um
    diam = (_odd(diameter_um / dz), _odd(diameter_um / dy), _odd(diameter_um / dx))
    sep = tuple(0.8 * diameter_um / v for v in (dz, dy, dx))
    frames, seconds, minmass = [], [], None
    for i in range(len(seq)):
        img = seq[i]
        inv = (img.max() - img).astype(np.float32)
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if minmass is None:
                probe = tp.locate(inv, diam, separation=sep, preprocess=True, characterize=False)
                minmass = float(np.percentile(probe["mass"], mass_percentile)) if len(probe) else 0.0
            f = tp.locate(inv, diam, separation=sep, minmass=minmass, preprocess=True, characterize=False)
        seconds.append(time.perf_counter() - t0)
        f["tap"] = int(seq.taps[i])
        f["frame"] = i
        frames.append(f)
    df = pd.concat(frames, ignore_index=True)
    df["x_um"] = ox + df["x"] * dx
    df["y_um"] = oy + df["y"] * dy
    df["z_um"] = oz + df["z"] * dz
    lk = df[["x_um", "y_um", "z_um", "frame"]].rename(columns={"x_um": "x", "y_um": "y", "z_um": "z"})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        linked = tp.link(lk, search_range=search_range_D * diameter_um, memory=3, pos_columns=["z", "y", "x"])
    df["particle"] = linked["particle"].to_numpy()
    return df, seconds


def run_tracker(seq, *, config=None, out=None):
    """Run :func:`tracking.track`; return positions, jumps and the per-tap seconds (cold first, then warm)."""
    from tracking import TrackConfig, track

    res = track(seq, out, config=config or TrackConfig(), progress=False)
    secs = [t["seconds"] for t in res.run["taps"]]
    modes = [t["mode"] for t in res.run["taps"]]
    return res, secs, modes


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sequences", nargs="+", help="rendered sequence folders (with truth.parquet)")
    p.add_argument("--out", default="bench-track", help="folder for the table, plot and tracker outputs")
    p.add_argument("--psf-um", help="PSF sigma_z,sigma_xy in µm given to the tracker (default: fitted)")
    p.add_argument("--no-trackpy", action="store_true", help="skip the trackpy baseline")


def run(args) -> int:
    import numpy as np
    import pandas as pd

    from acquisition import open_sequence
    from tracking import TrackConfig

    from .score import score

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    psf = tuple(float(v) for v in args.psf_um.split(",")) if args.psf_um else None
    rows = []
    for sp in args.sequences:
        seq = open_sequence(sp)
        truth = pd.read_parquet(Path(sp) / "truth.parquet")
        D = seq.diameter_um or 600.0
        settings = [("tapjump", TrackConfig(psf_sigma_um=psf)),
                    ("tapjump cold", TrackConfig(psf_sigma_um=psf, warm_start=False)),
                    ("tapjump fast", TrackConfig(psf_sigma_um=psf, n_sweeps=1, n_iter=4))]
        for name, cfg in settings:
            res, secs, modes = run_tracker(seq, config=cfg, out=out / f"{Path(sp).name}-{name.replace(' ', '_')}")
            sc = score(res.positions, truth, diameter_um=D, voxel_um=seq.voxel_um, origin_um=seq.origin_um,
                       jumps=res.jumps)
            warm = [s for s, m in zip(secs, modes) if m == "warm"]
            rows.append(_row(sp, seq, name, secs[0], np.median(warm) if warm else math.nan, sc, D))
        if not args.no_trackpy:
            pos, secs = trackpy_baseline(seq, diameter_um=D)
            sc = score(pos, truth, diameter_um=D, voxel_um=seq.voxel_um, origin_um=seq.origin_um)
            rows.append(_row(sp, seq, "trackpy 0.7", secs[0], float(np.median(secs[1:])) if len(secs) > 1 else math.nan,
                             sc, D))
    table = pd.DataFrame(rows)
    table.to_csv(out / "bench_track.csv", index=False)
    (out / "bench_track.md").write_text(_markdown(table))
    _pareto(table, out / "pareto.png")
    print(_markdown(table))
    print(f"wrote {out / 'bench_track.csv'}, {out / 'bench_track.md'}, {out / 'pareto.png'}")
    return 0


def _row(sp, seq, name, first_s, warm_s, sc, D):
    rmse = math.sqrt(sum(sc.value(f"rmse_{a}") ** 2 for a in "xyz") / 3) / D
    return {"sequence": Path(sp).name, "shape": "x".join(map(str, seq.shape)), "method": name,
            "first_tap_s": first_s, "warm_tap_s": warm_s, "recall": sc.value("recall"),
            "precision": sc.value("precision"), "rmse_x_D": sc.value("rmse_x_D"), "rmse_y_D": sc.value("rmse_y_D"),
            "rmse_z_D": sc.value("rmse_z_D"), "rmse_D": rmse}


def _markdown(table) -> str:
    cols = list(table.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in table.itertuples(index=False):
        lines.append("| " + " | ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in r) + " |")
    return "\n".join(lines) + "\n"


def _pareto(table, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for (seqname, method), g in table.groupby(["sequence", "method"]):
        t = g["warm_tap_s"].fillna(g["first_tap_s"])
        ax.scatter(t, g["rmse_D"], marker="x" if method.startswith("trackpy") else "o", label=f"{method} ({seqname})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("seconds per stack (warm taps; first tap for trackpy and cold)")
    ax.set_ylabel("centre RMSE (D)")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
