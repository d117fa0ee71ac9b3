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

Statistics: a mean over seeds comes with its standard error
s.e. = s / sqrt(n) (s the sample standard deviation, ddof = 1); a difference
of two modes has s.e. sqrt(s.e._a^2 + s.e._b^2).  A difference under two
standard errors is reported as not shown by the data.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from tapjump.config import Config
from tapjump.files import atomic_write_text
from tapjump.errors import ParameterError, SequenceError

__all__ = ["PaperConfig", "MODES", "paper", "run_simulations", "run_status", "run_dir", "mean_se",
           "difference_se", "verdict"]

#: Simulation modes: the PRL's model as is, and with its jump inhibition.
MODES = ("jumps", "inhibit")


@dataclass
class PaperConfig(Config):
    """Every parameter of ``tapjump paper`` (saved as ``DIR/paper.json``).

    Parameters
    ----------
    n : int
        Spheres per simulation (paper: 4096).
    box : float
        Floor side L, in R (paper: 32).
    taps : int
        Taps per simulation (paper: 10^4).
    eps : float
        Dilation parameter (paper: 0.05).
    seeds : int
        Runs per mode, seeds 0 .. seeds - 1 (at least 1; the standard errors
        need 2).
    walkers : int
        Walkers of the random-walk model (paper: 4096).
    final_fraction : float
        The final Phi of a run is its mean over the last ``final_fraction``
        of the taps (paper: taps 9900-10000, 0.01).
    hist_taps : tuple of 2 int
        Taps (inclusive) whose per-tap x displacements of bulk beads build the
        simulated histogram (fig. 2).
    trajectory_taps : int
        The bead of fig. 3 jumps within the first ``trajectory_taps`` taps,
        and its trajectory is drawn over them (paper: 100).
    early_taps : int
        "The first taps" of the paper's jump statement (250).
    render_preset : str
        Renderer preset for the imaged segment.
    render_taps : int
        Images in the segment (the jump's tap in the middle).
    render_container_D : float
        Container diameter of the imaged segment, in D.
    render_height_D : float
        Height of the imaged slab around the jump, in D.
    render_search_taps : int
        The segment's jump is looked for among taps 2 .. this.
    quick : bool
        The small CI version (see :meth:`quick_config`).
    """

    _what = "paper parameters"
    _tuple_fields = ("hist_taps",)


    n: int = 4096
    box: float = 32.0
    taps: int = 10000
    eps: float = 0.05
    seeds: int = 3
    walkers: int = 4096
    final_fraction: float = 0.01
    hist_taps: tuple = (1, 250)
    trajectory_taps: int = 100
    early_taps: int = 250
    render_preset: str = "realistic"
    render_taps: int = 5
    render_container_D: float = 7.0
    render_height_D: float = 4.0
    render_search_taps: int = 250
    quick: bool = False

    @classmethod
    def quick_config(cls, **overrides) -> "PaperConfig":
        """The CI-sized version: N = 256 on an 8 R floor (same pile height), 40 taps, 2 seeds."""
        kw = dict(n=256, box=8.0, taps=40, seeds=2, walkers=512, hist_taps=(1, 40), trajectory_taps=40,
                  early_taps=10, render_taps=3, render_container_D=3.5, render_height_D=3.0,
                  render_search_taps=40, quick=True)
        kw.update(overrides)
        return cls(**kw)

    def validate(self) -> None:
        """Raise :class:`~tapjump.errors.ParameterError` for values that cannot work."""
        if not isinstance(self.seeds, (int, np.integer)) or self.seeds < 1:
            raise ParameterError(f"seeds = {self.seeds!r}: need at least 1 run per mode; give e.g. --seeds 3")
        if self.taps < 2:
            raise ParameterError(f"taps = {self.taps}: need at least 2 taps")
        if not (0 < self.final_fraction <= 1):
            raise ParameterError(f"final_fraction = {self.final_fraction}: must be in (0, 1]")
        a, b = self.hist_taps
        if not (1 <= a <= b <= self.taps):
            raise ParameterError(f"hist_taps = {self.hist_taps}: need 1 <= first <= last <= taps = {self.taps}")
        if self.render_taps < 2:
            raise ParameterError(f"render_taps = {self.render_taps}: need at least 2 images")
        if self.walkers < 1:
            raise ParameterError(f"walkers = {self.walkers}: must be >= 1")
        for name in ("render_container_D", "render_height_D"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"{name} = {getattr(self, name)}: must be > 0")
        for mode in MODES:
            self.sim_config(mode, 0).validate()

    def sim_config(self, mode: str, seed: int):
        """The :class:`~tapjump.simulation.simulator.tap.SimConfig` of run ``mode``, ``seed`` (other parameters: defaults)."""
        from tapjump.simulation.simulator.tap import SimConfig

        if mode not in MODES:
            raise ParameterError(f"mode = {mode!r}: one of {MODES}")
        return SimConfig(n=int(self.n), box=float(self.box), taps=int(self.taps), eps=float(self.eps),
                         seed=int(seed), inhibit_jumps=(mode == "inhibit"))



# ---------------------------------------------------------------------------------------------- statistics
def mean_se(values) -> tuple[float, float]:
    """Mean and standard error of the mean, s / sqrt(n) with s the ddof = 1 standard deviation.

    Parameters
    ----------
    values : array-like
        Per-seed values (NaNs are dropped).

    Returns
    -------
    (mean, se) : tuple of float
        NaN mean for no value; NaN s.e. for fewer than two values.
    """
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), math.nan
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size))


