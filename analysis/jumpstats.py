"""Jump statistics: per tap and cumulative, early fraction, length and direction, rate against Gamma.

A jump at tap t compares images t-1 and t.  The shared definition (:data:`tapjump.conventions.JUMP_D`) is a net
displacement of at least ``jump_D`` (0.25 D); :func:`threshold_jumps` applies it to any positions
table (tracked, simulated or true), so the tracker's positions and the truth are counted the
same way.  The tracker's own catalogue (``jumps.parquet``, relative to the layer mean) can be
analysed by the same functions.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from tapjump.conventions import AMBIGUOUS_D, CATALOGUE_CORE_COLUMNS, JUMP_D

from .vanhove import displacements

__all__ = ["threshold_jumps", "per_tap", "summary", "length_direction", "rate_vs_gamma", "by_definition",
           "CATALOGUE_COLUMNS"]

CATALOGUE_COLUMNS = CATALOGUE_CORE_COLUMNS


def threshold_jumps(positions: pd.DataFrame, *, diameter_um: float, jump_D: float = JUMP_D,
               ambiguous_D: float = AMBIGUOUS_D, disp: pd.DataFrame | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Jumps by the shared definition: a net displacement >= ``jump_D`` between consecutive images.

    Parameters
    ----------
    positions : pandas.DataFrame
        ``tap, particle, x_um, y_um, z_um`` (µm).
    diameter_um : float
        Bead diameter D, µm.
    jump_D, ambiguous_D : float
        Jump threshold and lower end of the ambiguous band, D.
    disp : pandas.DataFrame, optional
        Raw displacements already computed (:func:`tapjump.analysis.vanhove.displacements`).

    Returns
    -------
    (pandas.DataFrame, pandas.DataFrame)
        The catalogue (``CATALOGUE_COLUMNS``, largest first) and the ambiguous displacements
        (same columns, ``ambiguous_D <= d < jump_D``).
    """
    d = displacements(positions, diameter_um=diameter_um) if disp is None else disp
    d = d.assign(x_before_um=d["x_um"] - d["dx_um"], y_before_um=d["y_um"] - d["dy_um"],
                 z_before_um=d["z_um"] - d["dz_um"], downward=d["dz_um"] < 0)
    jumps = d[d["d_D"] >= jump_D][CATALOGUE_COLUMNS].sort_values("d_D", ascending=False).reset_index(drop=True)
    amb = d[(d["d_D"] >= ambiguous_D) & (d["d_D"] < jump_D)][CATALOGUE_COLUMNS].reset_index(drop=True)
    return jumps, amb


def by_definition(disp: pd.DataFrame, *, diameter_um: float, early_taps: int = 250) -> pd.DataFrame:
    """The jump count under each definition of :mod:`tapjump.jumpdefs` that images can measure.

    Images show no free surface, so only the definitions without a region
    (size and direction) are counted; the region ones of the simulator are
    left out.

    Parameters
    ----------
    disp : pandas.DataFrame
        Raw per-tap displacements (:func:`tapjump.analysis.vanhove.displacements`):
        ``tap, d_D, dz_um``.
    diameter_um : float
        Bead diameter D, µm.
    early_taps : int
        "The beginning": taps 1 .. ``early_taps``.

    Returns
    -------
    pandas.DataFrame
        ``definition, size, direction, region, region_bounds, count, early,
        early_share, paper`` (see :func:`tapjump.jumpdefs.definitions_table`).
    """
    from tapjump.jumpdefs import DEFINITIONS, classify, count_per_tap, definitions_table

    defs = tuple(d for d in DEFINITIONS if d.region == "any")
    j = pd.DataFrame({"tap": disp["tap"].to_numpy(int), "d_D": disp["d_D"].to_numpy(float),
                      "dz_D": disp["dz_um"].to_numpy(float) / float(diameter_um)})
    T = int(j["tap"].max()) if len(j) else 0
    return definitions_table(count_per_tap(classify(j, None, defs), T, defs), int(early_taps), defs)


