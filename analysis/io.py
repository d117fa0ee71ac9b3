"""Open what ``tapjump analyze`` reads: a tracker folder, a simulator run or a rendered sequence's truth.

Every input becomes the same :class:`Experiment`: a positions table with at least
``tap, particle, x_um, y_um, z_um`` (image frame, µm, z up), a jump catalogue
(the tracker's own, or the shared definition applied to the positions), the bead
diameter, and where they exist the image sequence and the per-tap Gamma.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from tapjump.conventions import DIAMETER_UM
from tapjump.errors import SequenceError

__all__ = ["Experiment", "load_experiment", "open_images", "trajectories", "POSITION_KEYS"]

#: Columns every positions table handed to the analysis carries.
POSITION_KEYS = ["tap", "particle", "x_um", "y_um", "z_um"]


@dataclass
class Experiment:
    """One tap sequence's bead positions, in the analysis' common form.

    Attributes
    ----------
    positions : pandas.DataFrame
        One row per bead per image: ``tap, particle, x_um, y_um, z_um`` (µm) and, where the source
        has them, ``r_um``, ``edge``, ``visible``.
    catalogue : pandas.DataFrame or None
        The tracker's jump catalogue (``jumps.parquet``); None when the source has none (the
        analysis then applies the shared jump definition to the positions).
    diameter_um : float
        Bead diameter D, µm.
    kind : str
        ``"tracked"``, ``"simulation"`` or ``"truth"``.
    path : pathlib.Path
        The folder read.
    sequence_path : pathlib.Path or None
        The image sequence the positions came from (for the gallery and the viewer), if known and present.
    gamma : pandas.DataFrame or None
        ``tap, gamma, lift_off`` from the sequence metadata, if it has Gamma.
    meta : dict
        The source's ``run.json`` (or ``sequence.json``).
    z_floor_um : float or None
        Height of the container floor, µm, where known.
    files : list of pathlib.Path
        The files read (their hashes go into ``analysis.json``).
    missing_sequence : str or None
        The image sequence the tracker's ``run.json`` names when it is not there (moved or on
        another machine).
    reading : dict
        The options ``tapjump track`` opened the sequence with (``--voxel-um``, ``--axes``,
        ``--channel``, ...), so the images are read again the same way.
    """

    positions: pd.DataFrame
    catalogue: pd.DataFrame | None
    diameter_um: float
    kind: str
    path: Path
    sequence_path: Path | None = None
    gamma: pd.DataFrame | None = None
    meta: dict = field(default_factory=dict)
    z_floor_um: float | None = None
    files: list = field(default_factory=list)
    missing_sequence: str | None = None
    reading: dict = field(default_factory=dict)

    @property
    def taps(self) -> np.ndarray:
        """Sorted tap numbers with positions (int64)."""
        return np.unique(self.positions["tap"].to_numpy(np.int64))


def _check_columns(df: pd.DataFrame, path, what: str) -> None:
    missing = [c for c in POSITION_KEYS if c not in df.columns]
    if missing:
        raise SequenceError(path, f"the {what} lacks columns {missing}",
                            "give the output folder of `tapjump track` (positions.parquet), a simulation run "
                            "or a rendered sequence with truth.parquet")
    bad = ~np.isfinite(df[["x_um", "y_um", "z_um"]].to_numpy(float)).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise SequenceError(path, f"row {i} of the {what} (tap {int(df['tap'].iloc[i])}, particle "
                            f"{int(df['particle'].iloc[i])}) has a NaN or infinite position",
                            "drop or fix that row; positions must be finite micrometres")
    if df.duplicated(["tap", "particle"]).any():
        d = df.loc[df.duplicated(["tap", "particle"], keep=False), ["tap", "particle"]].iloc[0]
        raise SequenceError(path, f"particle {int(d['particle'])} appears twice at tap {int(d['tap'])} in the {what}",
                            "each (tap, particle) must be one row; relink the trajectories")


def _read_table(path: Path) -> pd.DataFrame:
    try:
        return pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
    except Exception as exc:  # noqa: BLE001 - any reader failure is a bad input file
        raise SequenceError(path, f"cannot read the table ({type(exc).__name__}: {exc})",
                            "re-run the stage that wrote it (the file is truncated or not a table)") from None


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SequenceError(path, f"cannot read the JSON sidecar ({exc})",
                            "re-run the stage that wrote the folder (the sidecar is truncated or missing)") from None


def open_images(path, reading: dict | None = None):
    """Open an image sequence with the reading options a tracker run recorded (None-valued ones left out).

    Parameters
    ----------
    path : path-like
        The sequence.
    reading : dict, optional
        ``run.json``'s ``input.reading``: ``voxel_um``, ``axes``, ``channel``, ``diameter_um``,
        ``origin_um``, ``z_scale``.

    Returns
    -------
    TapSequence
    """
    from tapjump.acquisition import open_sequence
    from tapjump.errors import notes_to

    keys = ("voxel_um", "axes", "channel", "diameter_um", "origin_um", "z_scale")
    kw = {k: v for k, v in (reading or {}).items() if k in keys and v is not None}
    with notes_to(lambda message: None):   # the notes were given when the sequence was tracked
        return open_sequence(path, **kw)


def _gamma_from_sequence(seq_path: Path, reading: dict | None = None) -> pd.DataFrame | None:
    """``tap, gamma, lift_off`` from the sequence's metadata (any format acquisition reads), or None."""
    try:
        seq = open_images(seq_path, reading)
    except SequenceError:
        return None
    g = seq.meta.gamma
    if g is None or not len(g):
        return None
    df = pd.DataFrame({"tap": np.asarray(seq.taps, np.int64),
                       "gamma": pd.to_numeric(pd.Series(list(g), dtype=object), errors="coerce").astype(float)})
    df["lift_off"] = df["gamma"] > 1.0
    return df.dropna().reset_index(drop=True)


