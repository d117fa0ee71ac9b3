"""Scale-out: the same tap sequence tracked by 1, 2, ... local dask worker processes and on a running scheduler.

``tapjump bench dask [SEQ] [--scene large] [--taps 100] [--workers 1,2] [--scheduler ADDRESS] [--fast] --out DIR``
renders a synthetic scene of :data:`tapjump.validation.bench.track.SCENES` (a jittered dense packing,
cage-sized steps each tap) as a compressed zarr sequence in ``DIR/scene.zarr`` (kept for the next run;
or takes the sequence ``SEQ``), then times ``tapjump track`` on it, each run a fresh process into a
fresh folder of a temporary ``DIR/bench-dask-runs-*`` (removed at the end):

- once per worker count of ``--workers`` (1 runs in the process itself, more start a ``LocalCluster``
  of that many single-thread processes: the taps split into as many blocks, each starting cold);
- with ``--scheduler ADDRESS``: once on that scheduler, and once more with ``--scheduler synchronous``,
  the same blocks one after another in one process, which the distributed run must reproduce exactly.

Outputs in ``DIR``: ``bench_dask.json`` (every figure, the machine, the settings), ``bench_dask.md``.
Each row: wall seconds of the process (import, cluster start and linking included), the tracking
seconds ``run.json`` records, seconds per tap, speed-up against the first row, the peak RSS of the
tracking process (for dask runs the client's; the workers' are not counted) and the largest
difference of the positions from the 1-worker run (um; blocks after the first start cold, so they
meet the serial run's optimum within the fit tolerance, not to the bit).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tapjump.validation.bench.track import machine_info, markdown, render_scene

__all__ = ["bench_dask", "add_arguments", "run"]

# runs `tapjump track ...` in this process and prints its peak RSS (VmHWM, bytes) as the last stdout line
_WRAPPER = r"""
import json, math, sys
from tapjump.cli import main
from tapjump.validation.bench.track import peak_rss_mib
rc = main(sys.argv[1:])
mib = peak_rss_mib()
print(json.dumps({"rc": rc, "peak_rss": 0 if math.isnan(mib) else mib * 2**20}))
sys.exit(rc)
"""


def _scene_sequence(out: Path, scene: str, n_taps: int, seed: int) -> Path:
    """The benchmark's zarr sequence in ``out/scene.zarr``, rendered unless already complete."""
    return render_scene(scene, out / "scene.zarr", n_taps=n_taps, seed=seed, format="zarr")


def _track_once(seq: Path, run_dir: Path, *, workers: int, scheduler: str | None, extra: list[str]) -> dict:
    """One ``tapjump track`` process into the new folder ``run_dir``: wall seconds, run.json figures, peak RSS."""
    cmd = [sys.executable, "-c", _WRAPPER, "track", str(seq), "--out", str(run_dir), "--quiet",
           "--workers", str(workers), *extra]
    if scheduler:
        cmd += ["--scheduler", scheduler]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"tapjump track failed (exit {proc.returncode}) on {seq}:\n{proc.stderr[-3000:]}")
    rss = json.loads(proc.stdout.strip().splitlines()[-1])["peak_rss"]
    run = json.loads((run_dir / "run.json").read_text())
    return {"wall_s": wall, "track_s": float(run["summary"]["seconds"]),
            "compile_s": float(run["summary"].get("compile_seconds", 0.0)),
            "n_taps": len(run["taps"]), "n_positions": int(run["summary"]["n_positions"]),
            "n_jumps": int(run["summary"]["n_jumps"]), "peak_rss_mib": rss / 2**20,
            "blocks": sum(t["mode"] == "cold" for t in run["taps"])}


def _positions(run_dir: Path):
    import pandas as pd

    p = pd.read_parquet(run_dir / "positions.parquet")
    return p.sort_values(["tap", "x_um", "y_um", "z_um"], ignore_index=True)


def _max_diff_um(a, b) -> float:
    """Largest coordinate difference (um) between two runs' positions, matched per tap by nearest centre."""
    import numpy as np
    from scipy.spatial import cKDTree

    if len(a) != len(b):
        return float("inf")
    worst = 0.0
    for tap, ga in a.groupby("tap"):
        gb = b[b.tap == tap]
        pa, pb = ga[["x_um", "y_um", "z_um"]].to_numpy(), gb[["x_um", "y_um", "z_um"]].to_numpy()
        if len(pa) != len(pb):
            return float("inf")
        if len(pa):
            d, _ = cKDTree(pb).query(pa)
            worst = max(worst, float(np.max(d)))
    return worst


