"""Run directories of the tap simulator: write (with checkpoints and exact resume) and read.

A run directory holds

* ``run.json``: every parameter (:class:`~tapjump.simulation.simulator.tap.SimConfig`), seed,
  software version, units ("R"), box side L (R), N, radius 1.0, the model and
  calibration choices, Phi_0 and how the initial packing was made;
* ``phi.csv``: one row per tap, tap 0 = the initial packing (columns of
  :func:`tapjump.simulation.simulator.tap.do_tap`);
* ``positions.zarr``: zarr v3 group with ``positions`` (F, N, 3) float64
  wrapped centres (R; x, y in [0, L), z up, floor at z = 0), ``images`` (F, N, 2)
  int32 (unwrapped x, y = positions[..., :2] + L * images) and ``taps`` (F,)
  int64 (frame f is the packing after tap ``taps[f]``), chunked along F;
* ``jumps.parquet``: one row per tap and sphere whose net per-tap
  displacement exceeds 0.2 D with dz < 0 (``tap, sphere, x/y/z_before,
  x/y/z_after`` in R with unwrapped x, y, ``d_D, dz_D``);
* ``checkpoint.npz``: the state after the last flushed tap; ``--resume``
  continues from it and gives results identical to an uninterrupted run.

Outputs are flushed every ``checkpoint_every`` taps and when the run is
interrupted (Ctrl-C, SIGTERM); the checkpoint is written last, and on resume
anything written past it is cut back.
"""

from __future__ import annotations

import datetime as _dt
import json
import signal
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from tapjump.conventions import JUMP_D, SIM_JUMP_COLUMNS
from tapjump.errors import ParameterError, SequenceError
from tapjump.files import atomic_path, atomic_write_text

from .packing import phi_profile
from .tap import SimConfig, State, do_tap, initial_packing, tap0_row

__all__ = ["simulate", "load_run", "Run", "MODEL_CHOICES", "software_version"]

JUMP_COLUMNS = SIM_JUMP_COLUMNS

#: Written to run.json: the reconstruction choices (see tapjump.simulation.simulator.tap's docstring and
#: docs/simulation.md).
MODEL_CHOICES = {
    "redeposition": ("nonsequential sweeps; every mobile sphere, bottom to top by cell layer, moves "
                     "once per sweep by `step` R along the constrained steepest descent v* "
                     "(free fall / rolling on one / in the groove of two contacts), cut at the first "
                     "new contact, re-projected onto its contacts; groove rolling stops exactly at "
                     "the lowest point of the groove circle"),
    "roll": ("config.roll = 'constant' (default): every moving sphere advances by `step` along "
             "v*/|v*|, as fast on a shallow slope as in free fall; 'proportional': by step * v* "
             "(speed proportional to gravity's tangential component, |v*| = sin of the slope), the "
             "noise ball radius scaled by |v*| too; free fall is the same in both; the groove snap "
             "still happens when the lowest point is within `step`; runs without config.roll are "
             "'constant'"),
    "stopping": "a sweep in which no sphere moves (all supported: floor or v* = 0), or max_sweeps",
    "noise": "move perturbed by a random vector uniform in a ball of radius noise*step "
             "(rejected if it goes up or into a contact); counter-based RNG (seed, tap, sweep, sphere)",
    "initial_packing": "random sequential addition gas at gas_phi in a tall box, settled by the same "
                       "redeposition (no dilation)",
    "inhibition": ("d_i = net 3D displacement since the packing before the dilation; tested when net "
                   "dz < 0; <d> = previous tap's mean net displacement of the sphere's layer (slabs "
                   "of inhibit_layer R by pre-tap height; <d> = 0 on the first tap); delta = "
                   "(R - 2<d>)/ln(1/p_R); one uniform per sphere and tap sets the largest accepted "
                   "displacement; a refused sphere is frozen for the rest of the tap"),
    "phi_bulk": ("exact slab integral over [floor_exclusion, h_s - surface_exclusion], h_s = mean "
                 "over 8x8 columns of the highest sphere top"),
    "jumps": "net per-tap displacement > threshold (D) with dz < 0; jumps_025_bulk: pre-tap centre in "
             "the bulk slab",
    "calibration": ("step 0.02 R = eps D / 5 at eps 0.05 (several steps per dilation gap; results "
                    "depend on it: not converged in step); noise 0.01: noise 0 makes the tap a "
                    "deterministic map that freezes after 2000-4000 taps (median displacement exactly 0), "
                    "0.01 keeps the packing moving with the PRL's early displacement, while any noise >= 0.1 "
                    "makes the per-tap displacement 3-10x the PRL's 0.0038 D; the jump count was not "
                    "tuned (docs/simulation.md gives the measured table)"),
}


