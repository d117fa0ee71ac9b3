"""Tracker run time against error on rendered scenes, with trackpy's 3D locate + link on the same stacks.

``tapjump bench track [SEQ ...] [--source RUN] [--scenes realistic,lowsnr,large] [--quick] [--out DIR]``
renders the scenes (or takes the rendered sequences given), tracks every
scene with each of a sweep of tracker settings (refinement sweeps and
iterations, warm start on and off, PSF given or fitted), runs trackpy 0.7's
3D ``locate`` + ``link`` on the same stacks in the same run, scores
everything against the exact truth with :func:`tapjump.validation.score.score`, and
writes into ``--out``:

``bench_track.csv`` / ``bench_track.md``
    One row per (scene, method): ``first_tap_s`` (wall seconds of the first,
    cold tap), ``later_tap_s`` (median over the later taps: warm where the
    setting warm-starts) -- both from the image in memory: reading the file
    is timed for neither method --, ``s_per_stack`` (``later_tap_s``, or the first tap's
    with one tap), ``read_s`` (tapjump: median seconds to read a later tap's stack from its file), ``link_s`` (trackpy: ``link``; tapjump: the wall time
    outside the per-tap work: linking, jumps, writing), recall, precision,
    centre RMSE per axis and combined (RMS over axes) in D, RMSE over the
    Cramer-Rao bound, displacement RMSE, jump recall, ``pareto`` (on its
    scene's front), ``stack_mib`` (one stack in memory) and ``peak_rss_mib``
    (this process's peak resident memory over the row's runs, Linux; the
    interpreter and its libraries included), the 1-minute load before and after, the tracker's
    per-stage seconds and skipped fraction; the markdown adds the speed and
    accuracy ratios to each trackpy variant measured in this run.
``pareto.png``
    Seconds per stack against centre RMSE (D), log axes, trackpy included.
``bench_track.json``
    The configuration (:class:`BenchTrackConfig`) and the machine.
``rows/``
    Each finished row as JSON, written as soon as it finishes: a second run of
    the same command skips them (resume after an interruption).
``scenes/``, ``runs/``
    The rendered sequences and the tracker's outputs.

Timings are wall-clock seconds on whatever else the machine is doing: compare
only ratios measured in the same run (the load is recorded per row).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from tapjump.config import Config
from tapjump.conventions import DIAMETER_UM
from tapjump.tracking.config import FAST as _FAST
from tapjump.validation.bench.render import fcc_packing

__all__ = ["BenchTrackConfig", "SCENES", "SETTINGS", "trackpy_baseline", "run_tracker", "render_scene",
           "bench_track", "add_arguments", "run"]

#: scene name -> (render preset, image shape (Z, Y, X) in voxels, render overrides, tracker settings swept)
SCENES = {
    "realistic": ("realistic", (100, 256, 256), {},
                  ("default", "psf given", "stride 2", "fast", "fast, psf given")),
    "lowsnr": ("lowsnr", (100, 256, 256), {}, ("default", "psf given", "stride 2", "fast", "fast, psf given")),
    "large": ("realistic", (240, 500, 500), {}, ("default", "psf given", "fast", "fast, psf given")),
    # nothing moves: the same packing on every tap, fresh noise (a warm tap's cost against reading it)
    "still": ("realistic", (100, 256, 256), {"motion_D": 0.0}, ("default", "psf given", "fast, psf given")),
    # CI-sized: coarse voxels (D = 25 px laterally) on a small window
    "quick": ("realistic", (32, 80, 80), {"voxel_um": [48.0, 24.0, 24.0]}, ("default", "fast, psf given")),
}

#: tracker setting name -> TrackConfig fields changed from the defaults ("psf" is replaced by the scene's PSF)
SETTINGS = {
    # the defaults fit block means of at most R/6 and two PSF widths per axis ("auto": 2 x 2 x 2 voxels on the
    # 24 x 12 x 12 um scenes)
    "default": {},
    "psf given": {"psf_sigma_um": "psf"},
    "single voxels": {"fit_bin": (1, 1, 1)},
    "single voxels, psf given": {"fit_bin": (1, 1, 1), "psf_sigma_um": "psf"},
    "cold": {"warm_start": False},
    "stride 2": {"stride": 2, "fit_bin": (1, 1, 1)},
    # fits on block means of R/6 per axis whatever the PSF ("coarse": 2 x 4 x 4 voxels here), two cold sweeps,
    # one warm sweep, no settling sweeps
    "fast": dict(_FAST),
    "fast, psf given": {**_FAST, "psf_sigma_um": "psf"},
    "stride 4": {"stride": 4, "fit_bin": (1, 1, 1), "warm_sweeps": 1, "n_sweeps": 2,
                 "settle_sigma": 1.0},   # fast by stride, not block means
    "one warm sweep": {"warm_sweeps": 1},
    "psf given, every sweep": {"psf_sigma_um": "psf", "still_sigma": 0.0},   # no bead kept after its first sweep
    "single voxels, psf given, every sweep": {"fit_bin": (1, 1, 1), "psf_sigma_um": "psf", "still_sigma": 0.0},
    "accurate": {"fit_bin": (1, 1, 1), "n_sweeps": 5, "n_iter": 16, "warm_sweeps": 2},
}

#: trackpy variants: the plain recipe and the tuned one (see :func:`trackpy_baseline`)
TRACKPY_VARIANTS = ("plain", "tuned")


@dataclass
class BenchTrackConfig(Config):
    """Parameters of one ``tapjump bench track`` run (saved as ``bench_track.json``).

    Attributes
    ----------
    out : str
        Output folder.
    scenes : list of str
        Scene names from :data:`SCENES` to render (ignored when ``sequences`` are given).
    sequences : list of str
        Rendered sequence folders (with ``truth.parquet``) to use instead of rendering.
    source : str or None
        Simulation run directory (``tapjump simulate``) to render from; None
        renders a jittered dense FCC packing (phi 0.58) instead.
    taps : str or None
        Taps of ``source`` to render (``a:b``, ``a:b:step`` or ``3,5,9``);
        None takes the last ``n_taps`` stored taps.
    n_taps : int
        Taps per scene when ``taps`` is None (the first is a cold start, the others warm).
    settings : list of str or None
        Tracker settings from :data:`SETTINGS` for every scene; None uses each scene's own list.
    repeats : int
        Timed runs per row; seconds are the median over them.
    trackpy : list of str
        trackpy variants (:data:`TRACKPY_VARIANTS`) run on every scene; empty skips trackpy.
    mass_percentile : float
        trackpy ``minmass``: this percentile of the first tap's feature masses.
    search_range_D : float
        trackpy ``link`` search range, in D.
    seed : int
        Noise seed of the renders.
    """

    _what = "bench track parameters"

    out: str = "bench-track"
    scenes: list = field(default_factory=lambda: ["realistic", "lowsnr", "large"])
    sequences: list = field(default_factory=list)
    source: str | None = None
    taps: str | None = None
    n_taps: int = 3
    settings: list | None = None
    repeats: int = 1
    trackpy: list = field(default_factory=lambda: list(TRACKPY_VARIANTS))
    mass_percentile: float = 10.0
    search_range_D: float = 0.6
    seed: int = 0

    def __post_init__(self):
        from tapjump.errors import ParameterError

        for s in self.scenes if not self.sequences else []:
            if s not in SCENES:
                raise ParameterError(f"scene {s!r} is not one of {sorted(SCENES)}")
        for s in self.settings or []:
            if s not in SETTINGS:
                raise ParameterError(f"tracker setting {s!r} is not one of {sorted(SETTINGS)}")
        for v in self.trackpy:
            if v not in TRACKPY_VARIANTS:
                raise ParameterError(f"trackpy variant {v!r} is not one of {TRACKPY_VARIANTS}")
        if not (isinstance(self.n_taps, int) and self.n_taps >= 1):
            raise ParameterError(f"n_taps={self.n_taps!r} must be an integer >= 1")
        if not (isinstance(self.repeats, int) and self.repeats >= 1):
            raise ParameterError(f"repeats={self.repeats!r} must be an integer >= 1")
        if not 0 <= self.mass_percentile < 100:
            raise ParameterError(f"mass_percentile={self.mass_percentile!r} must lie in [0, 100)")
        if not self.search_range_D > 0:
            raise ParameterError(f"search_range_D={self.search_range_D!r} must be > 0")



# ============================================================================ machine
def machine_info() -> dict:
    """CPU model, core count, 1/5/15-minute load, platform, Python and the UTC date."""
    import platform
    import sys

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    return {"cpu": cpu, "cores": os.cpu_count(), "load_1_5_15": [round(v, 2) for v in load],
            "platform": platform.platform(), "python": sys.version.split()[0],
            "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def reset_peak_rss() -> bool:
    """Reset this process's peak resident memory (Linux ``/proc/self/clear_refs``); False where that is not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def peak_rss_mib() -> float:
    """This process's peak resident memory since the last :func:`reset_peak_rss`, MiB (VmHWM; NaN off Linux)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return math.nan


def _load1() -> float:
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan


# ============================================================================ scenes
def _synthetic_source(window, params, n_taps: int, seed: int, motion_D: float = 0.004):
    """A jittered dense FCC packing (phi 0.58) around ``window``, each tap's beads placed uniformly within
    ``motion_D`` (in D, per axis) of their sites: cage-sized steps, or none with 0."""
    import numpy as np
    import pandas as pd


    D = params.diameter_um
    x0, y0 = window.x_um[0] - D, window.y_um[0] - D
    box = (window.z_um[1] + D, window.y_um[1] - window.y_um[0] + 2 * D, window.x_um[1] - window.x_um[0] + 2 * D)
    c = fcc_packing(box, D, 0.58, seed=seed)
    rng = np.random.default_rng(seed)
    rows = []
    for t in range(n_taps):
        p = c + rng.uniform(-motion_D, motion_D, c.shape) * D
        rows.append(pd.DataFrame({"tap": t, "particle": np.arange(len(c)), "x_um": p[:, 2] + x0,
                                  "y_um": p[:, 1] + y0, "z_um": p[:, 0]}))
    return pd.concat(rows, ignore_index=True)


def render_scene(name: str, out, *, source=None, taps=None, n_taps: int = 3, seed: int = 0,
                 format: str = "tiff-folder") -> Path:
    """Render scene ``name`` of :data:`SCENES` into ``out`` (kept if already complete).

    Parameters
    ----------
    name : str
        Key of :data:`SCENES`.
    out : path-like
        Sequence folder to write (skipped when it already holds ``truth.parquet``).
    source : path-like or None
        Simulation run to image (the window centred on its periodic box, from
        the floor up); None images a synthetic dense packing.
    taps : str or None
        Taps of ``source`` (``a:b`` etc.); None: the last ``n_taps`` stored.
    n_taps : int
        Taps when ``taps`` is None.
    seed : int
        Noise seed.
    format : str
        Sequence format (:func:`tapjump.acquisition.writers.write_sequence`): the
        default per-tap TIFF folder, or ``"zarr"`` (Blosc/zstd-compressed).

    Returns
    -------
    Path
    """
    from tapjump.simulation.render import RenderParams, Window, load_positions, render_sequence

    out = Path(out)
    if (out / "truth.parquet").is_file() and (out / "render.json").is_file():
        return out
    preset, (Z, Y, X), overrides, _ = SCENES[name]
    overrides = dict(overrides)
    motion_D = overrides.pop("motion_D", 0.004)    # of the synthetic packing, not of the render
    if "motion_D" in SCENES[name][2] and source is not None:
        from tapjump.errors import ParameterError

        raise ParameterError(f"scene {name!r} images a synthetic packing that does not move; "
                             "render it without a simulation source (no --source)")
    params = RenderParams.preset(preset).replace(seed=seed, **{k: (tuple(v) if isinstance(v, list) else v)
                                                               for k, v in overrides.items()})
    dz, dy, dx = params.voxel_um
    if source is not None:
        src = load_positions(source, diameter_um=params.diameter_um)
        if src.box_xy_um is not None:
            cx, cy = 0.5 * src.box_xy_um[0], 0.5 * src.box_xy_um[1]
        else:
            _, xyz, _ = src.frame(int(src.taps[0]))
            cx, cy = float(xyz[:, 0].mean()), float(xyz[:, 1].mean())
        if taps is None:
            taps = [int(t) for t in src.taps[-n_taps:]]
    else:
        cx = cy = 0.5 * X * dx
    window = Window((cx - 0.5 * X * dx, cx + 0.5 * X * dx), (cy - 0.5 * Y * dy, cy + 0.5 * Y * dy),
                    (params.floor_z_um, params.floor_z_um + Z * dz))
    if source is None:
        src = _synthetic_source(window, params, n_taps, seed, motion_D)
        taps = None
    out.parent.mkdir(parents=True, exist_ok=True)
    return render_sequence(src, out, params=params, window=window, taps=taps, format=format)


# ============================================================================ trackpy
def _odd(v: float) -> int:
    """The odd integer nearest ``v``."""
    k = int(math.floor(v))
    if k % 2 == 1:
        return k if v - k <= 1 else k + 2
    return k + 1


def trackpy_baseline(seq, *, diameter_um: float, variant: str = "tuned", mass_percentile: float = 10.0,
                     search_range_D: float = 0.6):
    """trackpy 0.7 ``locate`` on the inverted stacks and ``link`` in micrometres.

    Both variants use diameter = the odd integer nearest D / voxel per axis,
    separation 0.8 D per axis, ``minmass`` = the ``mass_percentile`` of the
    first tap's feature masses, and ``link`` with search range
    ``search_range_D`` D in micrometres (memory 3).

    ``"plain"``
        The plain recipe: the stack inverted as ``max - image``, trackpy's own band-pass
        preprocessing (noise size 1, smoothing size = diameter).
    ``"tuned"``
        The tuning that works best on the ``realistic`` preset (recall 0.85
        against 0.2, RMSE 0.03 against 0.045 D on one tap): inverted against the fluid
        level, ``clip(p90(image) - image, 0)``, so the fluid is exactly 0;
        padded by diameter/2 + 1 voxels of zeros so beads near the faces
        are not dropped by trackpy's edge margin; no band-pass (it flattens
        beads as large as its smoothing box); ``max_iterations=20`` (the
        centroid of a flat-topped feature converges slowly).

    Parameters
    ----------
    seq : TapSequence
    diameter_um : float
        Bead diameter D.
    variant : {"plain", "tuned"}
    mass_percentile : float
    search_range_D : float

    Returns
    -------
    positions : DataFrame
        ``tap, particle, x_um, y_um, z_um, frame`` (+ trackpy's columns), micrometres.
    seconds : list of float
        Wall seconds per tap: inversion + ``locate``.
    link_seconds : float
        Wall seconds of ``link`` over all taps.
    """
    import warnings

    import numpy as np
    import pandas as pd
    import trackpy as tp

    from tapjump.errors import ParameterError

    if variant not in TRACKPY_VARIANTS:
        raise ParameterError(f"trackpy variant {variant!r} is not one of {TRACKPY_VARIANTS}")
    tp.quiet()
    dz, dy, dx = seq.voxel_um
    oz, oy, ox = seq.origin_um
    diam = (_odd(diameter_um / dz), _odd(diameter_um / dy), _odd(diameter_um / dx))
    sep = tuple(0.8 * diameter_um / v for v in (dz, dy, dx))
    pad = tuple(d // 2 + 1 for d in diam) if variant == "tuned" else (0, 0, 0)
    kw = {"preprocess": False, "max_iterations": 20} if variant == "tuned" else {"preprocess": True}

    def invert(img):
        img = np.asarray(img, np.float32)
        if variant == "plain":
            return img.max() - img
        inv = np.clip(np.float32(np.percentile(img[::2, ::4, ::4], 90)) - img, 0, None)
        return np.pad(inv, [(p, p) for p in pad])

    with warnings.catch_warnings():   # compile trackpy's numba kernels outside the timings
        warnings.simplefilter("ignore")
        grid = np.meshgrid(*[np.arange(3 * d) - 1.5 * d for d in diam], indexing="ij")
        blob = np.exp(-0.5 * sum((g / (0.3 * d)) ** 2 for g, d in zip(grid, diam))).astype(np.float32)
        tp.locate(blob, diam, separation=sep, characterize=False, **kw)
    frames, seconds, minmass = [], [], None
    for i in range(len(seq)):
        img = seq[i]
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            f = tp.locate(invert(img), diam, separation=sep, characterize=False,
                          minmass=0.0 if minmass is None else minmass, **kw)
        if minmass is None:   # the first tap sets minmass, then is filtered as later taps are
            minmass = float(np.percentile(f["mass"], mass_percentile)) if len(f) else 0.0
            f = f[f["mass"] >= minmass]
        seconds.append(time.perf_counter() - t0)
        f = f.copy()
        f["tap"] = int(seq.taps[i])
        f["frame"] = i
        frames.append(f)
    df = pd.concat(frames, ignore_index=True)
    df["x_um"] = ox + (df["x"] - pad[2]) * dx
    df["y_um"] = oy + (df["y"] - pad[1]) * dy
    df["z_um"] = oz + (df["z"] - pad[0]) * dz
    lk = pd.DataFrame({"z": df["z_um"], "y": df["y_um"], "x": df["x_um"], "frame": df["frame"]})
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        linked = tp.link(lk, search_range=search_range_D * diameter_um, memory=3, pos_columns=["z", "y", "x"])
    link_s = time.perf_counter() - t0
    df["particle"] = linked.loc[df.index, "particle"].to_numpy()
    return df, seconds, link_s


# ============================================================================ tapjump
def run_tracker(seq, *, config=None, out=None, progress: bool = False):
    """Run :func:`tapjump.tracking.track`; return the result, per-tap seconds, per-tap modes, warnings and wall seconds.

    Warnings the tracker raises (e.g. ``AccuracyWarning``) are caught and
    returned as strings, so a benchmark row records them.
    """
    import warnings

    from tapjump.tracking import TrackConfig, track

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        t0 = time.perf_counter()
        res = track(seq, out, config=config or TrackConfig(), progress=progress)
        wall = time.perf_counter() - t0
    secs = [float(t["seconds"]) for t in res.run["taps"]]
    modes = [t["mode"] for t in res.run["taps"]]
    msgs = sorted({f"{w.category.__name__}: {str(w.message).splitlines()[0][:120]}" for w in caught})
    return res, secs, modes, msgs, wall


def _config_changes(cfg) -> dict:
    """The fields of a TrackConfig that differ from the defaults (what a row's setting changed)."""
    from tapjump.tracking import TrackConfig

    base = TrackConfig().to_dict()
    return {k: v for k, v in cfg.to_dict().items() if base.get(k) != v}


def tracker_config(setting: str, render_params):
    """The :class:`tapjump.tracking.TrackConfig` of ``SETTINGS[setting]`` for a scene rendered with ``render_params``."""
    from tapjump.tracking import TrackConfig
    from tapjump.tracking.config import preset_changes

    changes = dict(SETTINGS[setting])
    if changes.get("psf_sigma_um") == "psf":
        sxy, sz = render_params.psf_sigmas_um
        changes["psf_sigma_um"] = (float(sz), float(sxy))
    changes.update(preset_changes(fit_bin=changes.get("fit_bin")))
    return TrackConfig(**changes)


# ============================================================================ rows
def _score_row(positions, truth, seq, params, jumps=None) -> dict:
    from tapjump.validation.score import score

    D = seq.diameter_um or DIAMETER_UM
    sc = score(positions, truth, diameter_um=D, voxel_um=seq.voxel_um, origin_um=seq.origin_um, jumps=jumps,
               render_params=params, shape=None if seq.is_section else seq.shape)
    t = sc.table.set_index("metric")["value"]

    def g(k):
        return float(t[k]) if k in t.index else math.nan

    r = {"recall": g("recall"), "precision": g("precision")}
    for a in "xyz":
        r[f"rmse_{a}_D"] = g(f"rmse_{a}_D")
    r["rmse_D"] = math.sqrt(sum(r[f"rmse_{a}_D"] ** 2 for a in "xyz") / 3)
    r["rmse_over_crb_x"] = g("rmse_over_crb_x")
    r["rmse_over_crb_z"] = g("rmse_over_crb_z")
    r["disp_rmse_x_D"] = g("disp_rmse_x_D")
    r["jump_recall"] = g("jump_recall")
    # calibration: error / sigma per axis and sigma quartile (its smallest and largest), on the beads cut by
    # a face or centred outside the volume, and the errors above 5 sigma (nan for trackpy: no sigmas)
    cal = [g(f"calib_{a}_q{k}") for a in "xyz" for k in range(1, 5)]
    cal = [v for v in cal if math.isfinite(v)]
    r["calib_min"] = min(cal) if cal else math.nan
    r["calib_max"] = max(cal) if cal else math.nan
    cut = [(g(f"face_{b}_n"), g(f"face_{b}_calib")) for b in ("out", "0_05", "05_1")]
    cut = [(n, c) for n, c in cut if n > 0 and math.isfinite(c)]
    r["calib_cut"] = math.sqrt(sum(n * c * c for n, c in cut) / sum(n for n, _ in cut)) if cut else math.nan
    r["n_over_5sigma"] = g("n_over_5sigma") if cal else math.nan
    return r


def _median(v):
    import numpy as np

    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(np.median(v)) if v else math.nan


def _stage_medians(taps) -> dict:
    """Median seconds per tracker stage over ``taps`` (run.json ``taps`` entries), 2 decimals."""
    names = sorted({k for t in taps for k in (t.get("stage_seconds") or {})})
    return {k: round(_median([(t.get("stage_seconds") or {}).get(k, 0.0) for t in taps]), 2) for k in names}


def run_dir_name(setting: str, repeat: int = 0) -> str:
    """Folder name of the tracker's outputs for ``setting`` (repeat ``repeat``) under ``runs/<scene>/``."""
    return f"{setting.replace(', ', '_').replace(' ', '_')}-{repeat}"


def _tapjump_row(scene, seq, truth, params, setting, runs_dir, repeats, progress) -> dict:
    import shutil

    cfg = tracker_config(setting, params)
    firsts, laters, walls, stage0 = [], [], [], None
    rss_ok = reset_peak_rss()
    for k in range(repeats):
        out = runs_dir / run_dir_name(setting, k)
        if out.exists():      # a run cut short: its timings would be partial
            shutil.rmtree(out)
        res, secs, modes, msgs, wall = run_tracker(seq, config=cfg, out=out, progress=progress)
        firsts.append(secs[0])
        laters.append(_median(secs[1:]) if len(secs) > 1 else math.nan)
        walls.append(wall)
        stage0 = res.run["taps"][0].get("stage_seconds")
        later_taps = res.run["taps"][1:]
    row = {"method": f"tapjump {setting}", "first_tap_s": _median(firsts), "later_tap_s": _median(laters),
           "link_s": max(0.0, _median([w - f - (lt if math.isfinite(lt) else 0) * (len(seq) - 1)
                                       for w, f, lt in zip(walls, firsts, laters)])),
           "modes": ",".join(modes), "config": json.dumps(_config_changes(cfg)),
           "warnings": "; ".join(msgs), "first_tap_stage_s": json.dumps({k: round(v, 2) for k, v in
                                                                        (stage0 or {}).items()}),
           "later_tap_stage_s": json.dumps(_stage_medians(later_taps)),
           "skipped_fraction": _median([t.get("skipped_fraction", math.nan) for t in later_taps]),
           "read_s": _median([t.get("read_seconds", math.nan) for t in later_taps]),
           "peak_rss_mib": peak_rss_mib() if rss_ok else math.nan}
    row.update(_score_row(res.positions, truth, seq, params, jumps=res.jumps))
    return row


def _trackpy_row(seq, truth, params, variant, cfg: BenchTrackConfig) -> dict:
    firsts, laters, links = [], [], []
    D = seq.diameter_um or DIAMETER_UM
    rss_ok = reset_peak_rss()
    for _ in range(cfg.repeats):
        pos, secs, link_s = trackpy_baseline(seq, diameter_um=D, variant=variant,
                                             mass_percentile=cfg.mass_percentile, search_range_D=cfg.search_range_D)
        firsts.append(secs[0])
        laters.append(_median(secs[1:]) if len(secs) > 1 else math.nan)
        links.append(link_s)
    row = {"method": f"trackpy {variant}", "first_tap_s": _median(firsts), "later_tap_s": _median(laters),
           "link_s": _median(links), "modes": "", "config": json.dumps({"variant": variant,
                                                                         "mass_percentile": cfg.mass_percentile,
                                                                         "search_range_D": cfg.search_range_D}),
           "warnings": "", "first_tap_stage_s": "", "later_tap_stage_s": "", "skipped_fraction": math.nan,
           "read_s": math.nan,
           "peak_rss_mib": peak_rss_mib() if rss_ok else math.nan}
    row.update(_score_row(pos, truth, seq, params))
    return row


COLUMNS = ["scene", "shape", "taps", "repeats", "method", "first_tap_s", "later_tap_s", "s_per_stack", "read_s",
           "link_s",
           "recall", "precision", "rmse_x_D", "rmse_y_D", "rmse_z_D", "rmse_D", "rmse_over_crb_x", "rmse_over_crb_z",
           "disp_rmse_x_D", "jump_recall", "calib_min", "calib_max", "calib_cut", "n_over_5sigma", "pareto",
           "stack_mib", "peak_rss_mib", "load_before", "load_after",
           "finished_utc", "modes", "config",
           "skipped_fraction", "first_tap_stage_s", "later_tap_stage_s", "warnings"]

#: the columns of the markdown table
MD_COLUMNS = ["scene", "shape", "method", "first_tap_s", "later_tap_s", "read_s", "recall", "precision", "rmse_x_D",
              "rmse_y_D", "rmse_z_D", "rmse_over_crb_x", "calib_min", "calib_max", "calib_cut", "pareto", "stack_mib",
              "peak_rss_mib", "repeats",
              "load_before"]


def _row_key(scene: str, method: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in f"{scene}__{method}")


# ============================================================================ the run
def bench_track(cfg: BenchTrackConfig, *, progress: bool = True):
    """Run the benchmark described by ``cfg``; returns the table (pandas DataFrame).

    Rows already in ``cfg.out/rows/`` (a previous, interrupted run of the same
    configuration) are kept, not re-run; the scenes in ``cfg.out/scenes/`` too.
    A folder holding rows of other scenes (another source, taps, seed or
    trackpy tuning) is refused rather than mixed.

    Parameters
    ----------
    cfg : BenchTrackConfig
    progress : bool
        Print a line per row started and finished (and the tracker's progress bar).

    Returns
    -------
    pandas.DataFrame
        The table written to ``bench_track.csv`` (columns :data:`COLUMNS`).
    """
    import pandas as pd

    from tapjump.acquisition import open_sequence
    from tapjump.errors import ParameterError, SequenceError
    from tapjump.files import atomic_write_text
    from tapjump.simulation.render import RenderParams

    out = Path(cfg.out)
    scene_keys = ("sequences", "source", "taps", "n_taps", "seed", "mass_percentile", "search_range_D")
    if (out / "bench_track.json").is_file() and any((out / "rows").glob("*.json")):
        old = json.loads((out / "bench_track.json").read_text()).get("config", {})
        differ = [k for k in scene_keys if k in old and old[k] != cfg.to_dict()[k]]
        if differ:
            raise ParameterError(f"{out} holds rows of a run with other {', '.join(differ)} "
                                 f"({', '.join(f'{k}={old[k]!r}' for k in differ)}); resume with the same values, "
                                 "or give another --out")
    (out / "rows").mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "bench_track.json", json.dumps({"config": cfg.to_dict(), "machine": machine_info()},
                                                           indent=2))

    def say(msg):
        if progress:
            print(msg, flush=True)

    # scenes: (name, sequence folder, tracker settings)
    scenes = []
    if cfg.sequences:
        for sp in cfg.sequences:
            sp = Path(sp)
            if not (sp / "truth.parquet").is_file():
                raise SequenceError(sp, "no truth.parquet: not a rendered sequence",
                                    "give folders written by `tapjump render`, or no SEQ to render the scenes")
            scenes.append((sp.name, sp, cfg.settings or list(SCENES["realistic"][3])))
    else:
        for name in cfg.scenes:
            sp = out / "scenes" / name
            if not (sp / "truth.parquet").is_file():
                say(f"rendering scene {name} {SCENES[name][1]} ({SCENES[name][0]}) into {sp} ...")
                t0 = time.perf_counter()
                render_scene(name, sp, source=cfg.source, taps=cfg.taps, n_taps=cfg.n_taps, seed=cfg.seed)
                say(f"  rendered in {time.perf_counter() - t0:.1f} s")
            scenes.append((name, sp, cfg.settings or list(SCENES[name][3])))

    todo = [(name, sp, m) for name, sp, sets in scenes
            for m in [f"trackpy {v}" for v in cfg.trackpy] + [f"tapjump {s}" for s in sets]]
    rows = []
    for i, (name, sp, method) in enumerate(todo, 1):
        key = out / "rows" / f"{_row_key(name, method)}.json"
        if key.is_file():
            rows.append(json.loads(key.read_text()))
            say(f"[{i}/{len(todo)}] {name} / {method}: done before, kept")
            continue
        seq = open_sequence(sp)
        truth = pd.read_parquet(sp / "truth.parquet")
        params = RenderParams.load(sp / "render.json") if (sp / "render.json").is_file() else None
        if params is None:
            raise SequenceError(sp, "no render.json", "re-render the sequence with `tapjump render`")
        load0 = _load1()
        say(f"[{i}/{len(todo)}] {name} {'x'.join(map(str, seq.shape))} x {len(seq)} taps / {method} "
            f"(load {load0:.1f}) ...")
        t0 = time.perf_counter()
        if method.startswith("trackpy "):
            row = _trackpy_row(seq, truth, params, method.split(" ", 1)[1], cfg)
        else:
            row = _tapjump_row(name, seq, truth, params, method.split(" ", 1)[1], out / "runs" / name,
                               cfg.repeats, progress)
        row.update(scene=name, shape="x".join(map(str, seq.shape)), taps=len(seq), repeats=cfg.repeats,
                   stack_mib=round(seq.nbytes_per_tap / 2**20, 1), load_before=round(load0, 2),
                   load_after=round(_load1(), 2), finished_utc=time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()))
        lt = row["later_tap_s"]
        row["s_per_stack"] = lt if math.isfinite(lt) else row["first_tap_s"]
        atomic_write_text(key, json.dumps(row, indent=1))
        rows.append(row)
        say(f"  {time.perf_counter() - t0:.0f} s: first tap {row['first_tap_s']:.2f} s, later taps "
            f"{row['later_tap_s']:.2f} s/stack, recall {row['recall']:.3f}, precision {row['precision']:.3f}, "
            f"RMSE {row['rmse_D']:.2e} D, peak RSS {row['peak_rss_mib']:.0f} MiB" + (f" [{row['warnings']}]" if row.get("warnings") else ""))
    table = pd.DataFrame(rows)
    if "repeats" in table.columns:    # rows saved before the column existed were single runs
        table["repeats"] = table["repeats"].fillna(1).astype(int)
    table["pareto"] = _pareto_flags(table)
    table = table[[c for c in COLUMNS if c in table.columns]]
    write_outputs(table, out)
    return table


