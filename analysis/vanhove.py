"""Displacement distributions per tap (van Hove), Gaussian fits and the non-Gaussian parameter.

A displacement "at tap t" compares images t-1 and t of the same bead (docs/contracts.md).  The
non-Gaussian parameter of one Cartesian component is alpha_2 = <dx⁴> / (3 <dx²>²) - 1 on the
centred displacements (0 for a Gaussian), and of the 3D vector alpha_2 = 3 <dr⁴> / (5 <dr²>²) - 1.
Its sampling error is the standard deviation over bootstrap resamples of whole beads (a bead's
displacements in one window are not independent).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from tapjump.conventions import DIAMETER_UM, LAYER_D
from tapjump.errors import ParameterError

from .msd import _steps, remove_layer_drift

__all__ = ["displacements", "windows", "alpha2", "van_hove"]


def displacements(positions: pd.DataFrame, *, diameter_um: float, drift: str = "raw", layer_D: float = LAYER_D,
                  z0_um: float | None = None) -> pd.DataFrame:
    """Per-tap displacement of every bead seen in two consecutive images.

    Parameters
    ----------
    positions : pandas.DataFrame
        ``tap, particle, x_um, y_um, z_um`` (µm).
    diameter_um : float
        Bead diameter D, µm.
    drift : {"raw", "layer"}
        Raw, or with the per-layer drift removed first.
    layer_D, z0_um
        Layers of the drift removal (see :func:`tapjump.analysis.msd.remove_layer_drift`).

    Returns
    -------
    pandas.DataFrame
        ``tap, particle, x_um, y_um, z_um`` (position at ``tap``), ``dx_um, dy_um, dz_um, d_um, d_D``.
    """
    if drift not in ("raw", "layer"):
        raise ParameterError(f"drift={drift!r}: use 'raw' or 'layer'")
    p = positions if drift == "raw" else remove_layer_drift(positions, diameter_um=diameter_um, layer_D=layer_D,
                                                            z0_um=z0_um)
    s = _steps(p)
    s = s[s["tap"] - s["prev_tap"] == 1].reset_index(drop=True)
    # positions at `tap` come from the raw table (the drift-removed ones are for displacements only)
    at = positions.set_index(["tap", "particle"])[["x_um", "y_um", "z_um"]]
    xyz = at.reindex(pd.MultiIndex.from_arrays([s["tap"], s["particle"]])).to_numpy(float)
    out = pd.DataFrame({"tap": s["tap"], "particle": s["particle"], "x_um": xyz[:, 0], "y_um": xyz[:, 1],
                        "z_um": xyz[:, 2], "dx_um": s["dx_um"], "dy_um": s["dy_um"], "dz_um": s["dz_um"]})
    out["d_um"] = np.sqrt(out["dx_um"] ** 2 + out["dy_um"] ** 2 + out["dz_um"] ** 2)
    out["d_D"] = out["d_um"] / diameter_um
    return out


def windows(taps, window_taps: int | None = None) -> dict:
    """Early and late windows of displacement taps.

    Parameters
    ----------
    taps : array_like of int
        Taps that have displacements.
    window_taps : int, optional
        Taps per window (default a third of them, at least 1).

    Returns
    -------
    dict
        ``{"early": (first, last), "late": (first, last)}`` inclusive tap ranges (``late`` is absent
        when there are fewer than two taps: one window would be counted twice).
    """
    t = np.unique(np.asarray(taps, np.int64))
    if len(t) == 0:
        return {}
    if len(t) == 1:
        return {"early": (int(t[0]), int(t[0]))}
    w = max(1, len(t) // 3) if window_taps is None else int(window_taps)
    w = max(1, min(w, len(t) // 2))          # the two windows never share a tap
    return {"early": (int(t[0]), int(t[w - 1])), "late": (int(t[-w]), int(t[-1]))}


def _a2_1d(x):
    x = x - x.mean()
    m2 = np.mean(x ** 2)
    return np.mean(x ** 4) / (3.0 * m2 ** 2) - 1.0 if m2 > 0 else np.nan


def _a2_3d(d):
    d = d - d.mean(axis=0)
    r2 = (d ** 2).sum(axis=1)
    m2 = r2.mean()
    return 3.0 * np.mean(r2 ** 2) / (5.0 * m2 ** 2) - 1.0 if m2 > 0 else np.nan


def alpha2(disp: pd.DataFrame, *, component: str = "x", bootstrap: int = 200, seed: int = 0) -> tuple[float, float]:
    """Non-Gaussian parameter of the displacements and its bootstrap sampling error.

    Parameters
    ----------
    disp : pandas.DataFrame
        ``particle, dx_um, dy_um, dz_um`` (e.g. from :func:`displacements`).
    component : {"x", "y", "z", "r"}
        One Cartesian component, or ``"r"`` for the 3D vector.
    bootstrap : int
        Resamples of whole beads (0: no error estimate, NaN).
    seed : int
        Seed of the resampling.

    Returns
    -------
    (float, float)
        alpha_2 and its standard error (dimensionless); NaN with fewer than 2 displacements.
    """
    if component == "r":
        vals = disp[["dx_um", "dy_um", "dz_um"]].to_numpy(float)
        f = _a2_3d
    elif component in ("x", "y", "z"):
        vals = disp[f"d{component}_um"].to_numpy(float)
        f = _a2_1d
    else:
        raise ParameterError(f"component={component!r}: use x, y, z or r")
    if len(vals) < 2:
        return np.nan, np.nan
    a = float(f(vals))
    if bootstrap <= 0:
        return a, np.nan
    rng = np.random.default_rng(seed)
    codes, uniq = pd.factorize(disp["particle"])
    order = np.argsort(codes, kind="stable")
    starts = np.searchsorted(codes[order], np.arange(len(uniq) + 1))
    groups = [order[starts[i]:starts[i + 1]] for i in range(len(uniq))]
    reps = []
    for _ in range(bootstrap):
        pick = rng.integers(0, len(groups), len(groups))
        idx = np.concatenate([groups[i] for i in pick])
        reps.append(f(vals[idx]))
    reps = np.asarray(reps, float)
    reps = reps[np.isfinite(reps)]
    return a, float(reps.std(ddof=1)) if len(reps) > 1 else np.nan


def _gauss(x, amp, mu, sig):
    return amp * np.exp(-0.5 * ((x - mu) / sig) ** 2)


def van_hove(disp: pd.DataFrame, *, win: dict, bins: int = 41, bootstrap: int = 200,
             seed: int = 0, diameter_um: float = DIAMETER_UM) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Histograms of dx, dy, dz per window with Gaussian fits and alpha_2.

    Parameters
    ----------
    disp : pandas.DataFrame
        Output of :func:`displacements`.
    win : dict
        Windows from :func:`windows` (name -> inclusive tap range).
    bins : int
        Bins per histogram (per component and window, symmetric about the median, over 1.5 times
        the central 98% of the displacements; ``n_outside`` counts those beyond).
    bootstrap, seed
        Sampling error of alpha_2 (:func:`alpha2`).
    diameter_um : float
        Bead diameter D, µm (for the ``_D`` columns).

    Returns
    -------
    (pandas.DataFrame, pandas.DataFrame)
        ``hist``: ``window, component, lo_um, hi_um, centre_um, count, density`` (per µm) and
        ``gauss`` (the fitted Gaussian's density at the bin centre); ``fits``: ``window, tap_lo,
        tap_hi, component, n, n_beads, mean_um, std_um, fit_mu_um, fit_sigma_um, fit_sigma_D,
        alpha2, alpha2_err, n_outside`` (alpha_2 uses every displacement, the histogram only those in
        its range).
    """
    from scipy.optimize import curve_fit

    hist, fits = [], []
    for name, (lo, hi) in win.items():
        d = disp[(disp["tap"] >= lo) & (disp["tap"] <= hi)]
        for comp in ("x", "y", "z", "r"):
            a, aerr = alpha2(d, component=comp, bootstrap=bootstrap, seed=seed)
            row = dict(window=name, tap_lo=lo, tap_hi=hi, component=comp, n=len(d),
                       n_beads=int(d["particle"].nunique()), alpha2=a, alpha2_err=aerr, n_outside=0)
            if comp == "r":
                r = d["d_um"].to_numpy(float)
                row.update(mean_um=float(r.mean()) if len(r) else np.nan, std_um=float(r.std()) if len(r) else np.nan,
                           fit_mu_um=np.nan, fit_sigma_um=np.nan, fit_sigma_D=np.nan)
                fits.append(row)
                continue
            v = d[f"d{comp}_um"].to_numpy(float)
            m, s = (float(v.mean()), float(v.std())) if len(v) else (np.nan, np.nan)
            row.update(mean_um=m, std_um=s)
            mu = sig = np.nan
            if len(v) >= 5 and s > 0:
                # bins symmetric about the median over 1.5 times the central 98% of the data: the cage
                # scale with its tails (what deviates from a Gaussian); the rare jumps beyond are counted
                # in n_outside and have their own statistics.  The Gaussian is fitted to the histogram.
                mad = 1.4826 * np.median(np.abs(v - np.median(v)))
                width = mad if mad > 0 else s
                med = float(np.median(v))
                half = 1.5 * float(np.max(np.abs(np.percentile(v, [1, 99]) - med)))
                if not half > 0:
                    half = float(np.max(np.abs(v - med))) or 1e-9
                edges = np.linspace(med - half, med + half, bins + 1)
                cnt, _ = np.histogram(v, bins=edges)
                row["n_outside"] = int(len(v) - cnt.sum())
                c = 0.5 * (edges[1:] + edges[:-1])
                dens = cnt / (len(v) * np.diff(edges))
                a0 = 1 / (np.sqrt(2 * np.pi) * width)
                try:   # bounded: the width within the histogram's range, the centre inside it
                    (amp, mu, sig), _ = curve_fit(_gauss, c, dens, p0=(a0, med, min(width, half)),
                                                  bounds=([0, med - half, 1e-6 * half], [np.inf, med + half, 2 * half]),
                                                  maxfev=5000)
                except (RuntimeError, ValueError):
                    amp, mu, sig = a0, med, width
                for k in range(bins):
                    hist.append(dict(window=name, component=comp, lo_um=edges[k], hi_um=edges[k + 1], centre_um=c[k],
                                     count=int(cnt[k]), density=dens[k], gauss=_gauss(c[k], amp, mu, sig)))
            row.update(fit_mu_um=float(mu), fit_sigma_um=float(sig), fit_sigma_D=float(sig) / diameter_um)
            fits.append(row)
    hcols = ["window", "component", "lo_um", "hi_um", "centre_um", "count", "density", "gauss"]
    fcols = ["window", "tap_lo", "tap_hi", "component", "n", "n_beads", "mean_um", "std_um", "fit_mu_um",
             "fit_sigma_um", "fit_sigma_D", "alpha2", "alpha2_err", "n_outside"]
    return pd.DataFrame(hist, columns=hcols), pd.DataFrame(fits, columns=fcols)
