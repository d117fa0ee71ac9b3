"""The imaged segment of ``tapjump paper``: render a few taps around one jump, track them, score them.

The jump is the largest recorded one (net displacement >= 0.25 D, dz < 0)
among taps 2 .. ``render_search_taps`` of the given run whose bead starts in
the bulk slab.  The container (``render_container_D`` wide, the preset's
other parameters unchanged) is centred on the bead after the jump and the
imaged volume is a slab ``render_height_D`` tall around it, so the scene holds
a few hundred beads.  Images t_j - k//2 .. are rendered (image t is the
packing after tap t), tracked with :func:`tapjump.tracking.track` and scored with
:func:`tapjump.validation.score.score`.  Everything lives in ``DIR/segment/``;
finished images and tracked taps are reused on a rerun.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pandas as pd

from tapjump.errors import ParameterError
from tapjump.files import atomic_write_text

__all__ = ["choose_jump", "render_and_track", "tracked_displacements"]


def choose_jump(run, search_taps: int, n_images: int) -> pd.Series:
    """The jump the segment is built around (a row of the run's ``jumps.parquet``).

    Parameters
    ----------
    run : tapjump.simulation.simulator.run.Run
    search_taps : int
        Look among taps 2 .. search_taps (so the images before exist).
    n_images : int
        Images wanted; the jump's tap must leave room for them inside the run.

    Raises
    ------
    ParameterError
        No jump of at least 0.25 D in that range.
    """
    j = run.jumps
    T = int(run.phi["tap"].max())
    before = n_images // 2
    after = n_images - 1 - before
    lo_t, hi_t = max(2, before), min(int(search_taps), T - after)
    sel = j[(j["d_D"] >= 0.25) & (j["tap"] >= lo_t) & (j["tap"] <= hi_t)]
    if not len(sel):
        raise ParameterError(f"{run.path}: no jump of at least 0.25 D among taps {lo_t}..{hi_t} to image; "
                             "simulate more taps or search further (render_search_taps)")
    phi = run.phi.set_index("tap")
    lo = phi.loc[sel["tap"] - 1, "bulk_lo_R"].to_numpy() if "bulk_lo_R" in phi else np.full(len(sel), -np.inf)
    hi = phi.loc[sel["tap"] - 1, "bulk_hi_R"].to_numpy() if "bulk_hi_R" in phi else np.full(len(sel), np.inf)
    inbulk = (sel["z_before"].to_numpy() >= lo) & (sel["z_before"].to_numpy() <= hi)
    pool = sel[inbulk] if inbulk.any() else sel
    return pool.sort_values(["d_D", "tap", "sphere"], ascending=[False, True, True]).iloc[0]


def _setup(cfg, run):
    from tapjump.simulation.render import RenderParams, Window

    jump = choose_jump(run, cfg.render_search_taps, cfg.render_taps)
    params0 = RenderParams.preset(cfg.render_preset)
    D = params0.diameter_um
    R = 0.5 * D
    L = run.L
    x = float(np.mod(jump["x_after"], L)) * R
    y = float(np.mod(jump["y_after"], L)) * R
    z = float(jump["z_after"]) * R
    cont = cfg.render_container_D * D
    params = params0.replace(container_diameter_um=cont, container_axis_yx_um=(y, x))
    dz, dy, dx = params.voxel_um
    half_x = (math.ceil(0.5 * cont / dx) + 2) * dx
    half_y = (math.ceil(0.5 * cont / dy) + 2) * dy
    h = cfg.render_height_D * D
    nz = int(math.ceil(h / dz))
    z0 = max(params.floor_z_um, dz * math.floor((z - 0.5 * h) / dz))
    window = Window((x - half_x, x + half_x), (y - half_y, y + half_y), (z0, z0 + nz * dz))
    t_j = int(jump["tap"])
    first = t_j - cfg.render_taps // 2
    taps = list(range(first, first + cfg.render_taps))
    return jump, params, window, taps


def render_and_track(cfg, out, run_path, *, progress: bool = True) -> dict:
    """Render, track and score the segment of ``run_path`` (see the module docstring).

    Parameters
    ----------
    cfg : PaperConfig
    out : path-like
        Report directory; the segment goes to ``out/segment/`` (``images/``,
        ``track/``, ``segment.json``).
    run_path : path-like
        A finished simulation run (with jumps).
    progress : bool
        Progress bars of the renderer and tracker.

    Returns
    -------
    dict
        ``run, jump`` (the chosen event), ``taps``, ``window``, ``n_beads``
        (truth rows per image), ``score`` (metric -> value), ``found_jump``
        (the tracker catalogued the chosen bead at its tap), ``render_s``,
        ``track_s``, and the tracker's ``positions`` (DataFrame, not saved
        in the JSON).
    """
    from tapjump.simulation.render import render_sequence
    from tapjump.simulation.simulator.run import load_run
    from tapjump.tracking import TrackConfig, track
    from tapjump.validation.score import score

    out = Path(out)
    seg = out / "segment"
    seg.mkdir(parents=True, exist_ok=True)
    run = load_run(run_path)
    jump, params, window, taps = _setup(cfg, run)
    key = {"run": str(Path(run_path).name), "params": params.to_dict(), "window": window.to_dict(), "taps": taps}
    images = seg / "images"
    t0 = time.perf_counter()
    done_key = seg / "images.key.json"
    if not (images / "truth.parquet").exists() or not done_key.exists() or \
            json.loads(done_key.read_text()) != json.loads(json.dumps(key)):
        bar = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=len(taps), unit="image", desc="render")

        def _prog(i, n):
            if bar is not None:
                bar.update(1)

        try:
            render_sequence(run_path, images, params=params, window=window, taps=taps, progress=_prog,
                            overwrite=True)   # the report's own cache
        finally:
            if bar is not None:
                bar.close()
        atomic_write_text(done_key, json.dumps(key, indent=2))
    t_render = time.perf_counter() - t0
    t0 = time.perf_counter()
    # the renderer's PSF is given to the tracker (a calibrated microscope): estimating it on the first
    # stack costs minutes and is not what this report is about
    tcfg = TrackConfig(diameter_um=params.diameter_um, psf_sigma_um=(params.psf_sigma_z_um, params.psf_sigma_xy_um),
                       workers=1)
    # new images or another tracker configuration (or version): the manifest differs and this cache, the
    # report's own, is tracked again
    res = track(images, seg / "track", config=tcfg, progress=progress, overwrite=True)
    t_track = time.perf_counter() - t0
    truth = pd.read_parquet(images / "truth.parquet")
    seq_voxel = res.run["input"]["voxel_um"]
    seq_origin = res.run["input"]["origin_um"]
    sc = score(res.positions, truth, diameter_um=params.diameter_um, voxel_um=seq_voxel, origin_um=seq_origin,
               jumps=res.jumps)
    metrics = {r.metric: float(r.value) for r in sc.table.itertuples()}
    # was the chosen jump found?  match the tracker's particle at the jump tap to the true bead
    t_j = int(jump["tap"])
    m = sc.matches
    found = False
    if len(m) and len(res.jumps):
        mine = m[(m["tap"] == t_j) & (m["truth_particle"] == int(jump["sphere"]))]
        if len(mine):
            pid = int(mine["particle"].iloc[0])
            found = bool(((res.jumps["tap"] == t_j) & (res.jumps["particle"] == pid)).any())
    info = {
        "run": Path(run_path).name,
        "jump": {"tap": t_j, "sphere": int(jump["sphere"]), "d_D": float(jump["d_D"]), "dz_D": float(jump["dz_D"])},
        "taps": taps, "window": window.to_dict(), "preset": cfg.render_preset,
        "container_diameter_um": params.container_diameter_um,
        "voxel_um": list(params.voxel_um),
        "n_beads": int(truth.groupby("tap").size().median()),
        "n_tracked": int(res.positions.groupby("tap").size().median()) if len(res.positions) else 0,
        "n_catalogued_jumps": int(len(res.jumps)),
        "score": metrics, "found_jump": found,
        "render_s": t_render, "track_s": t_track,
    }
    atomic_write_text(seg / "segment.json", json.dumps(info, indent=2))
    info["positions"] = res.positions
    info["truth"] = truth
    info["diameter_um"] = params.diameter_um
    return info


def tracked_displacements(positions: pd.DataFrame, diameter_um: float, axis: str = "x") -> np.ndarray:
    """Per-tap displacements along ``axis`` of every tracked bead seen in two consecutive images, in D.

    Parameters
    ----------
    positions : DataFrame
        ``tap, particle, <axis>_um`` (tracker output or a truth table).
    diameter_um : float
        D, um.
    axis : {"x", "y", "z"}
    """
    if not len(positions):
        return np.zeros(0)
    p = positions.sort_values(["particle", "tap"])
    taps = np.sort(p["tap"].unique())
    frame = np.searchsorted(taps, p["tap"].to_numpy())
    pid = p["particle"].to_numpy()
    v = p[f"{axis}_um"].to_numpy(float)
    same = (pid[1:] == pid[:-1]) & (np.diff(frame) == 1)
    return (v[1:] - v[:-1])[same] / diameter_um
