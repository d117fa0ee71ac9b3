"""Parameter sweeps: independent simulation runs as dask tasks, and their summary table.

Each (eps, seed) run is one task writing its own run directory
``OUT/eps{eps}_seed{seed}[_inhibit]``; a task that finds a finished run there
reuses it, one with a checkpoint resumes it.  Local processes by default
(one thread each: the kernels are serial), or an existing cluster by address.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from tapjump.files import atomic_write_text

from .run import load_run, simulate
from .tap import SimConfig

__all__ = ["run_sweep", "run_one", "summarize", "run_name"]


def run_name(cfg) -> str:
    """Directory name of a sweep member."""
    return f"eps{cfg.eps:g}_seed{cfg.seed}" + ("_inhibit" if cfg.inhibit_jumps else "")


def run_one(cfg_dict: dict, out: str) -> dict:
    """Run (or resume, or reuse) one simulation; returns its summary row."""

    cfg = SimConfig.from_dict(cfg_dict)
    out = Path(out)
    if (out / "checkpoint.npz").exists():
        run = load_run(out)
        if int(run.phi["tap"].max()) < cfg.taps:
            simulate(None, out, resume=True, progress=False)
    else:
        simulate(cfg, out, progress=False)
    return summarize(out)


def summarize(out) -> dict:
    """Final Phi and jump counts of a run directory."""

    run = load_run(out)
    phi = run.phi
    c = run.config
    last = phi.iloc[-max(1, len(phi) // 100):]
    return {
        "run": Path(out).name, "eps": c.eps, "seed": c.seed, "inhibit": c.inhibit_jumps,
        "taps": int(phi["tap"].max()), "phi0": float(phi["phi_bulk"].iloc[0]),
        "phi_final": float(last["phi_bulk"].mean()),
        "jumps_020": int(phi["jumps_020"].sum()), "jumps_025": int(phi["jumps_025"].sum()),
        "jumps_035": int(phi["jumps_035"].sum()),
        "jumps_025_first250": int(phi.loc[phi["tap"] <= 250, "jumps_025"].sum()),
        "jumps_025_bulk": int(phi["jumps_025_bulk"].sum()) if "jumps_025_bulk" in phi else -1,
        "capped_taps": int(phi["capped"].astype(bool).sum()),
    }


def run_sweep(configs, out, *, scheduler: str | None = None, workers: int | None = None) -> pd.DataFrame:
    """Run every configuration as an independent dask task; write ``OUT/summary.csv``.

    Parameters
    ----------
    configs : list of SimConfig
        Validated before any task starts.
    out : path-like
        Parent directory of the run directories.
    scheduler : str, optional
        Address of an existing dask scheduler; default a local cluster of processes.
    workers : int, optional
        Local workers (default: the number of CPU cores).

    Returns
    -------
    DataFrame
        One row per run (see :func:`summarize`), also in ``OUT/summary.csv``.
    """
    from dask.distributed import Client, LocalCluster, as_completed

    for c in configs:
        c.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "sweep.json", json.dumps([c.to_dict() for c in configs], indent=2))
    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        import os
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                               processes=True, dashboard_address=":0")
        client = Client(cluster)
    try:
        futs = [client.submit(run_one, c.to_dict(), str(out / run_name(c)), pure=False)
                for c in configs]
        rows = []
        from tqdm.auto import tqdm
        for fut in tqdm(as_completed(futs), total=len(futs), desc="sweep", unit="run"):
            rows.append(fut.result())
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    df = pd.DataFrame(rows).sort_values(["inhibit", "eps", "seed"]).reset_index(drop=True)
    atomic_write_text(out / "summary.csv", df.to_csv(index=False))
    agg = df.groupby(["eps", "inhibit"]).agg(
        runs=("seed", "size"), phi_final=("phi_final", "mean"), phi_final_sd=("phi_final", "std"),
        jumps_025=("jumps_025", "mean")).reset_index()
    atomic_write_text(out / "summary_by_eps.csv", agg.to_csv(index=False))
    return df