def difference_se(a, b) -> tuple[float, float]:
    """Difference of the means of ``a`` and ``b`` and its standard error sqrt(se_a^2 + se_b^2)."""
    ma, sa = mean_se(a)
    mb, sb = mean_se(b)
    return ma - mb, math.hypot(sa, sb) if (math.isfinite(sa) and math.isfinite(sb)) else math.nan


def verdict(diff: float, se: float, expected_sign: int) -> str:
    """How a measured difference compares with the paper's claimed sign.

    Returns ``"agrees"`` or ``"contradicts"`` when |diff| >= 2 se, ``"the data do not
    show it"`` when |diff| < 2 se, and ``"cannot tell"`` without a standard error.
    """
    if not (math.isfinite(diff) and math.isfinite(se)):
        return "cannot tell (needs at least 2 finished seeds per mode)"
    if abs(diff) < 2.0 * se:
        return "the data do not show it"
    return "agrees" if math.copysign(1, diff) == math.copysign(1, expected_sign) else "contradicts"


# ---------------------------------------------------------------------------------------------- simulations
def run_dir(out, mode: str, seed: int) -> Path:
    """``DIR/runs/<mode>_seed<k>``."""
    return Path(out) / "runs" / f"{mode}_seed{int(seed)}"


def _checkpoint_tap(path: Path) -> int:
    with np.load(path / "checkpoint.npz", allow_pickle=False) as z:
        return int(z["tap"])


def run_status(path, sim_cfg) -> tuple[str, int]:
    """State of one run directory against the configuration it should hold.

    Parameters
    ----------
    path : path-like
        Run directory.
    sim_cfg : SimConfig
        What the run must have been started with.

    Returns
    -------
    (status, taps_done) : tuple
        ``"missing"`` (nothing there), ``"partial"`` (a checkpoint before the
        last tap) or ``"done"``.

    Raises
    ------
    ParameterError
        The directory holds a run with other parameters.
    """
    from tapjump.simulation.simulator.tap import SimConfig

    path = Path(path)
    if not (path / "run.json").exists():
        if path.exists() and any(path.iterdir()):
            raise ParameterError(f"{path}: holds files but no run.json; move it away so the run can start")
        return "missing", 0
    try:
        saved = SimConfig.from_dict(json.loads((path / "run.json").read_text())["config"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SequenceError(path / "run.json", f"cannot read the run parameters ({exc})",
                            "delete the run directory so it is simulated again") from None
    want = dataclasses.replace(sim_cfg, taps=saved.taps)
    if saved != want:
        diff = {k: (v, getattr(sim_cfg, k)) for k, v in saved.to_dict().items()
                if k != "taps" and v != sim_cfg.to_dict()[k]}
        raise ParameterError(f"{path}: holds a run with other parameters (saved, wanted: {diff}); "
                             "use another --out or move the run away")
    if not (path / "checkpoint.npz").exists():
        return "partial", 0
    try:
        tap = _checkpoint_tap(path)
    except (OSError, ValueError, KeyError) as exc:
        raise SequenceError(path / "checkpoint.npz", f"the checkpoint cannot be read ({exc})",
                            "delete the run directory so it is simulated again") from None
    return ("done" if tap >= sim_cfg.taps else "partial"), tap


def _simulate_task(cfg_dict: dict, path: str) -> dict:
    """One dask task: start, resume (extending to ``cfg.taps`` if needed) or skip one run."""
    from tapjump.simulation.simulator.run import simulate
    from tapjump.simulation.simulator.tap import SimConfig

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
                "error": f"{exc.__class__.__name__}: {exc}"}
    return {"run": p.name, "before": status, "after": "done", "seconds": time.perf_counter() - t0, "error": ""}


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
        Report directory; runs go to ``out/runs/<mode>_seed<k>``.
    workers : int, optional
        Parallel simulations (dask worker processes; default: the CPU cores).
    progress : bool
        tqdm bar of the taps done over all runs.

    Returns
    -------
    DataFrame
        One row per run: ``run, mode, seed, before, after, seconds, error``
        (``before``: missing / partial / done; a done run is not touched).
    """
    import dask

    cfg.validate()
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    rows, todo = [], []
    for mode in MODES:
        for seed in range(cfg.seeds):
            sc = cfg.sim_config(mode, seed)
            p = run_dir(out, mode, seed)
            status, tap = run_status(p, sc)  # fails early on a mismatched run
            row = {"run": p.name, "mode": mode, "seed": seed, "before": status, "after": status,
                   "seconds": 0.0, "error": ""}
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
        watcher = _TapWatcher([p for _, _, p in todo], total=cfg.taps * len(todo), progress=progress)
        watcher.start()
        try:
            # chunksize 1: dask batches 6 tasks per worker by default, which would run them one after another
            results = dask.compute(*tasks, scheduler="processes", num_workers=nw, chunksize=1)
        finally:
            watcher.close()
        for (row, _, _), res in zip(todo, results):
            row.update({k: res[k] for k in ("before", "after", "seconds", "error")})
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
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "paper.json", json.dumps(cfg.to_dict(), indent=2))
    t0 = time.perf_counter()
    if simulate:
        sims = run_simulations(cfg, out, workers=workers, progress=progress)
    else:
        sims = pd.DataFrame([{"run": run_dir(out, m, s).name, "mode": m, "seed": s,
                              "before": run_status(run_dir(out, m, s), cfg.sim_config(m, s))[0],
                              "seconds": 0.0, "error": ""} for m in MODES for s in range(cfg.seeds)])
        sims["after"] = sims["before"]
    t_sim = time.perf_counter() - t0
    from tapjump.validation.paper import report as _paper_report

    return _paper_report.build_report(cfg, out, sims, progress=progress, segment=segment,
                                      timings={"simulate_s": t_sim})