def _pareto_flags(table):
    """True where no other method on the same scene is both faster (s_per_stack) and more accurate (rmse_D)."""
    import numpy as np

    flags = np.zeros(len(table), bool)
    for _, g in table.groupby("scene"):
        s, e = g["s_per_stack"].to_numpy(float), g["rmse_D"].to_numpy(float)
        for k, idx in enumerate(g.index):
            dominated = ((s <= s[k]) & (e <= e[k]) & ((s < s[k]) | (e < e[k]))).any()
            flags[table.index.get_loc(idx)] = bool(np.isfinite(e[k]) and not dominated)
    return flags


def ratios(table):
    """Per scene, trackpy over tapjump: seconds per stack (first and later taps) and centre RMSE.

    Each tapjump row is compared with each trackpy row of its scene; a speed
    ratio > 1 means tapjump is faster, an accuracy ratio > 1 that it is more
    accurate (trackpy's RMSE is over the beads it found, see its recall).

    Returns
    -------
    pandas.DataFrame
        ``scene, method, trackpy, trackpy_recall, first_tap_speedup, later_tap_speedup, rmse_ratio``.
    """
    import pandas as pd

    out = []
    for scene, g in table.groupby("scene", sort=False):
        for _, ref in g[g["method"].str.startswith("trackpy")].iterrows():
            for _, r in g[g["method"].str.startswith("tapjump")].iterrows():
                out.append({"scene": scene, "method": r["method"], "trackpy": ref["method"],
                            "trackpy_recall": ref["recall"],
                            "first_tap_speedup": ref["first_tap_s"] / r["first_tap_s"],
                            "later_tap_speedup": ref["later_tap_s"] / r["later_tap_s"],
                            "rmse_ratio": ref["rmse_D"] / r["rmse_D"]})
    return pd.DataFrame(out, columns=["scene", "method", "trackpy", "trackpy_recall", "first_tap_speedup",
                                      "later_tap_speedup", "rmse_ratio"])