def per_tap(catalogue: pd.DataFrame, disp: pd.DataFrame) -> pd.DataFrame:
    """Jumps per tap, cumulative, and per bead.

    Parameters
    ----------
    catalogue : pandas.DataFrame
        Jumps (``tap`` at least).
    disp : pandas.DataFrame
        Displacements (``tap, particle``): the beads that could have jumped at each tap.

    Returns
    -------
    pandas.DataFrame
        ``tap, n_beads, n_jumps, cumulative, rate`` (jumps per bead per tap), one row per tap
        with displacements.
    """
    taps = np.unique(disp["tap"].to_numpy(np.int64))
    nb = disp.groupby("tap").size().reindex(taps, fill_value=0)
    nj = catalogue.groupby("tap").size().reindex(taps, fill_value=0) if len(catalogue) else pd.Series(0, index=taps)
    out = pd.DataFrame({"tap": taps, "n_beads": nb.to_numpy(np.int64), "n_jumps": nj.to_numpy(np.int64)})
    out["cumulative"] = out["n_jumps"].cumsum()
    out["rate"] = np.where(out["n_beads"] > 0, out["n_jumps"] / out["n_beads"].clip(lower=1), np.nan)
    return out


def summary(catalogue: pd.DataFrame, table: pd.DataFrame, *, early_taps: int = 250, n_ambiguous: int = 0) -> dict:
    """Counts of the catalogue with their Poisson sampling errors.

    Parameters
    ----------
    catalogue : pandas.DataFrame
        Jumps (``tap, d_D`` and ``dz_um`` or ``downward``).
    table : pandas.DataFrame
        Output of :func:`per_tap`.
    early_taps : int
        Taps counted as "first" (the paper: the great majority of jumps happen in the first 250).
    n_ambiguous : int
        Ambiguous displacements (reported beside the count).

    Returns
    -------
    dict
        ``n_jumps, n_jumps_err`` (sqrt n), ``n_ambiguous``, ``n_taps``, ``bead_taps``, ``rate`` and
        ``rate_err`` (jumps per bead per tap), ``n_early``, ``fraction_early`` (of the jumps, at taps
        <= ``early_taps``), ``early_complete`` (the sequence reaches tap ``early_taps``), ``mean_d_D``,
        ``downward_fraction``.
    """
    n = len(catalogue)
    bead_taps = int(table["n_beads"].sum()) if len(table) else 0
    first = int(table["tap"].min()) if len(table) else 0
    early = catalogue[catalogue["tap"] <= early_taps] if n else catalogue
    down = (catalogue["downward"] if "downward" in catalogue else catalogue["dz_um"] < 0) if n else []
    return {
        "n_jumps": n, "n_jumps_err": float(np.sqrt(n)), "n_ambiguous": int(n_ambiguous),
        "n_taps": int(len(table)), "bead_taps": bead_taps,
        "rate": n / bead_taps if bead_taps else float("nan"),
        "rate_err": np.sqrt(max(n, 1)) / bead_taps if bead_taps else float("nan"),
        "n_early": int(len(early)), "fraction_early": len(early) / n if n else float("nan"),
        "early_taps": int(early_taps), "early_complete": bool(len(table) and table["tap"].max() >= early_taps
                                                             and first <= 1),
        "mean_d_D": float(catalogue["d_D"].mean()) if n else float("nan"),
        "downward_fraction": float(np.mean(down)) if n else float("nan"),
    }


