"""``tapjump bench`` with no benchmark name: the simulator, renderer and tracker benchmarks in one report.

Runs :mod:`tapjump.validation.bench.sim`, :mod:`tapjump.validation.bench.render` and
:mod:`tapjump.validation.bench.track` on quick settings, each repeated, and writes
``OUT/bench_report.md`` (the machine: CPU model, cores, load before and after;
the date; the median of the repeated runs with every repeat beside it) and
``OUT/bench_report.json`` (the configuration and every figure).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from tapjump.config import Config
from tapjump.validation.bench.track import BenchTrackConfig, bench_track, machine_info

__all__ = ["BenchReportConfig", "run_all", "build_report", "sim_argv", "render_argv"]


@dataclass
class BenchReportConfig(Config):
    """Parameters of ``tapjump bench`` without a benchmark name (saved in ``bench_report.json``).

    Attributes
    ----------
    out : str
        Output folder (the report, its JSON and each benchmark's own outputs).
    repeats : int
        Repeats of every timed measurement; the report gives their median.
    minimal : bool
        Tiny sizes (a few seconds per benchmark; for tests), not the quick ones.
    """

    _what = "bench report parameters"

    out: str = "bench-report"
    repeats: int = 3
    minimal: bool = False

    def __post_init__(self):
        from tapjump.errors import ParameterError

        if not (isinstance(self.repeats, int) and self.repeats >= 1):
            raise ParameterError(f"repeats={self.repeats!r} must be an integer >= 1")


def sim_argv(cfg: BenchReportConfig, json_path) -> list:
    """Command line of :mod:`tapjump.validation.bench.sim` for the report (N:floor pairs in R, taps per repeat)."""
    if cfg.minimal:
        sizes, taps, warm = "64:8", 2, 1
    else:
        sizes, taps, warm = "256:8,1024:16", 5, 3
    return ["--sizes", sizes, "--heights", "", "--taps", str(taps), "--warmup", str(warm),
            "--repeats", str(cfg.repeats), "--out", str(json_path)]


def render_argv(cfg: BenchReportConfig, json_path) -> list:
    """Command line of :mod:`tapjump.validation.bench.render` for the report (image shape Z Y X in voxels)."""
    shape = ["40", "128", "128"] if cfg.minimal else ["64", "256", "256"]
    argv = ["--shape", *shape, "--repeat", str(cfg.repeats), "--out", str(json_path)]
    return argv + (["--no-reference"] if cfg.minimal else [])


def _module_args(modname: str, argv: list):
    import importlib

    module = importlib.import_module(modname)
    p = argparse.ArgumentParser(prog=modname)
    module.add_arguments(p)
    return module, p.parse_args(argv)


def run_all(cfg: BenchReportConfig, *, progress: bool = True) -> Path:
    """Run the three benchmarks and write the report; returns the path of ``bench_report.md``.

    Parameters
    ----------
    cfg : BenchReportConfig
    progress : bool
        Let the benchmarks print as they run.

    Returns
    -------
    pathlib.Path
    """
    import contextlib
    import io

    from tapjump.files import atomic_write_text


    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    before = machine_info()
    seconds = {}

    def quiet():
        return contextlib.nullcontext() if progress else contextlib.redirect_stdout(io.StringIO())

    def say(msg):
        if progress:
            print(msg, flush=True)

    say(f"== tapjump bench sim ({' '.join(sim_argv(cfg, out / 'sim.json'))})")
    t0 = time.perf_counter()
    module, args = _module_args("tapjump.validation.bench.sim", sim_argv(cfg, out / "sim.json"))
    with quiet():
        module.run(args)
    seconds["sim"] = time.perf_counter() - t0
    sim = json.loads((out / "sim.json").read_text())

    say(f"== tapjump bench render ({' '.join(render_argv(cfg, out / 'render.json'))})")
    t0 = time.perf_counter()
    module, args = _module_args("tapjump.validation.bench.render", render_argv(cfg, out / "render.json"))
    with quiet():
        module.run(args)
    seconds["render"] = time.perf_counter() - t0
    render = json.loads((out / "render.json").read_text())

    say("== tapjump bench track --quick")
    t0 = time.perf_counter()
    tcfg = BenchTrackConfig(out=str(out / "track"), scenes=["quick"], n_taps=2 if cfg.minimal else 3,
                            settings=["fast, psf given"] if cfg.minimal else ["default", "fast, psf given"],
                            repeats=cfg.repeats, trackpy=["tuned"])
    track = bench_track(tcfg, progress=progress)
    seconds["track"] = time.perf_counter() - t0
    after = machine_info()

    text = build_report(before, after, sim, render, track.to_dict("records"), cfg, seconds)
    atomic_write_text(out / "bench_report.md", text)
    atomic_write_text(out / "bench_report.json", json.dumps(
        {"config": asdict(cfg), "machine_before": before, "machine_after": after, "seconds": seconds,
         "sim": sim, "render": render, "track_config": tcfg.to_dict(), "track": track.to_dict("records")},
        indent=2, default=str))
    say(text)
    say(f"wrote {out / 'bench_report.md'} and {out / 'bench_report.json'}")
    return out / "bench_report.md"


def _fmt(v, spec=".3g") -> str:
    try:
        return format(float(v), spec) if math.isfinite(float(v)) else "n/a"
    except (TypeError, ValueError):
        return str(v)


def build_report(before: dict, after: dict, sim: dict, render: dict, track_rows: list, cfg: BenchReportConfig,
                 seconds: dict | None = None) -> str:
    """The markdown report from the benchmarks' figures.

    Parameters
    ----------
    before, after : dict
        :func:`tapjump.validation.bench.track.machine_info` at the start and the end.
    sim : dict
        :mod:`tapjump.validation.bench.sim`'s JSON (``scaling``: ``N, floor_R, s_per_tap, repeats_s_per_tap``).
    render : dict
        :mod:`tapjump.validation.bench.render`'s JSON (``shape, voxels, fast_s, fast_median_s, fast_voxels_per_s``,
        optionally ``reference_s, speedup``).
    track_rows : list of dict
        Rows of :func:`tapjump.validation.bench.track.bench_track`'s table.
    cfg : BenchReportConfig
    seconds : dict, optional
        Wall seconds of each benchmark.

    Returns
    -------
    str
    """
    seconds = seconds or {}
    n = cfg.repeats
    lines = ["# tapjump benchmarks", "",
             f"- date: {before['date_utc']} (finished {after['date_utc']})",
             f"- machine: {before['cpu']}, {before['cores']} cores; {before['platform']}; Python {before['python']}",
             f"- load (1/5/15 min): {'/'.join(_fmt(v) for v in before['load_1_5_15'])} at the start, "
             f"{'/'.join(_fmt(v) for v in after['load_1_5_15'])} at the end",
             f"- every figure is the median of {n} repeated run{'s' if n > 1 else ''} (the repeats in brackets); "
             "wall-clock on a shared machine: compare only figures from the same report", ""]
    lines += ["## Simulator (`tapjump bench sim`)", "",
              "| N | floor (R) | s per tap (median) | µs per tap per sphere | repeats (s per tap) |",
              "|---|---|---|---|---|"]
    for r in sim.get("scaling", []):
        reps = ", ".join(_fmt(v, ".4f") for v in r.get("repeats_s_per_tap", []))
        lines.append(f"| {r['N']} | {_fmt(r['floor_R'], 'g')} | {_fmt(r['s_per_tap'], '.4f')} | "
                     f"{_fmt(1e6 * r['s_per_tap'] / r['N'], '.2f')} | {reps} |")
    if "exponent" in sim:
        lines.append(f"\nCost per tap ~ N^{_fmt(sim['exponent'], '.2f')}.")
    lines += ["", "## Renderer (`tapjump bench render`)", "",
              f"Shape {render.get('shape')} ({_fmt(render.get('voxels', math.nan) / 1e6, '.2f')} M voxels), "
              f"preset {render.get('preset')}, {render.get('beads')} beads, {render.get('threads')} threads.", "",
              "| quantity | median | repeats |", "|---|---|---|",
              f"| seconds per stack (render + TIFF write) | {_fmt(render.get('fast_median_s'))} | "
              f"{', '.join(_fmt(v) for v in render.get('fast_s', []))} |",
              f"| M voxels per second | {_fmt(render.get('fast_voxels_per_s', math.nan) / 1e6)} | |"]
    if "reference_s" in render:
        lines.append(f"| numpy/scipy reference, seconds (one run) | {_fmt(render['reference_s'])} | |")
        lines.append(f"| speed-up over the reference | {_fmt(render['speedup'])} | |")
    lines += ["", "## Tracker against trackpy (`tapjump bench track --quick`)", "",
              "| scene | method | first tap s | later taps s | recall | precision | centre RMSE (D) |",
              "|---|---|---|---|---|---|---|"]
    for r in track_rows:
        lines.append(f"| {r['scene']} ({r['shape']}) | {r['method']} | {_fmt(r['first_tap_s'])} | "
                     f"{_fmt(r['later_tap_s'])} | {_fmt(r['recall'])} | {_fmt(r['precision'])} | "
                     f"{_fmt(r['rmse_D'], '.2e')} |")
    tp = [r for r in track_rows if str(r["method"]).startswith("trackpy")]
    tj = [r for r in track_rows if str(r["method"]).startswith("tapjump")]
    if tp and tj:
        ref = tp[0]
        lines += ["", f"Against {ref['method']} (same stacks, same run; > 1: tapjump faster / more accurate):", ""]
        for r in tj:
            lines.append(f"- {r['method']}: first tap {_fmt(ref['first_tap_s'] / r['first_tap_s'])}x, "
                         f"later taps {_fmt(ref['later_tap_s'] / r['later_tap_s'])}x, "
                         f"centre RMSE {_fmt(ref['rmse_D'] / r['rmse_D'])}x")
    if seconds:
        lines += ["", "Wall time of each benchmark: " + ", ".join(f"{k} {_fmt(v, '.0f')} s"
                                                                  for k, v in seconds.items()) + "."]
    return "\n".join(lines) + "\n"