def markdown(table, cols=None) -> str:
    """A markdown table of ``table`` (floats to 4 significant digits)."""
    cols = [c for c in (cols or list(table.columns)) if c in table.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in table[cols].itertuples(index=False):
        lines.append("| " + " | ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in r) + " |")
    return "\n".join(lines) + "\n"


def write_outputs(table, out) -> None:
    """Write ``bench_track.csv``, ``bench_track.md`` and ``pareto.png`` into ``out`` (atomically)."""
    from tapjump.files import atomic_path, atomic_write_text

    out = Path(out)
    with atomic_path(out / "bench_track.csv") as tmp:
        table.to_csv(tmp, index=False)
    info = json.loads((out / "bench_track.json").read_text())["machine"] if (out / "bench_track.json").is_file() \
        else machine_info()
    rt = ratios(table)
    text = (f"# tapjump bench track\n\n{info['date_utc']}; {info['cpu']}, {info['cores']} cores, load "
            f"{'/'.join(str(v) for v in info['load_1_5_15'])} at the start (per row: `load_before`).\n"
            "Seconds are wall-clock per stack (`first_tap_s`: the first, cold tap; `later_tap_s`: median of the "
            "later taps, warm where the setting warm-starts), from the image in memory (reading the file is timed "
            "for neither method; `read_s` is tapjump's median read of a later tap); RMSE is the centre error against "
            "the truth in D. "
            "Compare timings only within this run.\n\n" + markdown(table, MD_COLUMNS))
    if len(rt):
        text += ("\n## Against trackpy (same run, same stacks; > 1: tapjump faster / more accurate)\n\n"
                 + markdown(rt))
    atomic_write_text(out / "bench_track.md", text)
    plot_pareto(table, out / "pareto.png")


def plot_pareto(table, path) -> Path:
    """Seconds per stack against centre RMSE (D), log axes: one colour per scene, trackpy as crosses.

    Filled markers: later (warm) taps; hollow: the first tap, joined to its row's filled marker.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tapjump.files import atomic_path

    markers = {"tapjump default": "o", "tapjump psf given": "s", "tapjump cold": "v", "tapjump fast": "^",
               "tapjump one warm sweep": "<", "tapjump stride 2": ">",
               "tapjump fast, psf given": "D", "tapjump accurate": "P", "trackpy plain": "x", "trackpy tuned": "X"}
    fig, ax = plt.subplots(figsize=(7.5, 5.5))
    for k, (scene, g) in enumerate(table.groupby("scene", sort=False)):
        colour = f"C{k}"
        for _, r in g.iterrows():
            m = markers.get(r["method"], "o")
            ax.plot([r["first_tap_s"], r["s_per_stack"]], [r["rmse_D"]] * 2, color=colour, lw=0.6, alpha=0.5)
            if m in "xX":    # unfilled markers: a lighter cross for the first tap
                ax.scatter([r["first_tap_s"]], [r["rmse_D"]], marker=m, color=colour, s=40, alpha=0.35)
            else:
                ax.scatter([r["first_tap_s"]], [r["rmse_D"]], marker=m, facecolors="none", edgecolors=colour, s=40,
                           alpha=0.6)
            ax.scatter([r["s_per_stack"]], [r["rmse_D"]], marker=m, color=colour, s=50,
                       label=f"{scene}: {r['method']}")
        front = g[g["pareto"]].sort_values("s_per_stack")
        ax.step(front["s_per_stack"], front["rmse_D"], where="post", color=colour, lw=1, ls="--", alpha=0.7)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("seconds per stack (filled: later taps, hollow: first tap)")
    ax.set_ylabel("centre RMSE (D)")
    ax.set_title("tapjump settings vs trackpy 0.7, same stacks, same run (dashed: Pareto front)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6, ncol=2, loc="best")
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


# ============================================================================ CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sequences", nargs="*", help="rendered sequence folders (with truth.parquet); default: render "
                                                "the --scenes")
    p.add_argument("--out", default="bench-track", help="output folder (default ./bench-track); rows already "
                                                        "there are kept (resume)")
    p.add_argument("--source", help="simulation run directory to render the scenes from (default: a synthetic "
                                    "dense FCC packing)")
    p.add_argument("--scenes", default="realistic,lowsnr,large",
                   help=f"scenes to render, from {','.join(SCENES)} (default realistic,lowsnr,large)")
    p.add_argument("--taps", help="taps of --source to render (a:b, a:b:step, 3,5,9; default the last --n-taps)")
    p.add_argument("--n-taps", type=int, default=3, help="taps per scene (default 3: one cold, two warm)")
    p.add_argument("--settings", help=f"tracker settings, comma-separated, from: {'; '.join(SETTINGS)} "
                                      "(separate with ';' when a name holds a comma; default: per scene)")
    p.add_argument("--repeats", type=int, default=1, help="timed runs per row, median reported (default 1)")
    p.add_argument("--no-trackpy", action="store_true", help="skip the trackpy baseline")
    p.add_argument("--trackpy", default="plain,tuned", help="trackpy variants (default plain,tuned)")
    p.add_argument("--quick", action="store_true", help="CI-sized: the small `quick` scene, 2 taps, 2 settings")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")


def config_from_args(args) -> BenchTrackConfig:
    """A :class:`BenchTrackConfig` from the parsed command line."""
    settings = None
    if args.settings:
        sep = ";" if ";" in args.settings else ","
        settings = [s.strip() for s in args.settings.split(sep) if s.strip()]
    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    n_taps = args.n_taps
    if args.quick:
        scenes = ["quick"]
        n_taps = min(n_taps, 2)
    return BenchTrackConfig(out=args.out, scenes=scenes, sequences=list(args.sequences), source=args.source,
                            taps=args.taps, n_taps=n_taps, settings=settings, repeats=args.repeats,
                            trackpy=[] if args.no_trackpy else [v.strip() for v in args.trackpy.split(",")
                                                                if v.strip()])


def run(args) -> int:
    """``tapjump bench track``: run, print the markdown table and where the outputs are."""
    cfg = config_from_args(args)
    bench_track(cfg, progress=not args.quiet)
    out = Path(cfg.out)
    print((out / "bench_track.md").read_text())
    print(f"wrote {out / 'bench_track.csv'}, {out / 'bench_track.md'}, {out / 'pareto.png'}")
    return 0