def software_version() -> str:
    try:
        from importlib.metadata import version
        return version("tapjump")
    except Exception:  # pragma: no cover - source tree without install
        return "0+unknown"


def _empty_jumps() -> pd.DataFrame:
    df = pd.DataFrame({c: np.zeros(0) for c in JUMP_COLUMNS})
    return df.astype({"tap": "int64", "sphere": "int64"})


class _Writer:
    """Buffers taps and flushes them to the run directory."""

    def __init__(self, out: Path, cfg: SimConfig):
        self.out = out
        self.cfg = cfg
        self.rows: list[dict] = []
        self.jumps: list[pd.DataFrame] = []
        self.frames: list[tuple[int, np.ndarray, np.ndarray]] = []

    def create_store(self, n: int) -> None:
        import zarr
        comp = zarr.codecs.BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")
        chunk = max(1, min(64, int(2 ** 22 // (n * 24))))
        with atomic_path(self.out / "positions.zarr") as tmp:
            g = zarr.open_group(str(tmp), mode="w")
            g.create_array("positions", shape=(0, n, 3), chunks=(chunk, n, 3), dtype="f8",
                           compressors=comp)
            g.create_array("images", shape=(0, n, 2), chunks=(chunk, n, 2), dtype="i4",
                           compressors=comp)
            g.create_array("taps", shape=(0,), chunks=(4096,), dtype="i8")
            g.attrs.update({"units": "R", "L": float(self.cfg.box), "radius": 1.0, "N": int(n),
                            "frame": "wrapped x, y in [0, L); z up, floor at z = 0; "
                                     "unwrapped = positions[..., :2] + L * images"})

    def add(self, state: State, row: dict, jumps: dict | None) -> None:
        self.rows.append(row)
        if jumps is not None and len(jumps["tap"]):
            self.jumps.append(pd.DataFrame(jumps)[JUMP_COLUMNS])
        if state.tap % self.cfg.save_every == 0:
            self.frames.append((state.tap, state.pos.copy(), state.img.copy()))

    def flush(self, state: State) -> None:
        import zarr
        if self.frames:
            g = zarr.open_group(str(self.out / "positions.zarr"), mode="r+")
            f0 = g["taps"].shape[0]
            f1 = f0 + len(self.frames)
            n = state.pos.shape[0]
            g["positions"].resize((f1, n, 3))
            g["images"].resize((f1, n, 2))
            g["taps"].resize((f1,))
            g["positions"][f0:f1] = np.stack([f[1] for f in self.frames])
            g["images"][f0:f1] = np.stack([f[2] for f in self.frames])
            g["taps"][f0:f1] = np.array([f[0] for f in self.frames], np.int64)
            self.frames = []
        phi = pd.DataFrame(self.rows)
        atomic_write_text(self.out / "phi.csv", phi.to_csv(index=False))
        jumps = pd.concat(self.jumps, ignore_index=True) if self.jumps else _empty_jumps()
        self.jumps = [jumps] if len(jumps) else []
        with atomic_path(self.out / "jumps.parquet") as tmp:
            jumps.to_parquet(tmp, index=False)
        with atomic_path(self.out / "checkpoint.npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, pos=state.pos, img=state.img, tap=np.int64(state.tap),
                         layer_mean_d=state.layer_mean_d,
                         config=np.array(json.dumps(self.cfg.to_dict(), sort_keys=True)))


def _read_checkpoint(path: Path, cfg: SimConfig) -> State:
    try:
        with np.load(path, allow_pickle=False) as z:
            state = State(int(z["tap"]), z["pos"].copy(), z["img"].copy(), z["layer_mean_d"].copy())
            saved = json.loads(str(z["config"]))
            saved.pop("taps", None)
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as exc:
        raise SequenceError(path, f"the checkpoint cannot be read ({exc.__class__.__name__}: {exc})",
                            "start the run again without --resume (or restore the file)") from None
    current = json.loads(json.dumps(cfg.to_dict(), sort_keys=True))
    current.pop("taps", None)
    # parameters added after the run was started keep their defaults
    if any(current.get(k) != v for k, v in saved.items()):
        raise SequenceError(path, "the checkpoint was written with other parameters than run.json",
                            "resume the directory it belongs to, or start a new run")
    if state.pos.shape != (cfg.n, 3) or state.img.shape != (cfg.n, 2) or not np.isfinite(state.pos).all():
        raise SequenceError(path, f"the checkpoint holds positions of shape {state.pos.shape}, "
                                  f"expected ({cfg.n}, 3) finite values",
                            "start the run again without --resume")
    return state


def _prepare_resume(out: Path) -> tuple[SimConfig, State, _Writer, dict]:
    import zarr
    try:
        meta = json.loads((out / "run.json").read_text())
        cfg = SimConfig.from_dict(meta["config"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SequenceError(out / "run.json", f"cannot read the run parameters ({exc})",
                            "give the directory of a run started by `tapjump simulate`") from None
    cfg.validate()
    state = _read_checkpoint(out / "checkpoint.npz", cfg)
    w = _Writer(out, cfg)
    try:
        phi = pd.read_csv(out / "phi.csv")
        w.rows = phi[phi["tap"] <= state.tap].to_dict("records")
        jumps = pd.read_parquet(out / "jumps.parquet")
        jumps = jumps[jumps["tap"] <= state.tap]
        w.jumps = [jumps] if len(jumps) else []
        g = zarr.open_group(str(out / "positions.zarr"), mode="r+")
        taps = g["taps"][:]
    except (OSError, ValueError, KeyError) as exc:
        raise SequenceError(out, f"the run outputs cannot be read ({exc})",
                            "start the run again without --resume") from None
    keep = int(np.count_nonzero(taps <= state.tap))
    n = cfg.n
    g["positions"].resize((keep, n, 3))
    g["images"].resize((keep, n, 2))
    g["taps"].resize((keep,))
    return cfg, state, w, meta


class _Terminate(Exception):
    pass


def simulate(cfg: SimConfig | None, out, *, resume: bool = False, progress: bool = True,
             taps: int | None = None) -> Path:
    """Run (or resume) a tapping simulation into the run directory ``out``.

    Parameters
    ----------
    cfg : SimConfig or None
        Parameters (validated before any work).  Ignored with ``resume``,
        where run.json holds them.
    out : path-like
        Run directory; must not already hold a run unless ``resume``.
    resume : bool
        Continue from ``out/checkpoint.npz``.
    progress : bool
        Show a tqdm progress bar (taps/s, Phi, jumps so far).
    taps : int, optional
        With ``resume``: a new total number of taps (to extend a run).

    Returns
    -------
    Path
        ``out``.
    """
    out = Path(out)
    if resume:
        cfg, state, w, meta = _prepare_resume(out)
        if taps is not None:
            if taps < state.tap:
                raise ParameterError(f"taps = {taps}: the run already has {state.tap} taps; "
                                     "give a larger total")
            cfg.taps = int(taps)
            meta["config"] = cfg.to_dict()
            atomic_write_text(out / "run.json", json.dumps(meta, indent=2))
    else:
        if cfg is None:
            raise ParameterError("cfg: no parameters given; pass a SimConfig")
        cfg.validate()
        if (out / "run.json").exists():
            raise ParameterError(f"out = {out}: already holds a run; use --resume {out} to continue "
                                 "it or choose another --out")
        from tapjump.outputs import make_manifest, prepare_folder

        # a new run goes only into a new or empty folder (or one a cut-short start of the same run left)
        prepare_folder(out, make_manifest("simulate", {}, {"config": cfg.to_dict()}))
        state, info = initial_packing(cfg)
        w = _Writer(out, cfg)
        w.create_store(cfg.n)
        row0 = tap0_row(cfg, state)
        meta = {
            "software": "tapjump", "version": software_version(),
            "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "units": "R", "radius": 1.0, "L": float(cfg.box), "N": int(cfg.n), "seed": int(cfg.seed),
            "config": cfg.to_dict(), "model": MODEL_CHOICES,
            "phi0_bulk": row0["phi_bulk"], "initial_settling": info,
        }
        atomic_write_text(out / "run.json", json.dumps(meta, indent=2))
        w.add(state, row0, None)
        w.flush(state)
    _loop(cfg, state, w, progress)
    return out


def _loop(cfg: SimConfig, state: State, w: _Writer, progress: bool) -> None:
    from tqdm.auto import tqdm

    def _on_term(signum, frame):
        raise _Terminate()

    old = None
    try:
        old = signal.signal(signal.SIGTERM, _on_term)
    except ValueError:  # not the main thread (dask worker)
        old = None
    # the progress bar counts the jumps of the 0.25 D column, or of the first threshold when 0.25 D is not one
    thr = [round(t * 100) for t in cfg.jump_thresholds_D]
    jkey = "jumps_025" if 25 in thr else f"jumps_{thr[0]:03d}"
    njumps = int(sum(r.get(jkey, 0) for r in w.rows))
    bar = tqdm(total=cfg.taps, initial=state.tap, unit="tap", disable=not progress,
               dynamic_ncols=True, desc="simulate")
    try:
        while state.tap < cfg.taps:
            res = do_tap(cfg, state)
            w.add(state, res.row, res.jumps)
            njumps += res.row[jkey]
            bar.update(1)
            bar.set_postfix(phi=f"{res.row['phi_bulk']:.4f}", **{jkey: njumps}, refresh=False)
            if state.tap % cfg.checkpoint_every == 0:
                w.flush(state)
    except (KeyboardInterrupt, _Terminate):
        # an interrupt inside do_tap can leave the state one tap ahead of the rows (the tap advanced, its
        # row not added): saving that state as the checkpoint would lose the tap's row on resume, so the
        # last consistent checkpoint (the previous flush) is kept instead
        if w.rows and int(w.rows[-1]["tap"]) == state.tap:
            w.flush(state)
        bar.close()
        raise KeyboardInterrupt from None
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)
    w.flush(state)
    bar.close()


@dataclass
class Run:
    """A run directory opened for reading (see :func:`load_run`).

    ``config`` is None, and ``phi`` and ``jumps`` may be None, for a directory
    opened with ``strict=False`` that holds only ``run.json`` and ``positions.zarr``.
    """

    path: Path
    meta: dict
    config: SimConfig | None
    phi: pd.DataFrame | None
    jumps: pd.DataFrame | None

    @property
    def L(self) -> float:
        """Box side (R)."""
        if self.config is not None:
            return float(self.config.box)
        return float(_find_key(self.meta, ("L", "box", "box_R")))

    @property
    def radius_R(self) -> float:
        """Sphere radius in the run's length unit (1: lengths in R)."""
        return float(_find_key(self.meta, ("radius", "radius_R")) or 1.0)

    @property
    def radii_R(self) -> np.ndarray | None:
        """One radius per sphere (R) where ``run.json`` lists them (polydisperse runs), else None."""
        radii = self.meta.get("radii")
        return np.asarray(radii, float) if isinstance(radii, list) else None

    def frame_um(self, frame: int, diameter_um: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sphere ids, unwrapped centres (x, y, z) and radii of stored frame ``frame``, micrometres.

        Parameters
        ----------
        frame : int
            Index of the stored frame (see :meth:`frame_of_tap`).
        diameter_um : float
            Bead diameter D that converts the run's units (R = D / 2) to micrometres.
        """
        um_per_R = 0.5 * diameter_um / self.radius_R
        p = self.unwrapped(frame).astype(float, copy=False)
        p *= um_per_R
        n = len(p)
        radii = self.radii_R
        r = (radii * um_per_R if radii is not None and len(radii) == n
             else np.full(n, self.radius_R * um_per_R))
        return np.arange(n, dtype=np.int64), p, r

    @property
    def taps(self) -> np.ndarray:
        """Tap number of each stored frame."""
        return self._group()["taps"][:]

    @property
    def n_frames(self) -> int:
        return int(self._group()["taps"].shape[0])

    def _group(self):
        import zarr
        return zarr.open_group(str(self.path / "positions.zarr"), mode="r")

    def positions(self, frame: int) -> np.ndarray:
        """Wrapped centres (N, 3) of stored frame ``frame`` (R)."""
        return self._group()["positions"][frame]

    def unwrapped(self, frame: int) -> np.ndarray:
        """Unwrapped centres (N, 3) of stored frame ``frame`` (R): x, y + L * images."""
        g = self._group()
        p = g["positions"][frame]
        p[:, :2] += self.L * g["images"][frame]
        return p

    def phi_profile(self, frame: int, dz: float = 0.5):
        """Packing-fraction profile Phi(z) of stored frame ``frame`` in slabs of ``dz`` R.

        Returns ``(z_centres_R, phi)``; see :func:`tapjump.simulation.simulator.packing.phi_profile`.
        """
        return phi_profile(self.positions(frame), self.L, dz=dz)

    def jumps_by_region(self, threshold_D: float = JUMP_D,
                        bins=((1, 250), (251, 1000), (1001, 2000), (2001, 4000), (4001, 7000), (7001, 10000)),
                        surface_R: float = 6.0, top_R: float = 2.0) -> pd.DataFrame:
        """Jumps (net per-tap displacement >= ``threshold_D``, dz < 0) by where they start, per range of taps.

        The region is that of the centre before the tap, against the previous
        tap's ``phi.csv`` row: ``floor`` (z < 3 R), ``near floor`` (below the bulk
        slab's ``bulk_lo_R``), ``surface`` (above ``h_surface_R - surface_R``),
        else ``bulk``; ``top layer`` counts the surface jumps within ``top_R`` of
        ``h_surface_R``.  Columns: ``taps`` (a-b), the four regions, ``top layer``,
        ``all``; a last row ``all`` sums the whole run.

        See Also
        --------
        jumps_by_definition : the counts under every definition of a jump (size,
            direction, region), the paper's reading among them.
        """
        j = self.jumps
        j = j[(j["d_D"] >= threshold_D) & (j["dz_D"] < 0)]
        before = self.phi.set_index("tap").shift(1).reindex(j["tap"].to_numpy())
        z = j["z_before"].to_numpy(float)
        hs = before["h_surface_R"].to_numpy(float)
        lo = before["bulk_lo_R"].to_numpy(float)
        region = np.where(z < 3.0, "floor", np.where(z < lo, "near floor",
                                                     np.where(z <= hs - surface_R, "bulk", "surface")))
        top = z > hs - top_R
        tap = j["tap"].to_numpy()
        rows = []
        for label, m in [(f"{a}-{b}", (tap >= a) & (tap <= b)) for a, b in bins] + [("all", tap >= 1)]:
            row = {"taps": label}
            for name in ("floor", "near floor", "bulk", "surface"):
                row[name] = int((region[m] == name).sum())
            row["top layer"] = int(top[m].sum())
            row["all"] = int(m.sum())
            rows.append(row)
        return pd.DataFrame(rows)

    def jumps_by_definition(self, early_taps: int = 250, definitions=None) -> pd.DataFrame:
        """The run's jump count under each definition of :mod:`tapjump.jumpdefs`, in the paper's terms.

        Parameters
        ----------
        early_taps : int
            The paper's "beginning" (taps 1 .. 250).
        definitions : sequence of JumpDefinition, optional
            Default :data:`tapjump.jumpdefs.DEFINITIONS` (the paper's reading
            :data:`~tapjump.jumpdefs.PAPER_JUMP` last).

        Returns
        -------
        DataFrame
            One row per definition: ``definition, size, direction, region,
            region_bounds, count, early, early_share, paper``; regions are read
            from the pre-tap centre against the previous tap's ``bulk_lo_R`` and
            ``bulk_hi_R`` in ``phi.csv``.
        """
        from tapjump.jumpdefs import DEFINITIONS, classify, count_per_tap, definitions_table

        defs = DEFINITIONS if definitions is None else tuple(definitions)
        T = int(self.phi["tap"].max())
        flagged = classify(self.jumps, self.phi, defs)
        return definitions_table(count_per_tap(flagged, T, defs), int(early_taps), defs)

    def frame_of_tap(self, tap: int) -> int:
        """Index of the frame holding the packing after ``tap``."""
        idx = np.flatnonzero(self.taps == tap)
        if idx.size == 0:
            raise ParameterError(f"tap = {tap}: not stored in {self.path} (save_every = "
                                 f"{self.config.save_every}); pick a stored tap")
        return int(idx[0])


def _find_key(d, names):
    """First numeric value under one of ``names`` in a nested dictionary (top level first)."""
    if isinstance(d, dict):
        for n in names:
            if n in d and isinstance(d[n], (int, float)):
                return d[n]
        for v in d.values():
            r = _find_key(v, names)
            if r is not None:
                return r
    return None


def load_run(path, *, strict: bool = True) -> Run:
    """Open a run directory written by :func:`simulate`: the one reader of run directories.

    Parameters
    ----------
    path : path-like
        The run directory.
    strict : bool
        True (the default): the directory must hold the simulator's
        ``run.json`` with its ``config``, ``phi.csv`` and ``jumps.parquet``.
        False: only ``run.json`` with the box side (``L`` or ``box``, R) and
        ``positions.zarr`` are needed; ``phi.csv`` and ``jumps.parquet`` are
        read where present (the renderer and the analysis read positions
        written by other tools this way).

    Returns
    -------
    Run
        ``.config`` (SimConfig), ``.meta`` (run.json), ``.phi`` (DataFrame),
        ``.jumps`` (DataFrame), ``.positions(frame)``, ``.unwrapped(frame)``,
        ``.frame_um(frame, diameter_um)``, ``.taps``.

    Raises
    ------
    SequenceError
        A file that is missing or cannot be read, named with the fix.
    """
    path = Path(path)
    if strict:
        try:
            meta = json.loads((path / "run.json").read_text())
            cfg = SimConfig.from_dict(meta["config"])
            phi = pd.read_csv(path / "phi.csv")
            jumps = pd.read_parquet(path / "jumps.parquet")
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise SequenceError(path, f"not a readable simulation run directory ({exc})",
                                "give a directory written by `tapjump simulate`") from None
        return Run(path, meta, cfg, phi, jumps)
    try:
        meta = json.loads((path / "run.json").read_text())
    except (OSError, ValueError) as exc:
        raise SequenceError(path / "run.json", f"cannot read the run parameters ({exc})",
                            "give a complete run directory written by `tapjump simulate`") from None
    if _find_key(meta, ("L", "box", "box_R")) is None:
        raise SequenceError(path / "run.json", "the box side (L or box, in R) is missing",
                            "give a run directory written by `tapjump simulate`")
    cfg = None
    if isinstance(meta.get("config"), dict):
        try:
            cfg = SimConfig.from_dict(meta["config"])
        except (TypeError, ValueError):
            cfg = None
    run = Run(path, meta, cfg, None, None)
    try:
        g = run._group()
        g["positions"], g["images"], g["taps"]
    except Exception as exc:  # noqa: BLE001 - any store failure is a bad input
        raise SequenceError(path / "positions.zarr", f"cannot open the positions store ({exc})",
                            "the store needs arrays positions (F, N, 3), images (F, N, 2) and taps (F,)") from None
    if (path / "phi.csv").is_file():
        run.phi = pd.read_csv(path / "phi.csv")
    if (path / "jumps.parquet").is_file():
        run.jumps = pd.read_parquet(path / "jumps.parquet")
    return run
