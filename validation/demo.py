"""The end-to-end demo: simulate a small packing, image it, track it, score it (``tapjump demo``).

Four stages, each the project's own public API:

1. :func:`tapjump.simulation.simulate` taps a small packing (default 256 beads on a
   16 R x 16 R floor, 30 taps at eps = 0.05: early taps of a loose packing
   hold jumps);
2. :func:`tapjump.simulation.render.render_sequence` images the taps around a jump
   with the ``realistic`` preset inside a 5 D container placed over it;
3. :func:`tapjump.validation.validate.validate` tracks the images
   (:func:`tapjump.tracking.track`: dark circles, heights from apparent radii, 3D
   refinement, linking, the jump catalogue) and scores the result against
   the exact truth;
4. it prints the short results table and where the outputs are.

Everything is written under one folder (default ``./tapjump-demo``):
``sim/`` (run directory), ``seq/`` (TIFF sequence with ``truth.parquet``),
``track/`` (positions, jumps, scores, figures) and ``demo.json`` (this
configuration).  A finished simulation with the same configuration is reused.
While it simulates and renders, a second process compiles the tracker's kernels
(:mod:`tapjump.tracking.warmup`), which a first run would otherwise compile in the
tracking stage.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from tapjump.config import Config

from .validate import summary_table, validate

__all__ = ["DemoConfig", "run_demo"]


@dataclass(frozen=True)
class DemoConfig(Config):
    """Parameters of the demo (saved as ``demo.json``).

    Attributes
    ----------
    n : int
        Beads simulated.
    box : float
        Floor side in bead radii R (periodic in x and y).
    taps : int
        Taps simulated.
    eps : float
        Dilation per tap.
    seed : int
        Simulation and noise seed.
    preset : str
        Render preset (``realistic``: 24 x 12 x 12 um voxels, PSF 24/12 um, shot + read noise).
    container_diameter_um : float
        Diameter of the imaged cylinder, micrometres.
    extra_taps : int
        Taps imaged after the jump (linking across more than one step).
    """

    _what = "demo parameters"

    n: int = 256
    box: float = 16.0
    taps: int = 30
    eps: float = 0.05
    seed: int = 1
    preset: str = "realistic"
    container_diameter_um: float = 3000.0
    extra_taps: int = 1



def _sim_done(path: Path, cfg) -> bool:
    try:
        meta = json.loads((path / "run.json").read_text())
    except (OSError, ValueError):
        return False
    if meta.get("config") != cfg.to_dict():
        return False
    import pandas as pd

    try:
        phi = pd.read_csv(path / "phi.csv")
    except (OSError, ValueError):
        return False
    return len(phi) and int(phi["tap"].max()) >= cfg.taps


def _say(quiet, *a):
    if not quiet:
        print(*a, flush=True)


def run_demo(config: DemoConfig | None = None, out="tapjump-demo", *, progress: bool = True, quiet: bool = False):
    """Run the demo and return its results.

    Parameters
    ----------
    config : DemoConfig, optional
    out : path-like
        Output folder (created).
    progress : bool
        Progress bars for the simulation and the tracker.
    quiet : bool
        Print nothing.

    Returns
    -------
    (ValidationResult, dict)
        The scored tracking and the stage times in seconds, with the part of
        them numba spent compiling (0 once its cache holds the kernels).
    """
    from tapjump.compiletime import compile_timer

    with compile_timer() as ct:
        res, seconds = _run_demo(config, out, progress=progress, quiet=quiet)
    seconds["numba compilation (within the above)"] = ct.seconds
    return res, seconds


def _run_demo(config, out, *, progress: bool, quiet: bool):
    from tapjump.files import atomic_write_text
    from tapjump.outputs import claim_workspace
    from tapjump.tracking.warmup import start_background

    config = config or DemoConfig()
    out = Path(out)
    claim_workspace(out, "demo", config.to_dict())
    atomic_write_text(out / "demo.json", json.dumps(config.to_dict(), indent=2))
    # the tracker's kernels compile in a second process while this one simulates and renders (on a first run
    # most of the demo's time is numba compiling, one kernel at a time); a cached run finishes it in seconds
    warm = start_background()
    try:
        return _stages(config, out, warm, progress=progress, quiet=quiet)
    finally:
        if warm is not None and warm.poll() is None:
            warm.terminate()
            warm.wait()


def _stages(config, out, warm, *, progress: bool, quiet: bool):
    from tapjump.simulation import SimConfig, simulate
    from tapjump.simulation.render import RenderParams, choose_around_jumps, load_positions, render_sequence

    seconds = {}

    t0 = time.perf_counter()
    sim_cfg = SimConfig(n=config.n, taps=config.taps, eps=config.eps, seed=config.seed, box=config.box,
                        checkpoint_every=10)
    sim_dir = out / "sim"
    if _sim_done(sim_dir, sim_cfg):
        _say(quiet, f"[1/3] simulation: reusing {sim_dir}")
    else:
        if sim_dir.exists():
            shutil.rmtree(sim_dir)
        _say(quiet, f"[1/3] simulating {config.n} beads, {config.taps} taps at eps = {config.eps} ...")
        simulate(sim_cfg, sim_dir, progress=progress and not quiet)
    seconds["simulate"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    params = RenderParams.preset(config.preset, container_diameter_um=config.container_diameter_um,
                                 seed=config.seed)
    source = load_positions(sim_dir, diameter_um=params.diameter_um)
    axis, taps, window, n_jumps = choose_around_jumps(source, 1, params)
    stored = set(int(t) for t in source.taps)
    taps = list(taps)
    for _ in range(config.extra_taps):
        if taps[-1] + 1 in stored:
            taps.append(taps[-1] + 1)
    params = params.replace(container_axis_yx_um=tuple(float(a) for a in axis))
    seq_dir = out / "seq"
    _say(quiet, f"[2/3] rendering taps {taps[0]}-{taps[-1]} ({params.name} preset, a "
                f"{config.container_diameter_um / params.diameter_um:.0f} D container over a jump) ...")
    render_sequence(source, seq_dir, params=params, window=window, taps=taps, overwrite=True)   # the demo's own
    seconds["render"] = time.perf_counter() - t0

    _say(quiet, "[3/3] tracking and scoring against the truth ...")
    if warm is not None:
        try:
            warm.wait(timeout=600)   # its kernels, once in numba's cache, are loaded instead of compiled again
        except subprocess.TimeoutExpired:
            pass
    res = validate(seq_dir, out / "track", progress=progress and not quiet, overwrite=True)
    seconds["track"] = res.seconds
    seconds["score"] = time.perf_counter() - t0 - seconds["render"] - res.seconds
    return res, seconds


def format_report(res, seconds: dict, out) -> str:
    """The text ``tapjump demo`` prints: results table, jumps, stage times, outputs."""

    table = summary_table(res.score)
    width = max(len(q) for q in table["quantity"])
    lines = ["", "tapjump demo: tracker against ground truth", "-" * (width + 12)]
    lines += [f"{q:<{width}}  {v}" for q, v in zip(table["quantity"], table["value"])]
    lines.append("-" * (width + 12))
    j = res.jumps
    if len(j):
        lines.append("jump catalogue:")
        for r in j.itertuples():
            lines.append(f"  tap {int(r.tap)}, bead {int(r.particle)}: {r.d_D:.2f} D "
                         f"({'down' if bool(r.downward) else 'up'}), {r.ratio:.0f}x its layer's mean step")
    lines.append("time (s): " + ", ".join(f"{k} {v:.1f}" for k, v in seconds.items()))
    out = Path(out)
    lines += ["outputs:",
              f"  {out / 'sim'}     simulation run (phi.csv, positions.zarr, jumps.parquet)",
              f"  {out / 'seq'}     rendered TIFF stacks + truth.parquet",
              f"  {out / 'track'}   positions.parquet, jumps.parquet, score.csv, score.md",
              f"  plots: {out / 'track' / 'validation.png'}, {out / 'track' / 'detections.png'}"]
    return "\n".join(lines)
