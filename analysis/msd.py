"""Mean squared displacement over beads, raw and with the per-layer drift removed.

Lags are in taps (image t is the packing after tap t), lengths in µm (and D in the
``_D2`` column).  Two averages:

* ``origin="start"`` (the paper's fig. 4): <(r(t0 + lag) - r(t0))²> over the beads
  present at the first image t0 and at t0 + lag.  Compaction is not stationary, so
  this is the quantity the paper plots.
* ``origin="all"``: averaged over every time origin, as :func:`trackpy.emsd`
  (the tests check the two agree).

Drift: each horizontal layer (thickness ``layer_D`` D, binned on the bead's height at
the earlier image) moves on average between taps (the pile settles, the stage
shifts).  The drift of a layer between consecutive images is the *median* step of its
beads (robust to the rare jumps); the drift-removed trajectory accumulates each bead's
steps minus the drift of the layer it was in.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from tapjump.conventions import LAYER_D, layer_index
from tapjump.errors import ParameterError

__all__ = ["layer_drift", "remove_layer_drift", "msd", "fit_exponent"]

_AX = ("x", "y", "z")
_COLS = ["x_um", "y_um", "z_um"]


def _steps(positions: pd.DataFrame) -> pd.DataFrame:
    """Steps between consecutive images of each particle: tap, prev_tap, particle, layer z, dx, dy, dz."""
    p = positions.sort_values(["particle", "tap"], kind="stable")
    same = p["particle"].to_numpy()[1:] == p["particle"].to_numpy()[:-1]
    a, b = p.iloc[:-1][same], p.iloc[1:][same]
    out = pd.DataFrame({"tap": b["tap"].to_numpy(np.int64), "prev_tap": a["tap"].to_numpy(np.int64),
                        "particle": b["particle"].to_numpy(np.int64), "z_prev_um": a["z_um"].to_numpy(float)})
    for c in _COLS:
        out["d" + c] = b[c].to_numpy(float) - a[c].to_numpy(float)
    return out


def layer_drift(positions: pd.DataFrame, *, diameter_um: float, layer_D: float = LAYER_D,
                z0_um: float | None = None) -> pd.DataFrame:
    """Median step of each horizontal layer between consecutive images.

    Parameters
    ----------
    positions : pandas.DataFrame
        ``tap, particle, x_um, y_um, z_um`` (µm).
    diameter_um : float
        Bead diameter D, µm.
    layer_D : float
        Layer thickness, D.
    z0_um : float, optional
        Bottom of layer 0, µm (default: the lowest centre of the table).

    Returns
    -------
    pandas.DataFrame
        ``tap, layer, z_lo_um, drift_x_um, drift_y_um, drift_z_um, n`` for the step from the
        previous tap to ``tap`` (only steps between consecutive taps count).
    """
    if not (layer_D > 0 and diameter_um > 0):
        raise ParameterError(f"layer_D={layer_D!r} and diameter_um={diameter_um!r} must be positive")
    z0 = float(positions["z_um"].min()) if z0_um is None else float(z0_um)
    s = _steps(positions)
    s = s[s["tap"] - s["prev_tap"] == 1]
    s = s.assign(layer=layer_index(s["z_prev_um"], z0, layer_D * diameter_um))
    g = s.groupby(["tap", "layer"])
    d = g[["dx_um", "dy_um", "dz_um"]].median()
    d.columns = ["drift_x_um", "drift_y_um", "drift_z_um"]
    d["n"] = g.size()
    d = d.reset_index()
    d.insert(2, "z_lo_um", z0 + d["layer"] * layer_D * diameter_um)
    return d


def remove_layer_drift(positions: pd.DataFrame, *, diameter_um: float, layer_D: float = LAYER_D,
                       z0_um: float | None = None) -> pd.DataFrame:
    """Positions with each layer's accumulated drift removed (same rows and columns).

    Each bead keeps its first position; later positions are the first plus the sum of its steps,
    each step minus the median step of the layer the bead was in at the earlier image (steps over
    a gap of several taps subtract the drift of every tap in the gap; a layer without a drift
    estimate at some tap takes the median step of all beads at that tap).

    Parameters
    ----------
    positions : pandas.DataFrame
        ``tap, particle, x_um, y_um, z_um`` (µm).
    diameter_um, layer_D, z0_um
        As in :func:`layer_drift`.

    Returns
    -------
    pandas.DataFrame
        A copy of ``positions`` sorted by (tap, particle) with drift-corrected ``x_um, y_um, z_um``.
    """
    z0 = float(positions["z_um"].min()) if z0_um is None else float(z0_um)
    layer_um = layer_D * diameter_um
    drift = layer_drift(positions, diameter_um=diameter_um, layer_D=layer_D, z0_um=z0)
    p = positions.sort_values(["particle", "tap"], kind="stable").reset_index(drop=True)
    taps = np.unique(p["tap"].to_numpy(np.int64))
    if len(taps) < 2:
        return p.sort_values(["tap", "particle"], kind="stable").reset_index(drop=True)
    t_lo, t_hi = int(taps[0]), int(taps[-1])
    layers = layer_index(p["z_um"], z0, layer_um)
    l_lo, l_hi = int(layers.min()), int(layers.max())
    nt, nl = t_hi - t_lo + 1, l_hi - l_lo + 1
    steps = _steps(p)
    one = steps[steps["tap"] - steps["prev_tap"] == 1]
    glob = one.groupby("tap")[["dx_um", "dy_um", "dz_um"]].median()
    # cumulative drift C[layer, tap] per axis: C[:, t] = sum of drifts of taps t_lo+1 .. t
    C = np.zeros((3, nl, nt))
    for k, ax in enumerate(_AX):
        inc = np.zeros((nl, nt))
        gi = glob["d" + ax + "_um"]
        inc[:, gi.index.to_numpy() - t_lo] = gi.to_numpy()[None, :]
        d = drift[(drift["layer"] >= l_lo) & (drift["layer"] <= l_hi)]
        inc[d["layer"].to_numpy() - l_lo, d["tap"].to_numpy() - t_lo] = d[f"drift_{ax}_um"].to_numpy()
        C[k] = np.cumsum(inc, axis=1)
    lay = np.clip(layer_index(steps["z_prev_um"], z0, layer_um), l_lo, l_hi) - l_lo
    ti, tp_ = steps["tap"].to_numpy() - t_lo, steps["prev_tap"].to_numpy() - t_lo
    corr = np.stack([steps[f"d{c}"].to_numpy() - (C[k, lay, ti] - C[k, lay, tp_]) for k, c in enumerate(_COLS)], 1)
    # rebuild each trajectory: first position + cumulative corrected steps
    out = p.copy()
    xyz = p[_COLS].to_numpy(float).copy()
    first = np.ones(len(p), bool)
    first[1:] = p["particle"].to_numpy()[1:] != p["particle"].to_numpy()[:-1]
    inc = np.zeros_like(xyz)
    inc[~first] = corr
    seg = np.cumsum(first) - 1
    cs = np.cumsum(inc, axis=0)
    start_cs = cs[first][seg]
    xyz_corr = xyz[first][seg] + (cs - start_cs)
    out[_COLS] = xyz_corr
    return out.sort_values(["tap", "particle"], kind="stable").reset_index(drop=True)


def msd(positions: pd.DataFrame, *, diameter_um: float, origin: str = "start", max_lag: int | None = None,
        drift: str = "raw", layer_D: float = LAYER_D, z0_um: float | None = None) -> pd.DataFrame:
    """Mean squared displacement per axis and total, over beads.

    Parameters
    ----------
    positions : pandas.DataFrame
        ``tap, particle, x_um, y_um, z_um`` (µm).
    diameter_um : float
        Bead diameter D, µm (for the ``msd_D2`` column).
    origin : {"start", "all"}
        ``"start"``: from the first image only (the paper); ``"all"``: every time origin
        (``trackpy.emsd``).
    max_lag : int, optional
        Largest lag, taps (default: the whole sequence from the start; at most 100 over all origins,
        as ``trackpy.emsd``).
    drift : {"raw", "layer"}
        Raw positions, or with the per-layer drift removed (:func:`remove_layer_drift`).
    layer_D, z0_um
        Layers of the drift removal.

    Returns
    -------
    pandas.DataFrame
        ``lag`` (taps), ``msd_x_um2, msd_y_um2, msd_z_um2, msd_um2`` (µm²), ``msd_D2`` (D²),
        ``n`` (displacements averaged) and ``drift``; one row per lag with at least one
        displacement, lag 0 excluded.
    """
    if origin not in ("start", "all"):
        raise ParameterError(f"origin={origin!r}: use 'start' or 'all'")
    if drift not in ("raw", "layer"):
        raise ParameterError(f"drift={drift!r}: use 'raw' or 'layer'")
    p = positions
    if drift == "layer":
        p = remove_layer_drift(positions, diameter_um=diameter_um, layer_D=layer_D, z0_um=z0_um)
    cols = ["lag", "msd_x_um2", "msd_y_um2", "msd_z_um2", "msd_um2", "msd_D2", "n", "drift"]
    taps = np.unique(p["tap"].to_numpy(np.int64))
    if len(taps) < 2:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in cols})
    t0 = int(taps[0])
    span = int(taps[-1]) - t0
    if max_lag is None:
        max_lag = span if origin == "start" else min(span, 100)
    max_lag = min(int(max_lag), span)
    parts, pidx = np.unique(p["particle"].to_numpy(), return_inverse=True)
    tt = p["tap"].to_numpy(np.int64) - t0
    xyz = p[_COLS].to_numpy(float)
    rows = []
    if origin == "start":
        # one pass over the rows: memory of one (N, 3) reference, not of the whole (T, N, 3) history
        ref = np.full((len(parts), 3), np.nan)
        first = tt == 0
        ref[pidx[first]] = xyz[first]
        d = xyz - ref[pidx]
        ok = np.isfinite(d).all(axis=1) & (tt >= 1) & (tt <= max_lag)
        lag = tt[ok]
        sq = d[ok] ** 2
        n = np.bincount(lag, minlength=max_lag + 1)
        sums = np.stack([np.bincount(lag, weights=sq[:, k], minlength=max_lag + 1) for k in range(3)], 1)
        for L in np.flatnonzero(n):
            m = sums[L] / n[L]
            rows.append((int(L), m[0], m[1], m[2], m.sum(), m.sum() / diameter_um ** 2, int(n[L]), drift))
        return pd.DataFrame(rows, columns=cols)
    A = np.full((span + 1, len(parts), 3), np.nan)     # every origin: the dense history (max_lag <= 100 by default)
    A[tt, pidx] = xyz
    for lag in range(1, max_lag + 1):
        d = (A[lag:] - A[:-lag]).reshape(-1, 3)
        ok = np.isfinite(d).all(axis=1)
        n = int(ok.sum())
        if n == 0:
            continue
        m = (d[ok] ** 2).mean(axis=0)
        rows.append((lag, m[0], m[1], m[2], m.sum(), m.sum() / diameter_um ** 2, n, drift))
    return pd.DataFrame(rows, columns=cols)


def fit_exponent(table: pd.DataFrame, ranges, *, column: str = "msd_um2") -> pd.DataFrame:
    """Power law MSD = A lag^alpha fitted over chosen ranges of lags (least squares in log-log).

    Parameters
    ----------
    table : pandas.DataFrame
        Output of :func:`msd` (one ``drift`` kind).
    ranges : iterable of (int, int)
        Lag ranges [lo, hi], taps, both ends included.
    column : str
        Which MSD column to fit.

    Returns
    -------
    pandas.DataFrame
        ``lag_lo, lag_hi, n_lags, alpha, alpha_err`` (standard error of the slope),
        ``prefactor_um2`` and ``note`` (why a range was not fitted: fewer than 3 lags in the data).
    """
    rows = []
    lag = table["lag"].to_numpy(float)
    y = table[column].to_numpy(float)
    for lo, hi in ranges:
        sel = (lag >= lo) & (lag <= hi) & (y > 0)
        k = int(sel.sum())
        if k < 3:
            rows.append((lo, hi, k, np.nan, np.nan, np.nan,
                         f"fewer than 3 lags in [{lo}, {hi}] (the data reach lag {int(lag.max()) if len(lag) else 0})"))
            continue
        X, Y = np.log(lag[sel]), np.log(y[sel])
        (a, b), cov = np.polyfit(X, Y, 1, cov=True) if k > 3 else (np.polyfit(X, Y, 1), np.full((2, 2), np.nan))
        rows.append((lo, hi, k, float(a), float(np.sqrt(cov[0, 0])), float(np.exp(b)), ""))
    return pd.DataFrame(rows, columns=["lag_lo", "lag_hi", "n_lags", "alpha", "alpha_err", "prefactor_um2", "note"])