def bench_dask(out, *, sequence=None, scene: str = "large", n_taps: int = 100, workers=(1, 2),
               scheduler: str | None = None, fast: bool = False, psf_um=None, seed: int = 0,
               progress: bool = True) -> dict:
    """Time ``tapjump track`` on one sequence with each worker count (and on ``scheduler``); return the report.

    Parameters
    ----------
    out : path-like
        Benchmark folder (created): ``scene.zarr`` (unless ``sequence``), ``runs/``,
        ``bench_dask.json``, ``bench_dask.md``.
    sequence : path-like, optional
        A sequence to track instead of the rendered scene.
    scene : str
        Scene of :data:`tapjump.validation.bench.track.SCENES` to render.
    n_taps : int
        Taps of the rendered scene.
    workers : sequence of int
        Worker counts to time, the first the reference of the speed-ups and differences.
    scheduler : str, optional
        Address of a running dask scheduler to time as well, with its in-process
        reference (``--scheduler synchronous``) and the check that both agree exactly.
    fast : bool
        Track with ``--fast``.
    psf_um : (float, float), optional
        ``--psf-um`` (sigma_z, sigma_xy) in um; None fits it on each block's first tap.
    seed : int
        Noise seed of the render.
    progress : bool
        Print a line per run.

    Returns
    -------
    dict
        ``rows`` (one per run: ``label, workers, wall_s, track_s, s_per_tap, speedup, peak_rss_mib,
        max_diff_um, ...``), ``identical`` (scheduler run against its in-process reference, or None),
        the sequence, the settings and the machine.
    """
    import pandas as pd

    from tapjump.acquisition import open_sequence
    from tapjump.errors import ParameterError
    from tapjump.files import atomic_write_text

    workers = [int(w) for w in workers]
    if not workers or min(workers) < 1:
        raise ParameterError(f"workers={workers!r}: give worker counts >= 1, e.g. --workers 1,2")
    out = Path(out).resolve()     # absolute: a scheduler's workers may run in another folder
    out.mkdir(parents=True, exist_ok=True)
    if sequence is None:
        t0 = time.perf_counter()
        seq = _scene_sequence(out, scene, n_taps, seed)
        render_s = time.perf_counter() - t0
    else:
        seq, render_s = Path(sequence).resolve(), None
    extra = (["--fast"] if fast else []) + (["--psf-um", f"{psf_um[0]},{psf_um[1]}"] if psf_um else [])
    runs_dir = Path(tempfile.mkdtemp(prefix="bench-dask-runs-", dir=out))   # fresh folders: nothing resumed
    plan = [(f"{w} worker{'s' if w > 1 else ''}" + (" (local cluster)" if w > 1 else " (in process)"), w, None)
            for w in workers]
    if scheduler:
        nb = max(max(workers), 2)
        plan += [(f"scheduler {scheduler}", nb, scheduler), (f"{nb} blocks in process (synchronous)", nb, "synchronous")]
    rows, frames = [], {}
    try:
        for i, (label, w, sched) in enumerate(plan):
            run_dir = runs_dir / f"run{i}"
            if progress:
                print(f"[bench dask] {label} ...", flush=True)
            r = _track_once(seq, run_dir, workers=w, scheduler=sched, extra=extra)
            frames[i] = _positions(run_dir)
            r.update(label=label, workers=w, scheduler=sched, s_per_tap=r["wall_s"] / max(r["n_taps"], 1))
            rows.append(r)
            if progress:
                print(f"[bench dask]   {r['wall_s']:.1f} s wall ({r['s_per_tap']:.2f} s per tap), "
                      f"{r['blocks']} block(s), peak RSS {r['peak_rss_mib']:.0f} MiB", flush=True)
    finally:
        shutil.rmtree(runs_dir, ignore_errors=True)
    for i, r in enumerate(rows):
        r["speedup"] = rows[0]["wall_s"] / r["wall_s"]
        r["max_diff_um"] = _max_diff_um(frames[0], frames[i])
    identical = None
    if scheduler:
        a, b = frames[len(rows) - 2], frames[len(rows) - 1]
        identical = bool(a.shape == b.shape and a.equals(b))
    report = {"machine": machine_info(), "sequence": str(seq), "scene": None if sequence else scene,
              "shape": [int(v) for v in open_sequence(seq).shape], "n_taps": rows[0]["n_taps"], "render_s": render_s,
              "settings": {"fast": fast, "psf_um": list(psf_um) if psf_um else None}, "rows": rows,
              "identical": identical}
    atomic_write_text(out / "bench_dask.json", json.dumps(report, indent=2))
    cols = ["label", "blocks", "wall_s", "track_s", "s_per_tap", "speedup", "peak_rss_mib", "max_diff_um"]
    m = report["machine"]
    head = (f"# tapjump bench dask\n\n{m['date_utc']}; {m['cpu']}, {m['cores']} cores. {report['n_taps']} taps of "
            f"{' x '.join(str(v) for v in report['shape'])} voxels, tracked "
            f"{'with --fast' if fast else 'with the default settings'}; wall seconds of the whole process. "
            "Compare timings only within this run.\n\n")
    tail = "" if identical is None else f"\nScheduler run identical to the same blocks in one process: {identical}.\n"
    atomic_write_text(out / "bench_dask.md", head + markdown(pd.DataFrame(rows), cols) + tail)
    return report


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sequence", nargs="?", help="sequence to track (default: render --scene into DIR/scene.zarr)")
    p.add_argument("--scene", default="large", help="scene to render: large (240x500x500, default), realistic, "
                                                    "lowsnr or quick")
    p.add_argument("--taps", type=int, default=100, help="taps of the rendered scene (default 100)")
    p.add_argument("--workers", default="1,2", help="worker counts to time, comma-separated (default 1,2)")
    p.add_argument("--scheduler", help="also time this running dask scheduler (tcp://host:port), and check it "
                                       "reproduces the same blocks run in one process")
    p.add_argument("--fast", action="store_true", help="track with --fast")
    p.add_argument("--psf-um", help="SZ,SXY: the PSF widths in um (default: fitted on each block's first tap)")
    p.add_argument("--seed", type=int, default=0, help="noise seed of the render (default 0)")
    p.add_argument("--out", required=True, help="benchmark folder (the scene is kept there for the next run)")


def run(args) -> int:
    psf = tuple(float(v) for v in args.psf_um.split(",")) if args.psf_um else None
    rep = bench_dask(args.out, sequence=args.sequence, scene=args.scene, n_taps=args.taps,
                     workers=[int(w) for w in args.workers.split(",")], scheduler=args.scheduler,
                     fast=args.fast, psf_um=psf, seed=args.seed)
    print(Path(args.out, "bench_dask.md").read_text())
    print(f"wrote {args.out}/bench_dask.json, bench_dask.md  ({os.cpu_count()} cores)")
    return 0 if rep["identical"] in (None, True) else 1
