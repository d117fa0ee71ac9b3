"""Where the bead positions come from: a simulation run directory or a positions table, in micrometres."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from tapjump.conventions import DIAMETER_UM
from tapjump.errors import ParameterError, SequenceError
from tapjump.simulation.simulator.run import load_run

__all__ = ["PositionSource", "load_positions"]


@dataclass
class PositionSource:
    """Bead positions per tap, in micrometres, from a simulation run or a table.

    Attributes
    ----------
    taps : numpy.ndarray of int
        Taps with stored positions.
    box_xy_um : tuple of 2 float or None
        Periodic box side (Lx, Ly), micrometres, or None for a non-periodic table.
    jumps : pandas.DataFrame or None
        Recorded jumps (``tap, particle, x_um, y_um, z_um, d_D``, position
        after the jump), micrometres.
    meta : dict
        ``run.json`` of a simulation run (empty for tables).
    """

    taps: np.ndarray
    box_xy_um: tuple | None
    jumps: pd.DataFrame | None
    meta: dict
    _frame: object = field(repr=False, default=None)

    def frame(self, tap: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(particle ids, unwrapped centres (x, y, z) um (N, 3), radii um) at ``tap``."""
        return self._frame(int(tap))


def load_positions(source, *, diameter_um: float = DIAMETER_UM) -> PositionSource:
    """Open bead positions: a simulation run directory, a parquet/CSV table or a DataFrame.

    Parameters
    ----------
    source : path-like or pandas.DataFrame
        A run directory (``run.json``, ``positions.zarr`` with ``positions``
        (F, N, 3) in R, ``images`` (F, N, 2) and ``taps`` (F,), optional
        ``jumps.parquet``; a ``radii`` list in ``run.json`` gives
        polydisperse radii in R), or a table with columns
        ``tap, particle, x_um, y_um, z_um[, r_um]`` (``r_um`` per bead gives
        polydispersity).
    diameter_um : float
        Bead diameter converting R units to micrometres (R = D/2) and the
        radius of table rows without ``r_um``.

    Returns
    -------
    PositionSource
    """
    if isinstance(source, pd.DataFrame):
        return _table_source(source, diameter_um, None)
    path = Path(source)
    if path.is_dir() and (path / "positions.zarr").exists():
        return _run_source(path, diameter_um)
    if path.is_file() and path.suffix in (".parquet", ".csv"):
        try:
            df = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
        except Exception as exc:  # noqa: BLE001 - any reader failure is a bad input file
            raise SequenceError(path, f"cannot read the positions table ({exc})",
                                "give a parquet or CSV file with tap, particle, x_um, y_um, z_um columns") from None
        return _table_source(df, diameter_um, path)
    raise SequenceError(path, "not a simulation run directory (no positions.zarr) nor a positions table",
                        "give a run directory from `tapjump simulate` or a .parquet/.csv positions table")


def _table_source(df: pd.DataFrame, diameter_um, path) -> PositionSource:
    need = ["tap", "particle", "x_um", "y_um", "z_um"]
    missing = [c for c in need if c not in df.columns]
    if missing:
        raise SequenceError(path, f"the positions table lacks columns {missing}",
                            "give columns tap, particle, x_um, y_um, z_um (and optionally r_um)")
    df = df.sort_values(["tap", "particle"])
    groups = {int(t): g for t, g in df.groupby("tap", sort=True)}

    def frame(tap):
        if tap not in groups:
            raise ParameterError(f"tap {tap} is not in the positions table; available taps "
                                 f"{min(groups)}..{max(groups)}")
        g = groups[tap]
        r = g["r_um"].to_numpy(float) if "r_um" in g.columns else np.full(len(g), 0.5 * diameter_um)
        return g["particle"].to_numpy(np.int64), g[["x_um", "y_um", "z_um"]].to_numpy(float), r

    return PositionSource(np.array(sorted(groups), np.int64), None, None, {}, frame)


def _run_source(path: Path, diameter_um) -> PositionSource:
    run = load_run(path, strict=False)
    um_per_R = 0.5 * diameter_um / run.radius_R
    taps = np.asarray(run.taps, np.int64)
    index = {int(t): f for f, t in enumerate(taps)}
    Lum = run.L * um_per_R

    def frame(tap):
        if tap not in index:
            raise ParameterError(f"tap {tap} is not stored in {path / 'positions.zarr'} (stored taps "
                                 f"{taps[0]}..{taps[-1]}, {len(taps)} frames); choose stored taps")
        return run.frame_um(index[tap], diameter_um)

    jumps = None
    if run.jumps is not None:
        j = run.jumps
        jumps = pd.DataFrame({
            "tap": j["tap"].to_numpy(np.int64),
            "particle": j["sphere"].to_numpy(np.int64),
            "x_um": j["x_after"].to_numpy(float) * um_per_R,
            "y_um": j["y_after"].to_numpy(float) * um_per_R,
            "z_um": j["z_after"].to_numpy(float) * um_per_R,
            "d_D": j["d_D"].to_numpy(float),
        })
    return PositionSource(taps, (Lum, Lum), jumps, run.meta, frame)
