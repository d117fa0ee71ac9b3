"""The paper's results in one command: ``tapjump paper``.

Reproduces the simulation part of Ribiere, Richard, Delannay, Bideau, Toiya and
Losert, "Effect of rare events on out of equilibrium relaxation" (PRL; figs. 2-5)
with tapjump's own simulator, renderer and tracker:

1. **Simulations** (:func:`run_simulations`): the tapping model with and
   without jump inhibition (eps = 0.05, N = 4096, 10^4 taps), ``seeds`` runs
   per mode, one simulation per dask worker (the ``processes`` scheduler).
   Each run lives in ``DIR/runs/<mode>_seed<k>`` and reuses
   :func:`tapjump.simulation.simulator.run.simulate`'s checkpoints: a finished run is skipped,
   an interrupted one resumed, so the command can be rerun at any time.
2. **Analysis** (:mod:`tapjump.validation.paper.analysis`): one pass over each
   finished run's stored positions gives the MSD, the per-tap x-displacement
   histogram of the bulk beads, the sign of dz of every large displacement and
   the trajectory of a bead that jumps; the random-walk model
   (:mod:`tapjump.simulation.simulator.randomwalk`) is fitted to each run.  Per-run results are
   cached under ``DIR/analysis/``.
3. **Images** (:mod:`tapjump.validation.paper.segment`): a few taps of one run around
   a jump are rendered with the ``realistic`` preset in a small container
   (a few hundred beads) and tracked; the tracker's displacements give the
   image-based histogram of fig. 2.
4. **Report**: ``DIR/report.md`` with the figures under ``DIR/figures/``, the
   numbers in ``DIR/results.json`` and ``DIR/phi_table.csv``, and the
   parameters (:class:`PaperConfig`) in ``DIR/paper.json``.

Statistics: :mod:`tapjump.validation.paper.stats`.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import pandas as pd

from tapjump.errors import SequenceError
from tapjump.files import atomic_write_text
from tapjump.simulation.simulator.run import simulate
from tapjump.simulation.simulator.tap import SimConfig
from tapjump.validation.paper.config import MODES, PaperConfig, _checkpoint_tap, run_dir, run_status
from tapjump.validation.paper.report import build_report

__all__ = ["paper", "run_simulations"]

def _simulate_task(cfg_dict: dict, path: str) -> dict:
    """One dask task: start, resume (extending to ``cfg.taps`` if needed) or skip one run."""
    cfg = SimConfig.from_dict(cfg_dict)
    p = Path(path)
    t0 = time.perf_counter()
    status, tap = run_status(p, cfg)
    try:
        if status == "missing":
            simulate(cfg, p, progress=False)
        elif status == "partial":
            if not (p / "checkpoint.npz").exists():
                raise SequenceError(p, "run.json but no checkpoint: the run died before its first flush",
                                    "delete the directory so it is simulated again")
            saved_taps = json.loads((p / "run.json").read_text())["config"]["taps"]
            simulate(None, p, resume=True, progress=False,
                     taps=cfg.taps if saved_taps != cfg.taps else None)
    except Exception as exc:  # reported, the other runs go on
        return {"run": p.name, "before": status, "after": run_status(p, cfg)[0], "seconds": time.perf_counter() - t0,
                "error": f"{exc.__class__.__name__}: {exc}", "pid": os.getpid()}
    return {"run": p.name, "before": status, "after": "done", "seconds": time.perf_counter() - t0, "error": "",
            "pid": os.getpid()}


class _TapWatcher(threading.Thread):
    """Updates a tqdm bar with the taps done (read from the checkpoints) while the workers run."""

    def __init__(self, paths, total: int, progress: bool, every_s: float = 5.0):
        super().__init__(daemon=True)
        from tqdm.auto import tqdm

        self.paths = list(paths)
        self.stop = threading.Event()
        self.every = every_s
        self.bar = tqdm(total=total, unit="tap", desc="simulate", disable=not progress, dynamic_ncols=True)
        self._update()

    def _update(self):
        done = 0
        for p in self.paths:
            try:
                done += _checkpoint_tap(p)
            except (OSError, ValueError, KeyError):
                pass
        self.bar.n = done
        self.bar.refresh()

    def run(self):
        while not self.stop.wait(self.every):
            self._update()

    def close(self):
        self.stop.set()
        self._update()
        self.bar.close()


def run_simulations(cfg: PaperConfig, out, *, workers: int | None = None, progress: bool = True) -> pd.DataFrame:
    """Run every (mode, seed) simulation that is not finished, in parallel on dask.

    Parameters
    ----------
    cfg : PaperConfig
    out : path-like
        Report directory; runs go to ``out/runs/<mode>_seed<k>``: seeds below
        ``cfg.seeds`` run ``cfg.taps`` taps, the further early-compaction seeds
        up to ``cfg.compaction_seeds`` run ``cfg.compaction_taps``.
    workers : int, optional
        Parallel simulations (dask worker processes; default: the CPU cores).
    progress : bool
        tqdm bar of the taps done over all runs.

    Returns
    -------
    DataFrame
        One row per run: ``run, mode, seed, before, after, seconds, error, pid``
        (``before``: missing / partial / done; a done run is not touched; ``pid``:
        the worker process that ran it, 0 for a run not touched).
    """
    import dask

    cfg.validate()
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    rows, todo = [], []
    for mode in MODES:
        for seed in range(cfg.all_seeds):
            sc = cfg.sim_config(mode, seed)
            p = run_dir(out, mode, seed)
            status, tap = run_status(p, sc)  # fails early on a mismatched run
            row = {"run": p.name, "mode": mode, "seed": seed, "before": status, "after": status,
                   "seconds": 0.0, "error": "", "pid": 0}
            rows.append(row)
            if status != "done":
                todo.append((row, sc, p))
    todo.sort(key=lambda item: (item[0]["seed"], MODES.index(item[0]["mode"])))  # seed 1 of both modes first
    if todo:
        nw = max(1, min(int(workers or os.cpu_count() or 1), len(todo)))
        # explicit keys: the local scheduler starts independent tasks from the largest key down
        # (random keys would give a random order), so the first run to do gets the largest
        n = len(todo)
        tasks = [dask.delayed(_simulate_task, pure=False)(sc.to_dict(), str(p),
                                                          dask_key_name=f"simulate-{n - 1 - i:04d}-{p.name}")
                 for i, (_, sc, p) in enumerate(todo)]
        watcher = _TapWatcher([p for _, _, p in todo], total=sum(sc.taps for _, sc, _ in todo), progress=progress)
        watcher.start()
        try:
            # chunksize 1: dask batches 6 tasks per worker by default, which would run them one after another
            results = dask.compute(*tasks, scheduler="processes", num_workers=nw, chunksize=1)
        finally:
            watcher.close()
        for (row, _, _), res in zip(todo, results):
            row.update({k: res[k] for k in ("before", "after", "seconds", "error", "pid")})
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------------------------------- the command
def paper(cfg: PaperConfig, out, *, workers: int | None = None, progress: bool = True,
          simulate: bool = True, segment: bool = True) -> Path:
    """Simulate (resumably), analyse, render and track a segment, and write the report.

    Parameters
    ----------
    cfg : PaperConfig
    out : path-like
        Report directory (``report.md``, ``paper.json``, ``results.json``,
        ``phi_table.csv``, ``figures/``, ``runs/``, ``analysis/``, ``segment/``).
    workers : int, optional
        Parallel simulations (default: the CPU cores).
    progress : bool
        Progress bars.
    simulate : bool
        False: report from the runs already finished (nothing is simulated).
    segment : bool
        False: skip rendering and tracking.

    Returns
    -------
    Path
        ``out/report.md``.
    """
    cfg.validate()
    out = Path(out)
    from tapjump.outputs import claim_workspace

    claim_workspace(out, "paper", cfg.to_dict())
    atomic_write_text(out / "paper.json", json.dumps(cfg.to_dict(), indent=2))
    t0 = time.perf_counter()
    if simulate:
        sims = run_simulations(cfg, out, workers=workers, progress=progress)
    else:
        sims = pd.DataFrame([{"run": run_dir(out, m, s).name, "mode": m, "seed": s,
                              "before": run_status(run_dir(out, m, s), cfg.sim_config(m, s))[0],
                              "seconds": 0.0, "error": ""} for m in MODES for s in range(cfg.all_seeds)])
        sims["after"] = sims["before"]
    t_sim = time.perf_counter() - t0
    return build_report(cfg, out, sims, progress=progress, segment=segment,
                                      timings={"simulate_s": t_sim})
