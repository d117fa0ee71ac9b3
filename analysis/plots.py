"""Figures of the analysis (matplotlib, Agg backend, PNG written atomically); lengths in D."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["plot_msd", "plot_vanhove", "plot_jumps", "plot_voronoi", "save"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path) -> Path:
    """Save a figure as PNG, atomically, and close it.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
    path : path-like
        The PNG to write (built under a temporary name, renamed when complete).

    Returns
    -------
    pathlib.Path
    """
    from tapjump.files import atomic_path

    plt = _plt()
    path = Path(path)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def _empty(ax, text):
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=9, wrap=True)
    ax.set_xticks([])
    ax.set_yticks([])


def plot_msd(table: pd.DataFrame, fits: pd.DataFrame, path, *, title="") -> Path:
    """MSD per axis and total (D²) against lag (taps), log-log, raw and drift-removed, with fitted exponents.

    Parameters
    ----------
    table : pandas.DataFrame
        :func:`tapjump.analysis.msd.msd` outputs of both ``drift`` kinds, concatenated.
    fits : pandas.DataFrame
        :func:`tapjump.analysis.msd.fit_exponent` outputs with a ``drift`` column.
    path : path-like
        PNG to write.
    title : str
        Figure title.

    Returns
    -------
    pathlib.Path
    """
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), sharey=True)
    for ax, kind in zip(axes, ("raw", "layer")):
        t = table[table["drift"] == kind]
        if t.empty:
            _empty(ax, "MSD needs at least two taps")
            continue
        D2 = t["msd_um2"] / t["msd_D2"]
        for col, lab, st in (("msd_um2", "total", "k-"), ("msd_x_um2", "x", "C0--"), ("msd_y_um2", "y", "C1--"),
                             ("msd_z_um2", "z", "C2--")):
            ax.loglog(t["lag"], t[col] / D2, st, lw=1.5 if col == "msd_um2" else 1, label=lab)
        f = fits[(fits["drift"] == kind) & fits["alpha"].notna()]
        for r in f.itertuples():
            x = np.array([r.lag_lo, r.lag_hi], float)
            x = np.clip(x, t["lag"].min(), t["lag"].max())
            ax.loglog(x, r.prefactor_um2 * x ** r.alpha / D2.iloc[0], ":", color="tab:red", lw=2)
            ax.text(np.sqrt(x[0] * x[1]), r.prefactor_um2 * np.sqrt(x[0] * x[1]) ** r.alpha / D2.iloc[0] * 1.4,
                    f"α={r.alpha:.2f}", color="tab:red", fontsize=8)
        ax.set_xlabel("t (taps)")
        from matplotlib.ticker import ScalarFormatter
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.set_title("raw" if kind == "raw" else "per-layer drift removed", fontsize=9)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("<Δr²(t)> (D²)")
    fig.suptitle(title or "mean squared displacement", fontsize=10)
    return save(fig, path)


def plot_vanhove(hist: pd.DataFrame, fits: pd.DataFrame, path, *, diameter_um: float, drift: str = "layer",
                 title="") -> Path:
    """Histograms of dx, dy, dz (D) per window with their Gaussian fits (paper fig. 2), log density.

    Parameters
    ----------
    hist, fits : pandas.DataFrame
        :func:`tapjump.analysis.vanhove.van_hove` outputs with a ``drift`` column.
    path : path-like
        PNG to write.
    diameter_um : float
        Bead diameter D, µm.
    drift : {"raw", "layer"}
        Which displacements to draw.
    title : str
        Figure title.

    Returns
    -------
    pathlib.Path
    """
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
    h, f = hist[hist["drift"] == drift], fits[fits["drift"] == drift]
    for ax, comp in zip(axes, "xyz"):
        hc = h[h["component"] == comp]
        if hc.empty:
            _empty(ax, "van Hove needs at least two taps")
            continue
        for k, (w, g) in enumerate(hc.groupby("window", sort=False)):
            x = g["centre_um"] / diameter_um
            dens = g["density"] * diameter_um
            ok = dens > 0
            a2 = f[(f["window"] == w) & (f["component"] == comp)].iloc[0]
            ax.semilogy(x[ok], dens[ok], "o", ms=3, color=f"C{k}",
                        label=f"{w} taps {a2.tap_lo}-{a2.tap_hi}: α₂={a2.alpha2:.2f}±{a2.alpha2_err:.2f}")
            ax.semilogy(x, g["gauss"] * diameter_um, "-", color=f"C{k}", lw=1)
        pos_d = hc["density"][hc["density"] > 0] * diameter_um
        if len(pos_d):
            ax.set_ylim(pos_d.min() / 3, pos_d.max() * 3)
        ax.set_xlabel(f"d{comp} (D)")
        ax.set_ylabel("probability density (1/D)")
        ax.legend(fontsize=7)
    fig.suptitle(title or f"displacements per tap ({'per-layer drift removed' if drift == 'layer' else 'raw'})",
                 fontsize=10)
    return save(fig, path)


def plot_jumps(per_tap: pd.DataFrame, lengths: pd.DataFrame, dirs: pd.DataFrame, gamma_table, gamma_note, path, *,
               summary: dict, title="") -> Path:
    """Jumps per tap and cumulative, length and direction histograms, rate against Gamma.

    Parameters
    ----------
    per_tap, lengths, dirs : pandas.DataFrame
        :func:`tapjump.analysis.jumpstats.per_tap` and :func:`~tapjump.analysis.jumpstats.length_direction`.
    gamma_table : pandas.DataFrame or None
        :func:`tapjump.analysis.jumpstats.rate_vs_gamma` table (None: no Gamma known).
    gamma_note : dict or None
        Its note (taps excluded under lift-off).
    path : path-like
        PNG to write.
    summary : dict
        :func:`tapjump.analysis.jumpstats.summary`.
    title : str
        Figure title.

    Returns
    -------
    pathlib.Path
    """
    plt = _plt()
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6))
    ax = axes[0]
    if per_tap.empty:
        _empty(ax, "jumps need at least two taps")
    else:
        ax.bar(per_tap["tap"], per_tap["n_jumps"], width=1.0, color="C0", label="per tap")
        ax2 = ax.twinx()
        ax2.plot(per_tap["tap"], per_tap["cumulative"], "k-", lw=1.2, label="cumulative")
        ax2.set_ylabel("cumulative", fontsize=8)
        ax.set_xlabel("tap")
        ax.set_ylabel("jumps per tap")
        fe = summary.get("fraction_early")
        ax.set_title(f"{summary['n_jumps']} jumps; in the first {summary['early_taps']} taps: "
                     + ("n/a" if fe is None or fe != fe else f"{100 * fe:.0f}%"), fontsize=8)
    ax = axes[1]
    ax.bar(0.5 * (lengths["lo_D"] + lengths["hi_D"]), lengths["count"], width=lengths["hi_D"] - lengths["lo_D"],
           color="C1")
    ax.set_xlabel("jump length (D)")
    ax.set_ylabel("jumps")
    ax = axes[2]
    ax.bar(0.5 * (dirs["lo_cos"] + dirs["hi_cos"]), dirs["count"], width=dirs["hi_cos"] - dirs["lo_cos"], color="C2")
    ax.set_xlabel("cos(angle to vertical) = dz/d  (-1: down)")
    ax.set_ylabel("jumps")
    ax = axes[3]
    if gamma_table is None:
        _empty(ax, "no tap intensity: give --taplog ACCEL.csv\n(or Gamma in sequence.json)")
    elif len(gamma_table) == 0:
        _empty(ax, f"no tap above lift-off (Γ > {gamma_note['lift_off_gamma']:g})")
    else:
        ax.errorbar(gamma_table["gamma_mean"], gamma_table["rate"], yerr=gamma_table["rate_err"], fmt="o-", ms=4)
        ax.set_xlabel("Γ")
        ax.set_ylabel("jumps per bead per tap")
        ax.set_title(f"{gamma_note['n_excluded']} taps under lift-off excluded", fontsize=8)
    fig.suptitle(title or "jump statistics", fontsize=10)
    return save(fig, path)


def plot_voronoi(per_tap: pd.DataFrame, per_layer: pd.DataFrame, cage: pd.DataFrame, path, *, diameter_um: float,
                 z0_um: float, layer_D: float, title="") -> Path:
    """Voronoi packing fraction against tap and against height, and the cage-break rate per tap.

    Parameters
    ----------
    per_tap, per_layer : pandas.DataFrame
        :func:`tapjump.analysis.voronoi.phi_summary` by tap and by layer.
    cage : pandas.DataFrame
        Per-tap table of :func:`tapjump.analysis.voronoi.neighbour_changes`.
    path : path-like
        PNG to write.
    diameter_um : float
        Bead diameter D, µm.
    z0_um : float
        Bottom of layer 0, µm.
    layer_D : float
        Layer thickness, D.
    title : str
        Figure title.

    Returns
    -------
    pathlib.Path
    """
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    ax = axes[0]
    if per_tap.empty:
        _empty(ax, "no interior Voronoi cell (too few beads or too thin a volume)")
    else:
        ax.errorbar(per_tap["tap"], per_tap["phi_mean"], yerr=per_tap["phi_err"], fmt=".", ms=3, label="mean local Φ")
        ax.plot(per_tap["tap"], per_tap["phi"], "k-", lw=1, label="Σ V_bead / Σ V_cell")
        ax.set_xlabel("tap")
        ax.set_ylabel("Φ (interior cells)")
        ax.legend(fontsize=7)
    ax = axes[1]
    if per_layer.empty:
        _empty(ax, "no interior Voronoi cell")
    else:
        zc = (per_layer["layer"] + 0.5) * layer_D
        ax.errorbar(per_layer["phi_mean"], zc, xerr=per_layer["phi_err"], fmt="o-", ms=3)
        ax.set_xlabel("Φ")
        ax.set_ylabel("height above the lowest layer (D)")
    ax = axes[2]
    if cage.empty:
        _empty(ax, "cage breaks need two consecutive taps")
    else:
        ax.errorbar(cage["tap"], cage["rate"], yerr=cage["rate_err"], fmt=".-", ms=3)
        ax.set_xlabel("tap")
        ax.set_ylabel("cage breaks per bead per tap")
    fig.suptitle(title or "Voronoi packing fraction and neighbour changes", fontsize=10)
    return save(fig, path)