def load_experiment(path, *, diameter_um: float | None = None, sequence=None) -> Experiment:
    """Open a tracker output folder, a simulation run directory or a rendered sequence (its truth).

    Parameters
    ----------
    path : path-like
        A folder with ``positions.parquet`` (``tapjump track``), with ``positions.zarr``
        (``tapjump simulate``; positions in R are converted to µm with ``diameter_um``), or with
        ``truth.parquet`` (``tapjump render``; periodic copies of one bead become separate
        particles ``particle + copy * (max particle + 1)``).  A ``.parquet``/``.csv`` positions
        table is read as it is.
    diameter_um : float, optional
        Bead diameter D, µm (default: from ``run.json``/``sequence.json``, else 600).
    sequence : path-like, optional
        The image sequence (for the gallery and the viewer); default the one named in the
        tracker's ``run.json`` or the rendered folder itself.

    Returns
    -------
    Experiment

    Raises
    ------
    SequenceError
        When the folder is none of those, or its tables are unreadable or lack columns.
    """
    path = Path(path)
    if not path.exists():
        raise SequenceError(path, "does not exist", "give the output folder of `tapjump track` (or a simulation "
                            "run, or a rendered sequence with truth.parquet)")
    catalogue, meta, seq_path, z_floor, missing_seq = None, {}, None, None, None
    if path.is_file():
        pos = _read_table(path)
        kind, D = "tracked", diameter_um or DIAMETER_UM
    elif (path / "positions.parquet").is_file():
        pos = _read_table(path / "positions.parquet")
        meta = _read_json(path / "run.json") if (path / "run.json").is_file() else {}
        jp = path / "jumps.parquet"
        catalogue = _read_table(jp) if jp.is_file() else None
        D = float(diameter_um or meta.get("diameter_um") or DIAMETER_UM)
        inp = (meta.get("input") or {}).get("path")
        rel = (meta.get("input") or {}).get("path_from_out")
        if inp:
            # where it lies from the tracked folder (both moved together), else as written (resolved at track time)
            # (a relative path is never taken from the current directory: an older run.json's relative path is
            # tried from the tracked folder)
            for cand in ([path / rel] if rel else []) + [Path(inp) if Path(inp).is_absolute() else path / inp]:
                if cand.exists():
                    seq_path = Path(os.path.normpath(cand))
                    break
            else:
                missing_seq = str(inp)
        z_floor = (meta.get("scene") or {}).get("z_floor_um")
        kind = "tracked"
    elif (path / "positions.zarr").exists():
        from tapjump.simulation.simulator.run import load_run  # numba and zarr only for simulation runs

        D = float(diameter_um or DIAMETER_UM)
        run = load_run(path, strict=False)
        rows = []
        for f, t in enumerate(run.taps):
            ids, xyz, r = run.frame_um(f, D)
            rows.append(pd.DataFrame({"tap": np.full(len(ids), int(t), np.int64), "particle": ids,
                                      "x_um": xyz[:, 0], "y_um": xyz[:, 1], "z_um": xyz[:, 2], "r_um": r}))
        pos = pd.concat(rows, ignore_index=True)
        meta = run.meta
        z_floor = 0.0
        kind = "simulation"
    elif (path / "truth.parquet").is_file():
        pos = _read_table(path / "truth.parquet")
        meta = _read_json(path / "sequence.json") if (path / "sequence.json").is_file() else {}
        D = float(diameter_um or meta.get("diameter_um") or DIAMETER_UM)
        if "copy" in pos.columns:
            big = int(pos["particle"].max()) + 1
            pos = pos.assign(particle=pos["particle"].astype(np.int64) + big * pos["copy"].astype(np.int64))
        seq_path = path
        z_floor = meta.get("z_floor_um")
        kind = "truth"
    else:
        raise SequenceError(path, "holds no positions.parquet (tracker), positions.zarr (simulator) nor "
                            "truth.parquet (renderer)",
                            "run `tapjump track SEQ --out DIR` first and give DIR")
    if sequence is not None:
        seq_path, missing_seq = Path(sequence), None
        if not seq_path.exists():
            raise SequenceError(seq_path, "the image sequence does not exist",
                                "give the folder or file `tapjump track` read (or leave --seq out)")
    _check_columns(pos, path, "positions table")
    if len(pos) == 0:
        why = "; ".join((meta.get("diagnoses") or [])) or (meta.get("summary") or {}).get("empty_catalogue_reason")
        raise SequenceError(path, "the positions table holds no bead: there is nothing to analyse"
                            + (f" (the tracker said: {why})" if why else ""),
                            "check the images and the tracking settings (run.json), then track again")
    pos = pos.sort_values(["tap", "particle"], kind="stable").reset_index(drop=True)
    pos["tap"] = pos["tap"].astype(np.int64)
    pos["particle"] = pos["particle"].astype(np.int64)
    reading = dict((meta.get("input") or {}).get("reading") or {}) if kind == "tracked" else {}
    gamma = _gamma_from_sequence(seq_path, reading) if seq_path is not None else None
    if path.is_file():
        files = [path]
    else:
        names = {"tracked": ("positions.parquet", "jumps.parquet", "run.json"), "truth": ("truth.parquet",
                 "sequence.json"), "simulation": ("run.json", "jumps.parquet")}[kind]
        files = [path / n for n in names if (path / n).is_file()]
    return Experiment(pos, catalogue, D, kind, path, seq_path, gamma, meta,
                      None if z_floor is None else float(z_floor), files, missing_seq, reading)


def trajectories(positions: pd.DataFrame) -> pd.DataFrame:
    """The positions as a trackpy trajectory table in micrometres.

    Parameters
    ----------
    positions : pandas.DataFrame
        ``tap, particle, x_um, y_um, z_um`` (µm).

    Returns
    -------
    pandas.DataFrame
        ``frame`` (= tap), ``particle``, ``x, y, z`` (µm, so ``mpp=1`` and ``fps=1`` give lags in
        taps) and the original ``tap, x_um, y_um, z_um``; ready for ``trackpy.emsd``,
        ``trackpy.msd``, ``trackpy.compute_drift`` and, after
        ``.set_index(['frame', 'particle'])['x'].unstack()``, ``trackpy.vanhove``.
    """
    t = positions[POSITION_KEYS].copy()
    t["frame"] = t["tap"].astype(np.int64)
    t["x"], t["y"], t["z"] = t["x_um"], t["y_um"], t["z_um"]
    return t[["frame", "particle", "x", "y", "z", "tap", "x_um", "y_um", "z_um"]].reset_index(drop=True)
