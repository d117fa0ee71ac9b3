"""What counts as a jump: the definitions tapjump reports side by side, in the paper's terms.

The PRL calls a jump "a displacement larger than all the others" that "always
yield[s] a large displacement in the direction of gravity" and corresponds "to
the fall of a bead in a hole located under it"; its examples are 0.48 D
(simulation) and 0.388 D (experiment, "from the upper visible layer to the
lower one").  Its packing fraction is a bulk quantity.  A definition here names
the three things such a sentence fixes:

* **size**: the net per-tap displacement ``d >= threshold`` (``measure="d"``),
  or the drop ``-dz >= threshold`` (``measure="drop"``), in D;
* **direction**: every definition asks dz < 0 (downwards); ``mostly_down``
  also asks the drop to exceed the horizontal displacement (a fall, not a
  roll);
* **region** of the centre before the tap, against that tap's pile
  (:data:`REGION_BOUNDS`): ``bulk`` (the slab where Phi is measured: at least
  ``floor_exclusion`` = 4 R above the floor and ``surface_exclusion`` = 6 R
  below the free surface), ``surface`` (the top 6 R), ``floor`` (the lowest
  4 R), or ``any``.

:data:`PAPER_JUMP` is the one taken as the paper's, chosen from its words and
the geometry before its count was looked at (docs/jumps.md): a start in the
bulk (the free surface is not a hole under a bead), a fall (more down than
sideways), and the shared threshold :data:`~tapjump.conventions.JUMP_D`
(0.25 D), below both of the paper's examples.

This module imports numpy and pandas only; the simulator's
``Run.jumps_by_definition``, ``tapjump paper`` and ``tapjump analyze`` all
count with :func:`classify`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from tapjump.conventions import JUMP_D

__all__ = ["JumpDefinition", "DEFINITIONS", "PAPER_JUMP", "REGION_BOUNDS", "regions", "classify",
           "count_per_tap", "definitions_table"]

#: Where a jump starts (centre before the tap, z up from the floor), in the words the reports use.
REGION_BOUNDS = {
    "bulk": "centre >= 4 R above the floor and >= 6 R below the free surface (the slab of Phi)",
    "surface": "centre within 6 R (3 D) of the free surface",
    "floor": "centre within 4 R (2 D) of the floor",
    "any": "anywhere in the pile",
}


@dataclass(frozen=True)
class JumpDefinition:
    """One reading of "a jump", in the paper's terms.

    Parameters
    ----------
    name : str
        Short key (column and file names).
    threshold_D : float
        Size threshold, D.
    measure : {"d", "drop"}
        ``"d"``: net per-tap displacement ``|dr| >= threshold_D``; ``"drop"``:
        ``-dz >= threshold_D``.  Both ask dz < 0.
    region : {"any", "bulk", "surface", "floor"}
        Where the centre was before the tap (:data:`REGION_BOUNDS`).
    mostly_down : bool
        Also ask ``-dz > sqrt(dx^2 + dy^2)``: farther down than sideways.
    """

    name: str
    threshold_D: float
    measure: str = "d"
    region: str = "any"
    mostly_down: bool = False

    def __post_init__(self):
        if self.measure not in ("d", "drop"):
            raise ValueError(f"measure = {self.measure!r}: 'd' or 'drop'")
        if self.region not in REGION_BOUNDS:
            raise ValueError(f"region = {self.region!r}: one of {tuple(REGION_BOUNDS)}")
        if not (self.threshold_D > 0):
            raise ValueError(f"threshold_D = {self.threshold_D!r}: must be > 0 (D)")

    @property
    def size(self) -> str:
        """The size condition in words, e.g. ``"d >= 0.25 D"``."""
        return (f"d >= {self.threshold_D:g} D" if self.measure == "d" else f"drop -dz >= {self.threshold_D:g} D")

    @property
    def direction(self) -> str:
        """The direction condition in words."""
        return "dz < 0, more down than sideways" if self.mostly_down else "dz < 0"

    def describe(self) -> str:
        """One line: size, direction and region."""
        return f"{self.size}; {self.direction}; {self.region}"

    def mask(self, d_D, dz_D, region) -> np.ndarray:
        """Which rows (net displacement ``d_D``, its vertical part ``dz_D``, both D; region labels) qualify."""
        d = np.asarray(d_D, dtype=float)
        dz = np.asarray(dz_D, dtype=float)
        size = d >= self.threshold_D if self.measure == "d" else -dz >= self.threshold_D
        m = size & (dz < 0)
        if self.mostly_down:
            m &= -dz > np.sqrt(np.maximum(d * d - dz * dz, 0.0))
        if self.region != "any":
            m &= np.asarray(region) == self.region
        return m


#: The definitions every report sets side by side; the first is the simulator's own ``jumps_025``.
DEFINITIONS = (
    JumpDefinition("d025", JUMP_D),
    JumpDefinition("d045", 0.45),
    JumpDefinition("d025_down", JUMP_D, mostly_down=True),
    JumpDefinition("surface_d025", JUMP_D, region="surface"),
    JumpDefinition("floor_d025", JUMP_D, region="floor"),
    JumpDefinition("bulk_d025", JUMP_D, region="bulk"),
    JumpDefinition("bulk_d045", 0.45, region="bulk"),
    JumpDefinition("bulk_drop040", 0.40, measure="drop", region="bulk"),
    JumpDefinition("bulk_fall025", JUMP_D, region="bulk", mostly_down=True),
)

#: The definition taken as the paper's (see the module docstring for why).
PAPER_JUMP = DEFINITIONS[-1]


def regions(z_before_R, lo_R, hi_R) -> np.ndarray:
    """Region labels of centres at height ``z_before_R`` against the bulk slab ``[lo_R, hi_R]`` (R).

    ``floor`` below ``lo_R``, ``surface`` above ``hi_R``, ``bulk`` in between
    (bounds included); a NaN bound (no pile known) gives ``any``.
    """
    z = np.asarray(z_before_R, dtype=float)
    lo = np.broadcast_to(np.asarray(lo_R, dtype=float), z.shape)
    hi = np.broadcast_to(np.asarray(hi_R, dtype=float), z.shape)
    out = np.where(z < lo, "floor", np.where(z > hi, "surface", "bulk")).astype(object)
    out[~(np.isfinite(lo) & np.isfinite(hi))] = "any"
    return out


def classify(jumps: pd.DataFrame, phi: pd.DataFrame | None = None, definitions=DEFINITIONS) -> pd.DataFrame:
    """Flag each displacement of a simulator jumps table by every definition.

    Parameters
    ----------
    jumps : DataFrame
        ``tap, d_D, dz_D`` and, for the regions, ``z_before`` (R): the
        simulator's ``jumps.parquet``.
    phi : DataFrame, optional
        The run's ``phi.csv`` (``tap, bulk_lo_R, bulk_hi_R``); the region of a
        jump at tap t is read against row t - 1 (the pile before the tap).
        Without it every region is ``any`` and region definitions count nothing.
    definitions : sequence of JumpDefinition

    Returns
    -------
    DataFrame
        ``jumps`` with a ``region`` column and one boolean column per
        definition name.
    """
    out = jumps.copy()
    if phi is not None and len(out):
        before = phi.set_index("tap")[["bulk_lo_R", "bulk_hi_R"]].reindex(out["tap"].to_numpy() - 1)
        reg = regions(out["z_before"].to_numpy(float), before["bulk_lo_R"].to_numpy(float),
                      before["bulk_hi_R"].to_numpy(float))
    else:
        reg = np.full(len(out), "any", dtype=object)
    out["region"] = reg
    for dfn in definitions:
        out[dfn.name] = dfn.mask(out["d_D"].to_numpy(float), out["dz_D"].to_numpy(float), reg)
    return out


def count_per_tap(flagged: pd.DataFrame, T: int, definitions=DEFINITIONS) -> dict[str, np.ndarray]:
    """Per-tap counts (index 0 .. T; tap 0 is the initial packing and counts nothing) of each definition."""
    taps = flagged["tap"].to_numpy(int)
    ok = (taps >= 1) & (taps <= T)
    return {d.name: np.bincount(taps[ok & flagged[d.name].to_numpy(bool)], minlength=T + 1)[:T + 1]
            for d in definitions}


def definitions_table(counts: dict[str, np.ndarray], early_taps: int, definitions=DEFINITIONS) -> pd.DataFrame:
    """One row per definition: its terms, the count over the run and the share in taps 1 .. ``early_taps``.

    Parameters
    ----------
    counts : dict
        :func:`count_per_tap` output.
    early_taps : int
        "The beginning" (the paper: the first 250 taps).
    """
    rows = []
    for d in definitions:
        c = counts[d.name]
        tot = int(c[1:].sum())
        early = int(c[1:early_taps + 1].sum())
        rows.append({"definition": d.name, "size": d.size, "direction": d.direction, "region": d.region,
                     "region_bounds": REGION_BOUNDS[d.region], "count": tot, "early": early,
                     "early_share": early / tot if tot else np.nan, "paper": d == PAPER_JUMP})
    return pd.DataFrame(rows)