def length_direction(catalogue: pd.DataFrame, *, bins: int = 12) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Distributions of jump length (D) and direction (cosine of the angle to the upward vertical).

    Parameters
    ----------
    catalogue : pandas.DataFrame
        Jumps with ``dx_um, dy_um, dz_um, d_D``.
    bins : int
        Histogram bins.

    Returns
    -------
    (pandas.DataFrame, pandas.DataFrame)
        ``lo_D, hi_D, count`` and ``lo_cos, hi_cos, count`` (cos = dz / d: -1 straight down).
    """
    d = catalogue["d_D"].to_numpy(float)
    if len(d):
        cnt, e = np.histogram(d, bins=bins, range=(min(d.min(), 0.25) * 0.95, d.max() * 1.05 + 1e-12))
    else:
        cnt, e = np.zeros(bins, int), np.linspace(0.25, 1.0, bins + 1)
    lengths = pd.DataFrame({"lo_D": e[:-1], "hi_D": e[1:], "count": cnt})
    dn = np.sqrt(catalogue["dx_um"] ** 2 + catalogue["dy_um"] ** 2 + catalogue["dz_um"] ** 2).to_numpy(float)
    cos = np.divide(catalogue["dz_um"].to_numpy(float), dn, out=np.zeros_like(dn), where=dn > 0)
    cnt, e = np.histogram(cos, bins=bins, range=(-1, 1))
    return lengths, pd.DataFrame({"lo_cos": e[:-1], "hi_cos": e[1:], "count": cnt})


def rate_vs_gamma(table: pd.DataFrame, gamma: pd.DataFrame, *, bins: int = 8,
                  lift_off_gamma: float = 1.0) -> tuple[pd.DataFrame, dict]:
    """Jump rate (per bead per tap) against the tap intensity Gamma.

    Parameters
    ----------
    table : pandas.DataFrame
        Output of :func:`per_tap`.
    gamma : pandas.DataFrame
        ``tap, gamma`` (and optionally ``lift_off``), e.g. :func:`tapjump.acquisition.taplog.align_taps`.
    bins : int
        Gamma bins (equal width between the smallest and largest Gamma above lift-off).
    lift_off_gamma : float
        Taps with Gamma <= this (or ``lift_off`` False) are excluded.

    Returns
    -------
    (pandas.DataFrame, dict)
        ``gamma_lo, gamma_hi, gamma_mean, n_taps, bead_taps, n_jumps, rate, rate_err`` (Poisson) and a
        note ``{"n_excluded": ..., "excluded_taps": [...], "n_no_gamma": ...}``.
    """
    g = gamma[["tap", "gamma"] + (["lift_off"] if "lift_off" in gamma else [])].drop_duplicates("tap")
    m = table.merge(g, on="tap", how="left")
    no_g = m["gamma"].isna()
    below = ~no_g & (m["gamma"] <= lift_off_gamma)
    if "lift_off" in m:
        below |= ~no_g & ~m["lift_off"].fillna(True).astype(bool)
    keep = m[~no_g & ~below]
    note = {"n_excluded": int(below.sum()), "excluded_taps": [int(t) for t in m.loc[below, "tap"]],
            "n_no_gamma": int(no_g.sum()), "lift_off_gamma": float(lift_off_gamma)}
    cols = ["gamma_lo", "gamma_hi", "gamma_mean", "n_taps", "bead_taps", "n_jumps", "rate", "rate_err"]
    if keep.empty:
        return pd.DataFrame(columns=cols), note
    lo, hi = float(keep["gamma"].min()), float(keep["gamma"].max())
    edges = np.linspace(lo, hi if hi > lo else lo + 1e-9, bins + 1)
    k = np.clip(np.searchsorted(edges, keep["gamma"].to_numpy(), side="right") - 1, 0, bins - 1)
    rows = []
    for b in range(bins):
        s = keep[k == b]
        if s.empty:
            continue
        bt, nj = int(s["n_beads"].sum()), int(s["n_jumps"].sum())
        rows.append((edges[b], edges[b + 1], float(s["gamma"].mean()), len(s), bt, nj,
                     nj / bt if bt else np.nan, np.sqrt(max(nj, 1)) / bt if bt else np.nan))
    return pd.DataFrame(rows, columns=cols), note
