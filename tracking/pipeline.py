"""The tracker end to end: :func:`track` a tap sequence into positions and a jump catalogue.

Work is split into contiguous blocks of taps, one per worker; inside a block
each tap starts from the previous one (warm start), the first tap of a block
is cold.  Every finished tap is saved at once under ``DIR/parts/``, so an
interrupted run resumes where it stopped.  Linking, drift and jumps run at the
end on the small tables.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from tapjump.conventions import DIAMETER_UM, JUMP_COLUMNS, JUMP_D, POSITION_COLUMNS
from tapjump.errors import ParameterError, SequenceError
from tapjump.files import atomic_path, atomic_write_text
from tapjump.outputs import fingerprint, make_manifest, prepare_folder

from .config import TrackConfig
from .detect import bin_factors, tap_blocks
from .geometry import Container, Geometry
from .jumps import catalogue_jumps
from .link import link_taps, phase_spectrum, register_shift
from .locate import BEAD_COLUMNS, SceneInfo, locate_stack
from .section import locate_section, resolve_track_signs

__all__ = ["track", "TrackResult", "POSITION_COLUMNS", "rerun_jumps"]



@dataclass
class TrackResult:
    """Outputs of :func:`track`: linked positions, the jump catalogue and the run record."""

    positions: pd.DataFrame
    jumps: pd.DataFrame
    run: dict
    out: Path | None = None


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("tapjump")
    except PackageNotFoundError:
        return "0+unknown"


def _check_geometry(seq, diameter_um):
    dz, dy, dx = seq.voxel_um
    px = diameter_um / max(dy, dx)
    if px < 6:
        raise ParameterError(f"a bead of diameter {diameter_um:g} µm is only {px:.1f} voxels wide at "
                             f"{dx:g} x {dy:g} µm voxels; the tracker needs at least 6: check --diameter-um "
                             "and --voxel-um")
    if seq.is_section:
        return
    if diameter_um / dz < 2:
        raise ParameterError(f"a bead of diameter {diameter_um:g} µm spans only {diameter_um / dz:.1f} slices at "
                             f"dz = {dz:g} µm; the height fit needs at least 2 slices per bead")
    extent = np.array(seq.shape) * np.array(seq.voxel_um)
    if np.all(extent < 0.5 * diameter_um):
        raise ParameterError(f"the imaged volume ({', '.join(f'{e:.0f}' for e in extent)} µm) is smaller than half a "
                             f"bead of {diameter_um:g} µm: check --diameter-um and --voxel-um")


def diagnose_image(img: np.ndarray, where) -> str | None:
    """What makes an image untrackable or doubtful, checked on its pixels; None where nothing is wrong.

    Parameters
    ----------
    img : numpy.ndarray
        One tap's stack or section.
    where : str
        The file or tap, for the messages.

    Returns
    -------
    str or None
        ``"no contrast: ..."`` (every voxel the same value) or ``"saturated: ..."``
        (over 1 % of the voxels at the pixel type's maximum).

    Raises
    ------
    SequenceError
        The image holds NaN or infinite values (a tracker fed them gives no
        answer worth having).
    """
    if img.dtype.kind == "f":
        bad = int(np.count_nonzero(~np.isfinite(img)))
        if bad:
            raise SequenceError(where, f"{bad} voxels are NaN or infinite",
                                "fix or mask the export (tapjump needs finite grey levels), or convert to integers")
    lo, hi = img.min(), img.max()
    if lo == hi:
        return f"no contrast: every voxel is {lo}; no bead can be seen (check --channel and the exposure)"
    if img.dtype.kind in "ui":
        top = np.iinfo(img.dtype).max
        if hi == top:
            frac = float(np.count_nonzero(img == top)) / img.size
            if frac > 0.01:
                return (f"saturated: {100 * frac:.1f} % of the voxels are at the {img.dtype} maximum {top}; "
                        "bead edges there are clipped (lower the gain or the laser power)")
    return None


def _diagnoses(seq, stats) -> list[str]:
    """The run's diagnoses, one line each: the mode it switched to, and taps whose pixels are doubtful."""
    out = []
    if seq.is_section:
        out.append("the images are 2D: tracked as single sections (each bead's height from its apparent radius; "
                   "whether a bead lies above or below the section is decided per track, from the floor "
                   "(--floor-um) and the lower-layer cue, and is a guess where neither is known)")
    by_kind: dict = {}
    for st in stats:
        d = st.get("diagnosis")
        if d:
            by_kind.setdefault(d.split(":")[0], []).append((st["tap"], d))
    for kind, items in by_kind.items():
        taps = [t for t, _ in items]
        shown = ", ".join(str(t) for t in taps[:8]) + (" ..." if len(taps) > 8 else "")
        out.append(f"{len(taps)} of {len(stats)} taps ({shown}): {items[0][1]}")
    return out


def _part_path(parts: Path, tap: int) -> Path:
    return parts / f"tap_{tap:06d}.parquet"


def _finished(parts: Path, tap: int) -> bool:
    """A tap is finished when its record is written: the record (``.json``) goes after its beads (``.parquet``)."""
    part = _part_path(parts, tap)
    return part.with_suffix(".json").exists() and part.exists()


def _scene_dict(scene: SceneInfo) -> dict:
    return {"container": scene.container.to_dict() if scene.container else None, "z_floor_um": scene.z_floor_um,
            "psf_sigma_um": list(scene.psf_sigma_um), "noise": list(scene.noise) if scene.noise else None,
            "fit_bin": list(scene.fit_bin) if scene.fit_bin else None}


def _scene_from(info: dict) -> SceneInfo:

    s = info.get("scene", {})
    c = s.get("container")
    return SceneInfo(container=Container(tuple(c["axis_yx_um"]), c["diameter_um"]) if c else None,
                     z_floor_um=s.get("z_floor_um"), psf_sigma_um=tuple(s.get("psf_sigma_um", (0.0, 0.0))),
                     noise=tuple(s["noise"]) if s.get("noise") else None,
                     fit_bin=tuple(s["fit_bin"]) if s.get("fit_bin") else None)


def _blocks(n: int, k: int) -> list[list[int]]:
    k = max(1, min(k, n))
    edges = np.linspace(0, n, k + 1).round().astype(int)
    return [list(range(a, b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def track_manifest(seq, config: TrackConfig, diameter_um: float, files: dict, n_blocks: int = 1) -> dict:
    """The manifest of a ``track`` output: the sequence's identity and every setting that changes the result.

    ``files`` is the input's :func:`~tapjump.outputs.fingerprint`; ``n_blocks`` the
    number of blocks of taps, each starting cold (a parallel run's split).  A rerun
    into the same folder resumes only when this is unchanged (:mod:`tapjump.outputs`).
    """
    inputs = {"format": seq.meta.source, "n_taps": len(seq), "taps": [int(t) for t in seq.taps],
              "shape": list(seq.shape), "dtype": str(seq.dtype), "voxel_um": list(seq.voxel_um),
              "origin_um": list(seq.origin_um), "channel": seq.meta.channel, "z_direction": seq.meta.z_direction,
              "files": files}
    m = make_manifest("track", inputs, {"diameter_um": float(diameter_um), "config": config.to_dict(),
                                        "blocks": int(n_blocks)})
    m["paths"] = {"input": str(Path(seq.path).resolve())}   # not compared: moved data resume by content
    return m


def track(seq, out=None, *, config: TrackConfig | None = None, progress: bool = True, scheduler: str | None = None,
          csv: bool = False, overwrite: bool = False, **open_kwargs) -> TrackResult:
    """Track a confocal tap sequence: positions of every bead at every tap and the jump catalogue.

    Parameters
    ----------
    seq : TapSequence or path-like
        The sequence (opened with :func:`tapjump.acquisition.open_sequence` if a path).
    out : path-like, optional
        Output folder: ``positions.parquet``, ``jumps.parquet``, ``run.json``
        (and CSV copies with ``csv=True``); finished taps are kept in
        ``parts/`` so a second call resumes.  Without ``out`` nothing is written
        (and nothing can be resumed).
    config : TrackConfig, optional
    progress : bool
        Show a progress bar (taps).
    scheduler : str, optional
        Address of a running dask scheduler (``tcp://host:port``), or
        ``"synchronous"``: the same blocks of taps run one after another in
        this process (the reference a distributed run reproduces exactly).
        Either splits the taps into ``max(config.workers, 2)`` blocks, each
        starting cold.  None: ``config.workers > 1`` starts a local cluster
        of that many processes, 1 runs in this process.
    csv : bool
        Also write CSV copies of the tables.
    overwrite : bool
        Replace an earlier ``track`` output in ``out`` made from other images
        or settings.  Without it such a folder is refused, with the
        differences; a folder of files tapjump did not write is always refused.
    **open_kwargs
        Passed to :func:`tapjump.acquisition.open_sequence` when ``seq`` is a path.

    Returns
    -------
    TrackResult

    Raises
    ------
    OutputError
        ``out`` is a file, the input, or a folder that is not this command's
        output with the same inputs and settings.
    """
    import tempfile

    from tapjump.acquisition import open_sequence

    config = config or TrackConfig()
    if not hasattr(seq, "taps"):
        seq = open_sequence(seq, **open_kwargs)
    diameter = config.diameter_um or seq.diameter_um or DIAMETER_UM
    _check_geometry(seq, diameter)
    radius = 0.5 * diameter
    tmp_dir = None
    if out is None:
        tmp_dir = tempfile.TemporaryDirectory(prefix="tapjump-track-")
        out_dir = Path(tmp_dir.name)
    else:
        out_dir = Path(out)
    # the input's content, once (an output written inside the input folder is not part of it)
    files = fingerprint(seq.path, exclude=[out_dir])
    n = len(seq)
    blocks = _blocks(n, config.workers if scheduler is None else max(config.workers, 2))
    if out is not None:
        prepare_folder(out_dir, track_manifest(seq, config, diameter, files, len(blocks)), overwrite=overwrite,
                       inputs=[seq.path])
    parts = out_dir / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n, unit="tap", desc="track", initial=sum(_finished(parts, int(t)) for t in seq.taps))
    try:
        if len(blocks) == 1 and scheduler is None:
            stats = _run_serial(seq, blocks[0], parts, config, radius, bar)
        else:
            stats = _run_dask(seq, blocks, parts, config, radius, bar, scheduler)
    finally:
        if bar is not None:
            bar.close()
    stats.sort(key=lambda s: s["tap"])
    frames = [pd.read_parquet(_part_path(parts, s["tap"])) for s in stats]
    beads = pd.concat([f for f in frames if len(f)], ignore_index=True) if any(len(f) for f in frames) else \
        pd.DataFrame(columns=["tap"] + BEAD_COLUMNS)
    shifts = pd.DataFrame([{k: s[k] for k in ("tap", "shift_z_um", "shift_y_um", "shift_x_um")} for s in stats])
    wall = (stats[0].get("scene") or {}).get("container") if stats else None
    from tapjump.compiletime import compile_timer

    with compile_timer() as ct_link:
        positions = _positions(beads, seq, diameter, config, shifts, wall)
        jumps, reason = catalogue_jumps(positions, diameter_um=diameter, jump_ratio=config.jump_ratio,
                                   jump_min_D=config.jump_min_D, layer_D=config.layer_D,
                                   cage_min_change=config.cage_min_change) if len(positions) else \
            (pd.DataFrame(columns=JUMP_COLUMNS), "no beads found")
    warm = [s for s in stats if s["mode"] == "warm"]
    scene = stats[0]["scene"] if stats else {}
    run = {
        "software": {"name": "tapjump", "version": _version()},
        "units": {"length": "um", "d_D": "bead diameters", "frame": "image index", "x,y,z": "voxels"},
        "input": {"path": str(Path(seq.path).resolve()), "format": seq.meta.source, "n_taps": n, "shape": list(seq.shape),
                  "voxel_um": list(seq.voxel_um), "origin_um": list(seq.origin_um),
                  "hashes": files, "reading": seq.meta.reading,
                  "path_from_out": os.path.relpath(Path(seq.path).resolve(), out_dir.resolve())
                  if out is not None else None},
        "diameter_um": diameter,
        "config": config.to_dict(),
        "scene": {"container": scene.get("container"),
                  "z_floor_um": _section_floor(seq, config) if seq.is_section else scene.get("z_floor_um"),
                  "psf_sigma_um": scene.get("psf_sigma_um"), "noise_adu2": scene.get("noise"),
                  "fit_bin": scene.get("fit_bin")},
        "taps": stats,
        "summary": {"n_positions": int(len(positions)), "n_particles": int(positions["particle"].nunique())
                    if len(positions) else 0, "n_jumps": int(len(jumps)), "empty_catalogue_reason": reason,
                    "warm_taps": len(warm), "mean_skipped_fraction_warm": float(np.mean([s["skipped_fraction"]
                                                                                        for s in warm])) if warm else 0.0,
                    "seconds": time.perf_counter() - t_start,
                    # numba compilation (0 once the kernels are cached): taps (in whichever process ran them)
                    # and linking
                    "compile_seconds": float(sum(s.get("compile_seconds", 0.0) for s in stats) + ct_link.seconds)},
        "jump_threshold_D": JUMP_D,
        "notes": list(seq.meta.notes),
        "diagnoses": _diagnoses(seq, stats),
    }
    if out is not None:
        _write_outputs(out_dir, positions, jumps, run, csv)
    if tmp_dir is not None:
        tmp_dir.cleanup()
    return TrackResult(positions, jumps, run, None if out is None else out_dir)


def _run_serial(seq, indices, parts, config, radius, bar):
    """One block in this process, the bar moving per tap."""
    done_before = {i for i in indices if _finished(parts, int(seq.taps[i]))}
    runner = _BlockRunner(seq, parts, config, radius)
    stats = []
    for i in indices:
        stats.append(runner.step(i))
        if bar is not None and i not in done_before:
            bar.update(1)
    return stats


class _BlockRunner:
    """Locates taps in order, carrying the previous beads, image and scene from tap to tap (warm start)."""

    def __init__(self, seq, parts, config, radius):
        self.seq, self.parts, self.config, self.radius = seq, parts, config, radius
        self.geometry = Geometry(seq.voxel_um, seq.origin_um, radius)
        self.prev = None
        self.prev_spec = None
        self.prev_index = None
        self.scene = None if config.psf_sigma_um is None else SceneInfo(psf_sigma_um=tuple(config.psf_sigma_um))
        self.scene_ready = False

    def step(self, i):
        """Track image ``i`` (or read it back when finished); its record gains ``compile_seconds``."""
        from tapjump.compiletime import compile_timer

        with compile_timer() as ct:
            info = self._step(i)
        return {**info, "compile_seconds": ct.seconds}

    def _step(self, i):
        seq = self.seq
        tap = int(seq.taps[i])
        part = _part_path(self.parts, tap)
        if _finished(self.parts, tap):
            self.prev = pd.read_parquet(part).drop(columns=["tap"])
            info = json.loads(part.with_suffix(".json").read_text())
            if not self.scene_ready:
                self.scene, self.scene_ready = _scene_from(info), True
            self.prev_spec, self.prev_index = None, i
            return info
        t_read = time.perf_counter()
        img = seq[i]
        diagnosis = diagnose_image(img, f"{seq.path} (tap {tap})")
        t0 = time.perf_counter()   # a tap's seconds count from the image in memory (reading is timed apart)
        read_s = t0 - t_read
        if seq.is_section:
            return self._section(i, tap, img, part, t0, read_s, diagnosis)
        shift = np.zeros(3)
        use_prev = self.prev
        lv = norm = spec = means = None
        if self.prev is not None and self.config.warm_start:
            if self.prev_spec is None:  # resumed after a finished tap: rebuild its image, as an unbroken run had it
                self.prev_spec = phase_spectrum(self._coarse(seq[self.prev_index])[1])
            # the levels and block means of this tap serve the registration and the tap's own search for
            # unexplained darkness (locate_stack)
            lv, norm, means = self._coarse(img)
            spec = phase_spectrum(norm)
            shift = register_shift(None, norm, self._coarse_voxel, spectra=(self.prev_spec, spec),
                                   max_shift_um=self.config.max_shift_D * 2 * self.radius)
            # the stage moved: carry the previous beads along (sub-voxel shifts are left to the warm fit)
            if np.any(np.abs(shift) > 0.5 * np.asarray(seq.voxel_um)):
                use_prev = self.prev.copy()
                use_prev[["z_um", "y_um", "x_um"]] += shift
        res = locate_stack(img, self.geometry, config=self.config, prev=use_prev,
                           scene=self.scene if self.scene_ready else None, levels=lv, coarse=norm, slice_means=means)
        if spec is None and self.config.warm_start:
            # a first (cold) tap: its spectrum for the next tap, made as a resumed run rebuilds it (with the
            # container the tap found)
            self.scene, self.scene_ready = res.scene, True
            spec = phase_spectrum(self._coarse(img)[1])
        info = self._save(part, tap, res, shift, t0, read_s, diagnosis)
        self.prev, self.prev_spec, self.prev_index = res.beads, spec, i
        return info

    def _coarse(self, img):
        """This tap's fluid levels inside the container, its normalised block means (~8 voxels per radius) and
        its raw level-block means (:func:`~tapjump.tracking.detect.tap_blocks`: one read of the stack).

        Phase correlation on these blocks (9x fewer voxels on a 12 um grid for
        D = 600 um) places a stage shift within a fraction of a block; shifts
        under half a voxel are left to the warm fit anyway.  The levels are
        those ``locate_stack`` takes (the scene's container known from the first tap).
        """

        f = bin_factors(self.radius, self.seq.voxel_um)
        self._coarse_voxel = tuple(float(v) * b for v, b in zip(self.seq.voxel_um, f))
        c = self.scene.container if self.scene is not None else None
        return tap_blocks(img, self.geometry, inside=self.geometry.replace(container=c).inside(img.shape[1:]))

    def _save(self, part, tap, res, shift, t0, read_s=0.0, diagnosis=None):
        """Write one finished tap (beads and its record) atomically; returns the record."""
        self.scene, self.scene_ready = res.scene, True
        beads = res.beads.copy()
        beads.insert(0, "tap", tap)
        info = {"tap": tap, "mode": res.mode, "n_beads": int(len(beads)), "n_refit": res.n_refit,
                "n_still": res.n_still, "n_new": res.n_new, "n_lost": res.n_lost, "skipped_fraction": res.skipped_fraction,
                "shift_z_um": float(shift[0]), "shift_y_um": float(shift[1]), "shift_x_um": float(shift[2]),
                "seconds": time.perf_counter() - t0, "read_seconds": read_s, "stage_seconds": res.timings,
                "scene": _scene_dict(res.scene), "diagnosis": diagnosis}
        with atomic_path(part) as tmp:
            beads.to_parquet(tmp, index=False)
        atomic_write_text(part.with_suffix(".json"), json.dumps(info))
        return info


    def _section(self, i, tap, img, part, t0, read_s=0.0, diagnosis=None):
        res = locate_section(img, self.geometry, config=self.config, scene=self.scene if self.scene_ready else None)
        info = self._save(part, tap, res, np.zeros(3), t0, read_s, diagnosis)
        self.prev, self.prev_spec, self.prev_index = res.beads, None, i
        return info


def _block_task(seq, indices, parts, config, radius, threads=None):
    """One block of taps on a dask worker, its numba kernels on ``threads[worker address]`` threads."""
    if threads:
        from distributed import get_worker

        n = threads.get(get_worker().address)
        if n:
            import numba

            numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
    runner = _BlockRunner(seq, Path(parts), config, radius)
    return [runner.step(i) for i in indices]


def _numba_threads(client) -> dict:
    """Numba threads per task on each worker: its host's cores shared among the host's task slots.

    Each worker process starts as many numba threads as its machine has cores; two
    single-thread workers on a 2-core machine would otherwise run four threads on two cores
    (on a 100-tap run of 240 x 500 x 500 stacks, 2 workers then took 1.3x the time of one).
    The thread count does not change the result (the fits' order is fixed per colour).
    """
    import os
    from collections import Counter

    workers = client.scheduler_info(n_workers=-1)["workers"]
    cores = client.run(os.cpu_count)
    slots = Counter()
    for w in workers.values():
        slots[w.get("host")] += int(w.get("nthreads", 1) or 1)
    return {addr: max(1, int(cores.get(addr) or 1) // max(slots[w.get("host")], 1)) for addr, w in workers.items()}


def _run_dask(seq, blocks, parts, config, radius, bar, scheduler):
    if scheduler == "synchronous":   # the distributed run's blocks, in this process, in order
        return [info for b in blocks for info in _run_serial(seq, b, parts, config, radius, bar)]
    from dask.distributed import Client, LocalCluster

    if scheduler:
        client = Client(scheduler)
        cluster = None
    else:
        # ":0", a free port: None still binds the scheduler's HTTP server to 8787, and warns when that is taken
        cluster = LocalCluster(n_workers=len(blocks), threads_per_worker=1, processes=True,
                               dashboard_address=":0")
        client = Client(cluster)
    try:
        threads = _numba_threads(client)
        futures = [client.submit(_block_task, seq, b, str(parts), config, radius, threads, pure=False)
                   for b in blocks]
        counted = {int(seq.taps[i]) for b in blocks for i in b if _finished(parts, int(seq.taps[i]))}
        stats = []
        pending = set(futures)
        while pending:
            done = {f for f in pending if f.done()}
            for f in done:
                stats += f.result()
            pending -= done
            if bar is not None:
                now = {int(t) for t in seq.taps if _finished(parts, int(t))}
                bar.update(len(now - counted))
                counted |= now
            if pending:
                time.sleep(0.2)
        return stats
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _section_floor(seq, config):
    """Floor height (µm, image frame) for a single-section sequence: the config's, else the sidecar's, else None."""
    if config.z_floor_um is not None:
        return float(config.z_floor_um)
    z = getattr(getattr(seq, "meta", None), "z_floor_um", None)
    return None if z is None else float(z)


def _positions(beads, seq, diameter, config, shifts, wall=None):

    container = Container(tuple(wall["axis_yx_um"]), wall["diameter_um"]) if wall else None
    cols = POSITION_COLUMNS
    if len(beads) == 0:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in cols})
    if seq.is_section:  # the sign of h is not known yet: link on |h|, then decide the sign per trajectory

        unsigned = beads.copy()
        unsigned["z_um"] = float(seq.origin_um[0]) + unsigned["h_um"].abs()
        linked = link_taps(unsigned, diameter_um=diameter, search_range_D=config.search_range_D,
                           memory=config.memory, shifts=shifts, jump_search_D=config.jump_search_D,
                           container=container)
        linked = resolve_track_signs(linked, 0.5 * diameter, float(seq.origin_um[0]),
                                     z_floor_um=_section_floor(seq, config))
    else:
        linked = link_taps(beads, diameter_um=diameter, search_range_D=config.search_range_D, memory=config.memory,
                           shifts=shifts, jump_search_D=config.jump_search_D, container=container)
    oz, oy, ox = seq.origin_um
    dz, dy, dx = seq.voxel_um
    linked["x"] = (linked["x_um"] - ox) / dx
    linked["y"] = (linked["y_um"] - oy) / dy
    linked["z"] = (linked["z_um"] - oz) / dz
    extra = [c for c in linked.columns if c not in cols]
    return linked[cols + extra].sort_values(["tap", "particle"]).reset_index(drop=True)


def _write_outputs(out_dir: Path, positions, jumps, run, csv):
    with atomic_path(out_dir / "positions.parquet") as tmp:
        positions.to_parquet(tmp, index=False)
    with atomic_path(out_dir / "jumps.parquet") as tmp:
        jumps.to_parquet(tmp, index=False)
    if csv:
        with atomic_path(out_dir / "positions.csv") as tmp:
            positions.to_csv(tmp, index=False)
    with atomic_path(out_dir / "jumps.csv") as tmp:
        jumps.to_csv(tmp, index=False)
    atomic_write_text(out_dir / "run.json", json.dumps(run, indent=2, default=float) + "\n")


def rerun_jumps(out_dir, new_out, *, jump_ratio=None, jump_min_D=None, cage_min_change=None, csv=False,
                overwrite: bool = False) -> pd.DataFrame:
    """Re-run the jump stage of a tracked folder with other thresholds, into a new folder.

    The tracked folder is only read.  ``new_out`` receives ``jumps.parquet``,
    ``jumps.csv`` and ``jumps.json`` (the thresholds used, the summary and the
    tracked folder it came from) beside its ``tapjump.json`` manifest.

    Parameters
    ----------
    out_dir : path-like
        Output folder of :func:`track`.
    new_out : path-like
        Where the new catalogue goes: a new folder (or this command's earlier
        output with the same settings).
    jump_ratio, jump_min_D, cage_min_change : optional
        Thresholds (:class:`TrackConfig` fields; jump_min_D in D); None keeps the tracked value.
    overwrite : bool
        Replace this command's earlier output made with other settings.

    Returns
    -------
    pandas.DataFrame
        The new catalogue.
    """
    from tapjump.outputs import prepare_folder

    out_dir, new_out = Path(out_dir), Path(new_out)
    pos_path, run_path = out_dir / "positions.parquet", out_dir / "run.json"
    if not pos_path.exists() or not run_path.exists():
        raise SequenceError(out_dir, "no positions.parquet/run.json here", "run tapjump track SEQ --out DIR first")
    run = json.loads(run_path.read_text())
    cfg = TrackConfig.from_dict(run["config"])
    cfg = cfg.replace(**{k: v for k, v in dict(jump_ratio=jump_ratio, jump_min_D=jump_min_D,
                                                cage_min_change=cage_min_change).items() if v is not None})
    settings = {k: getattr(cfg, k) for k in ("jump_ratio", "jump_min_D", "layer_D", "cage_min_change")}
    manifest = make_manifest("jumps", {"tracked": fingerprint(pos_path), "run": fingerprint(run_path)}, settings)
    manifest["paths"] = {"tracked": str(out_dir.resolve())}
    prepare_folder(new_out, manifest, overwrite=overwrite, inputs=[out_dir])
    positions = pd.read_parquet(pos_path)
    jumps, reason = catalogue_jumps(positions, diameter_um=run["diameter_um"], jump_ratio=cfg.jump_ratio,
                                    jump_min_D=cfg.jump_min_D, layer_D=cfg.layer_D,
                                    cage_min_change=cfg.cage_min_change)
    with atomic_path(new_out / "jumps.parquet") as tmp:
        jumps.to_parquet(tmp, index=False)
    with atomic_path(new_out / "jumps.csv") as tmp:
        jumps.to_csv(tmp, index=False)
    side = {"tracked": str(out_dir.resolve()), "diameter_um": run["diameter_um"], "thresholds": settings,
            "n_jumps": int(len(jumps)), "empty_catalogue_reason": reason}
    atomic_write_text(new_out / "jumps.json", json.dumps(side, indent=2, default=float) + "\n")
    return jumps
