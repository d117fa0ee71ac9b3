"""Statistics, figures and the markdown report of ``tapjump paper``.

Everything a sentence of the report states is computed in
:func:`summarise` and saved in ``DIR/results.json``; the figures
(``DIR/figures/*.png``, matplotlib Agg) and ``DIR/report.md`` only format it.
Means over seeds are given with their standard errors
(:func:`tapjump.validation.paper.stats.mean_se`); mode differences with
:func:`tapjump.validation.paper.stats.difference_se`.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import time
from pathlib import Path

import numpy as np
import pandas as pd

from tapjump.conventions import DIAMETER_UM
from tapjump.files import atomic_path, atomic_write_text
from tapjump.validation.paper.analysis import analyse_run
from tapjump.validation.paper.config import MODES, PaperConfig, run_dir, run_status
from tapjump.validation.paper.segment import render_and_track, tracked_displacements
from tapjump.validation.paper.readings import (compaction_summary, definitions_summary, fig_definitions,
                                              fig_msd_readings, msd_summary)
from tapjump.validation.paper.stats import difference_se, mean_se, verdict
from tapjump.validation.paper.stats import loglog_slope as _loglog_slope

__all__ = ["build_report", "summarise", "gaussian_fit", "phi_table", "final_phi", "PHI_TABLE_TAPS"]

#: Taps of the Phi table (those <= T are used, and T itself).
PHI_TABLE_TAPS = (0, 1, 10, 100, 250, 1000, 2500, 5000)
LABEL = {"jumps": "with jumps", "inhibit": "jumps inhibited"}
COLOR = {"jumps": "tab:blue", "inhibit": "tab:red"}


# ---------------------------------------------------------------------------------------------- numbers
def final_phi(phi: np.ndarray, fraction: float) -> float:
    """Mean of Phi over the last ``fraction`` of the taps: taps T - round(fraction T) .. T (paper: 9900-10000)."""
    T = phi.size - 1
    k = max(1, int(round(fraction * T)))
    return float(np.mean(phi[T - k:]))


def phi_table(analyses: dict, taps) -> pd.DataFrame:
    """Phi at the given taps per mode: ``tap, mode, n_seeds, mean, se`` and one ``seed<k>`` column per seed."""
    rows = []
    for mode in MODES:
        runs = analyses.get(mode, [])
        for t in taps:
            vals = [float(a["phi"][t]) for a in runs]
            m, s = mean_se(vals)
            row = {"tap": int(t), "mode": mode, "n_seeds": len(vals), "mean": m, "se": s}
            for a, v in zip(runs, vals):
                row[f"seed{a['seed']}"] = v
            rows.append(row)
    return pd.DataFrame(rows)


def gaussian_fit(x: np.ndarray) -> dict:
    """Gaussian fit of the core of a displacement histogram, and its excess tails.

    The core width is taken robustly, w = IQR / 1.349 (the standard deviation
    of a Gaussian with that interquartile range; the sample standard
    deviation is inflated by the jumps themselves).  In bins of w / 8 within
    2 w of the median, a parabola is fitted to the log of the counts
    (weights sqrt(count), Poisson errors), i.e. a Gaussian
    A exp(-(x - mu)^2 / (2 sigma^2)) fitted to the core of the histogram on the
    log scale it is drawn on; the tails are measured against it:
    ``tail3`` = P(|x - mu| > 3 sigma), 0.0027 for a Gaussian (a Laplace
    distribution gives ~0.02).

    Parameters
    ----------
    x : ndarray
        Displacements (D).

    Returns
    -------
    dict
        ``n``; ``mu, sigma, amplitude, bin_width`` of the fit (D; counts per
        bin); ``std`` (sample, ddof = 1, D); ``kurtosis_excess`` (Fisher, 0 for
        a Gaussian); ``tail3, tail5`` = P(|x - mu| > 3 sigma, 5 sigma);
        ``tail3_gauss, tail5_gauss`` the Gaussian values; ``tail3_ratio`` =
        tail3 / tail3_gauss.  NaNs for fewer than 20 values.
    """
    from scipy.special import erfc
    from scipy.stats import kurtosis

    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    keys = ("mu", "sigma", "amplitude", "bin_width", "std", "kurtosis_excess", "tail3", "tail5",
            "tail3_gauss", "tail5_gauss", "tail3_ratio")
    if x.size < 20 or not np.std(x) > 0:
        return {"n": int(x.size), **{k: math.nan for k in keys}}
    std = float(np.std(x, ddof=1))
    q1, med, q3 = (float(v) for v in np.percentile(x, [25, 50, 75]))
    w = (q3 - q1) / 1.349 if q3 > q1 else std
    bw = w / 8.0
    edges = med + bw * (np.arange(-16, 18) - 0.5)
    h, _ = np.histogram(x, bins=edges)
    c = 0.5 * (edges[1:] + edges[:-1])
    ok = h > 0
    mu, s, a = med, w, float(h.max())
    if ok.sum() >= 5:
        p = np.polyfit(c[ok] - med, np.log(h[ok]), 2, w=np.sqrt(h[ok]))
        if p[0] < 0:
            s = math.sqrt(-1.0 / (2.0 * p[0]))
            mu = med - p[1] / (2.0 * p[0])
            a = float(np.exp(p[2] - p[1] ** 2 / (4.0 * p[0])))
    dev = np.abs(x - mu)
    t3 = float(np.mean(dev > 3 * s))
    t5 = float(np.mean(dev > 5 * s))
    g3 = float(erfc(3 / math.sqrt(2)))
    g5 = float(erfc(5 / math.sqrt(2)))
    return {"n": int(x.size), "mu": float(mu), "sigma": float(s), "amplitude": a, "bin_width": bw,
            "std": std, "kurtosis_excess": float(kurtosis(x, fisher=True)),
            "tail3": t3, "tail5": t5, "tail3_gauss": g3, "tail5_gauss": g5, "tail3_ratio": t3 / g3}


def summarise(cfg: PaperConfig, analyses: dict) -> dict:
    """Every number of the report from the per-run analyses ({mode: [analyse_run output, ...]})."""
    T = int(cfg.taps)
    E = min(int(cfg.early_taps), T)
    res: dict = {"T": T, "early_taps": E, "modes": {}}
    late_lo = max(1, T // 10)
    for mode in MODES:
        runs = analyses.get(mode, [])
        r: dict = {"seeds": [int(a["seed"]) for a in runs], "n": len(runs)}
        if not runs:
            res["modes"][mode] = r
            continue
        P = np.array([a["phi"] for a in runs])
        fin = [final_phi(p, cfg.final_fraction) for p in P]
        r["phi0"] = mean_se(P[:, 0])
        r["phi_final_per_seed"] = fin
        r["phi_final"] = mean_se(fin)
        r["phi_max"] = float(P.max())
        pm = P.mean(axis=0)
        r["phi_min"] = (float(pm.min()), int(np.argmin(pm)))
        r["phi_rise"] = mean_se([f - p[0] for f, p in zip(fin, P)])
        k10 = max(1, T // 10)
        rise10 = [(np.mean(p[max(1, k10 - k10 // 10):k10 + k10 // 10 + 1]) - p[0]) / (f - p[0])
                  if f != p[0] else math.nan for f, p in zip(fin, P)]
        r["rise_fraction_at_T10"] = mean_se(rise10)
        J = np.array([a["jumps_025"] for a in runs])
        tot = J[:, 1:].sum(axis=1)
        r["jumps_total"] = mean_se(tot)
        r["jumps_total_per_seed"] = [int(v) for v in tot]
        r["jumps_early"] = mean_se(J[:, 1:E + 1].sum(axis=1))
        r["jumps_early_fraction"] = mean_se([J[i, 1:E + 1].sum() / t if t > 0 else math.nan
                                             for i, t in enumerate(tot)])
        if all("jump_regions" in a for a in runs):
            reg = {}
            for name in ("bulk", "surface", "top layer", "floor", "near floor"):
                tot_r = [sum(b[name] for b in a["jump_regions"].values()) for a in runs]
                early_r = [a["jump_regions"].get(f"1-{E}", {}).get(name, 0) for a in runs]
                reg[name] = {"total": mean_se(tot_r),
                             "early_fraction": mean_se([e / t if t > 0 else math.nan for e, t in zip(early_r, tot_r)])}
            r["jump_regions"] = reg
            r["falls"] = mean_se([a["falls"] for a in runs])
            r["falls_fraction"] = mean_se([a["falls"] / t if t > 0 else math.nan for a, t in zip(runs, tot)])
            r["mostly_down_fraction"] = mean_se([a["mostly_down"] / t if t > 0 else math.nan
                                                 for a, t in zip(runs, tot)])
        nl = np.array([a["n_large"] for a in runs], float)
        nd = np.array([a["n_large_down"] for a in runs], float)
        r["large_total"] = int(nl.sum())
        r["large_down_fraction"] = float(nd.sum() / nl.sum()) if nl.sum() > 0 else math.nan
        M = np.array([a["mean_disp_D"] for a in runs])
        k100 = min(100, T)
        r["disp_first100"] = mean_se(M[:, 1:k100 + 1].mean(axis=1))
        r["disp_first10pct"] = mean_se(M[:, 1:k10 + 1].mean(axis=1))
        r["disp_last10pct"] = mean_se(M[:, T - k10 + 1:].mean(axis=1))
        r["disp_drop"] = difference_se(M[:, 1:k10 + 1].mean(axis=1), M[:, T - k10 + 1:].mean(axis=1))
        MS = np.array([a["msd"] for a in runs])
        t = np.arange(T + 1)
        sl = t >= late_lo
        r["msd_exponent_late"] = mean_se([_loglog_slope(t[sl], m[sl]) for m in MS])
        res["modes"][mode] = r
    both = all(res["modes"][m].get("n", 0) for m in MODES)
    if both:
        a, b = (res["modes"][m] for m in MODES)
        d, s = difference_se(a["phi_final_per_seed"], b["phi_final_per_seed"])
        res["final_phi_diff"] = {"diff": d, "se": s, "verdict": verdict(d, s, +1)}
        d, s = difference_se(a["jumps_total_per_seed"], b["jumps_total_per_seed"])
        res["jumps_diff"] = {"diff": d, "se": s, "verdict": verdict(d, s, +1)}
    return res


# ---------------------------------------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png", bbox_inches="tight")
    _plt().close(fig)


def fig_phi(cfg, analyses, path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for mode in MODES:
        runs = analyses.get(mode, [])
        if not runs:
            continue
        P = np.array([a["phi"] for a in runs])
        m = P.mean(axis=0)
        se = P.std(axis=0, ddof=1) / math.sqrt(len(P)) if len(P) > 1 else np.zeros_like(m)
        t = np.arange(P.shape[1])
        for ax in axes:
            ax.plot(t, m, color=COLOR[mode], lw=1, label=f"{LABEL[mode]} ({len(P)} seeds)")
            ax.fill_between(t, m - se, m + se, color=COLOR[mode], alpha=0.3, lw=0)
    axes[0].set_xlabel("tap t")
    axes[1].set_xscale("log")
    axes[1].set_xlim(1, cfg.taps)
    axes[1].set_xlabel("tap t (log)")
    for ax in axes:
        ax.set_ylabel("bulk packing fraction Phi")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Phi(t), mean +- s.e. over seeds (paper fig. 4; eps = {cfg.eps}, N = {cfg.n})", fontsize=10)
    _save(fig, path)


def _hist_panel(ax, x, fit, title):
    if fit["n"] < 20:
        ax.text(0.5, 0.5, "too few displacements", ha="center", transform=ax.transAxes)
        ax.set_title(title, fontsize=9)
        return
    s = fit["sigma"]
    q1, q3 = np.percentile(x, [25, 75])
    w = max((q3 - q1) / 1.349, s)
    lim = min(float(np.max(np.abs(x - fit["mu"]))) * 1.02, 20 * w)
    bw = max(fit["bin_width"], 2 * lim / 200)
    edges = fit["mu"] + np.arange(-lim, lim + bw, bw) - 0.5 * bw
    h, _ = np.histogram(x, bins=edges)
    c = 0.5 * (edges[1:] + edges[:-1])
    ok = h > 0
    dens = h / (x.size * bw)
    outside = int(np.sum((x < edges[0]) | (x > edges[-1])))
    ax.semilogy(c[ok], dens[ok], ".", ms=3, color="k",
                label=f"{x.size} displacements ({outside} beyond the axes)")
    xs = np.linspace(edges[0], edges[-1], 800)
    with np.errstate(under="ignore"):
        gd = fit["amplitude"] / (x.size * fit["bin_width"]) * np.exp(-0.5 * ((xs - fit["mu"]) / s) ** 2)
    lo = 0.5 * dens[ok].min()
    ax.semilogy(xs[gd > lo], gd[gd > lo], "r-", lw=1, label=f"Gaussian fit of the core, sigma = {s:.2g} D")
    ax.set_ylim(lo, 3 * max(dens.max(), gd.max()))
    ax.set_xlabel("per-tap displacement dx (D)")
    ax.set_ylabel("probability density (1/D)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)


def fig_hist(sim_dx, sim_fit, trk_dx, trk_fit, path: Path, sim_label: str, trk_label: str) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    _hist_panel(axes[0], sim_dx, sim_fit, sim_label)
    if trk_dx is None:
        axes[1].text(0.5, 0.5, "no imaged segment", ha="center", transform=axes[1].transAxes)
    else:
        _hist_panel(axes[1], trk_dx, trk_fit, trk_label)
    fig.suptitle("Histogram of per-tap x displacements and Gaussian fits (paper fig. 2)", fontsize=10)
    _save(fig, path)


def fig_trajectory(a, path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    tr = a["traj"] - a["traj"][0]
    b = a["bead"]
    t = np.arange(tr.shape[0])
    axes[0].plot(tr[:, 0], tr[:, 2], "-", color="0.6", lw=0.8)
    axes[0].scatter(tr[:, 0], tr[:, 2], c=t, s=8, cmap="viridis", zorder=3)
    j = b["tap"]
    axes[0].annotate(f"jump at tap {j}: {b['d_D']:.2f} D", xy=(tr[j, 0], tr[j, 2]), fontsize=8,
                     xytext=(10, 10), textcoords="offset points", arrowprops={"arrowstyle": "->"})
    axes[0].set_xlabel("x - x(0) (D)")
    axes[0].set_ylabel("z - z(0) (D)")
    axes[0].set_aspect("equal", adjustable="datalim")
    for k, name in enumerate("xyz"):
        axes[1].plot(t, tr[:, k], lw=1, label=name)
    axes[1].axvline(j, color="k", ls=":", lw=0.8)
    axes[1].set_xlabel("tap t")
    axes[1].set_ylabel("displacement since tap 0 (D)")
    axes[1].legend(fontsize=8)
    fig.suptitle(f"Trajectory of sphere {b['sphere']} ({a['run']}), taps 0-{tr.shape[0] - 1} (paper fig. 3)",
                 fontsize=10)
    _save(fig, path)


def fig_jumps(cfg, analyses, path: Path) -> None:
    plt = _plt()
    T = int(cfg.taps)
    edges = np.unique(np.round(np.logspace(0, math.log10(T + 1), 25)).astype(int))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for mode in MODES:
        runs = analyses.get(mode, [])
        if not runs:
            continue
        J = np.array([a["jumps_025"] for a in runs])
        rates = np.array([[J[i, lo:hi].mean() for lo, hi in zip(edges[:-1], edges[1:])] for i in range(len(J))])
        m = rates.mean(axis=0)
        se = rates.std(axis=0, ddof=1) / math.sqrt(len(J)) if len(J) > 1 else np.zeros_like(m)
        c = np.sqrt(edges[:-1] * np.maximum(edges[1:] - 1, edges[:-1]))
        ok = m > 0
        axes[0].errorbar(c[ok], m[ok], yerr=se[ok], fmt="o-", ms=3, color=COLOR[mode], lw=1, label=LABEL[mode])
        cum = np.cumsum(J[:, 1:], axis=1)
        tot = np.maximum(cum[:, -1:], 1)
        axes[1].plot(np.arange(1, T + 1), (cum / tot).mean(axis=0), color=COLOR[mode], lw=1,
                     label=f"{LABEL[mode]}: {J[:, 1:].sum(axis=1).mean():.0f} jumps/run")
    axes[0].set_xscale("log")
    axes[0].set_yscale("log")
    axes[0].set_xlabel("tap t")
    axes[0].set_ylabel("jumps (>= 0.25 D, dz < 0) per tap")
    axes[0].legend(fontsize=8)
    axes[1].axvline(min(cfg.early_taps, T), color="k", ls=":", lw=0.8)
    axes[1].set_xscale("log")
    axes[1].set_xlabel("tap t")
    axes[1].set_ylabel("cumulative fraction of the run's jumps")
    axes[1].legend(fontsize=8)
    fig.suptitle(f"Jumps over time (mean over seeds; paper: ~100 in 10^4 taps, most in the first "
                 f"{cfg.early_taps})", fontsize=10)
    _save(fig, path)


def fig_msd(cfg, analyses, path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    T = int(cfg.taps)
    t = np.arange(T + 1)
    early = t <= min(100, T)
    for mode in MODES:
        runs = analyses.get(mode, [])
        if not runs:
            continue
        ms = np.mean([a["msd"] for a in runs], axis=0)
        rw = np.mean([a["msd_rw"] for a in runs], axis=0)
        axes[0].loglog(t[1:], ms[1:], color=COLOR[mode], lw=1.2, label=f"simulation, {LABEL[mode]}")
        axes[0].loglog(t[1:], rw[1:], color=COLOR[mode], lw=1, ls="--", label=f"random walk, {LABEL[mode]}")
        axes[1].plot(t[early], ms[early], color=COLOR[mode], lw=1.2)
        axes[1].plot(t[early], rw[early], color=COLOR[mode], lw=1, ls="--")
    axes[0].set_xlabel("tap t")
    axes[0].set_ylabel("<|r(t) - r(0)|^2> (D^2)")
    axes[0].legend(fontsize=7)
    axes[1].set_xlabel("tap t")
    axes[1].set_ylabel("<|r(t) - r(0)|^2> (D^2)")
    axes[1].set_title("first 100 taps (the paper's inset)", fontsize=9)
    fig.suptitle("MSD with and without jumps, and the random-walk model fitted to each (paper fig. 5)",
                 fontsize=10)
    _save(fig, path)


# ---------------------------------------------------------------------------------------------- report
def _f(v, nd=4, se=None):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    s = f"{v:.{nd}f}"
    if se is not None:
        s += f" +- {se:.{nd}f}" if math.isfinite(se) else " (s.e. n/a: 1 seed)"
    return s


def _ms(pair, nd=4):
    return _f(pair[0], nd, pair[1])


def _g(v, nd=3):
    if v is None or not math.isfinite(v):
        return "n/a"
    return f"{v:.{nd}g}"


def _paper_rows(cfg, res, hist, seg) -> list[tuple[str, str, str, str]]:
    """(statement, paper, measured, verdict) rows of the comparison table."""
    J = res["modes"].get("jumps", {})
    I = res["modes"].get("inhibit", {})
    rows = []
    T, E = res["T"], res["early_taps"]
    if J.get("n"):
        rf = J["rise_fraction_at_T10"]
        rows.append(("Phi increases quickly at the beginning, then slowly approaches an asymptote",
                     "fig. 4",
                     f"Phi_0 {_ms(J['phi0'])} -> final {_ms(J['phi_final'])}; Phi first falls to "
                     f"{_f(J['phi_min'][0])} (tap {J['phi_min'][1]} of the mean curve); fraction of the rise reached "
                     f"by tap {T // 10} (T/10): {_ms(rf, 2)}",
                     "agrees" if math.isfinite(rf[0]) and rf[0] > 0.5 and J["phi_rise"][0] > 0 else
                     "disagrees (rise not front-loaded)" if math.isfinite(rf[0]) else "cannot tell"))
        rows.append(("Bulk Phi stays below random close packing (never above 0.645)", "-",
                     f"largest bulk Phi in any run and tap: {_f(max(J['phi_max'], I.get('phi_max', 0)))}",
                     "agrees" if max(J["phi_max"], I.get("phi_max", 0)) <= 0.645 else "disagrees"))
        d1 = J["disp_first100"]
        rows.append(("Mean per-tap (cage) displacement ~0.0038 D", "0.0038 D",
                     f"{_ms(d1, 4)} D (mean over taps 1-{min(100, T)}, all beads)",
                     "agrees (same order)" if math.isfinite(d1[0]) and 0.0038 / 3 <= d1[0] <= 0.0038 * 3 else
                     "differs by more than 3x"))
        dd = J["disp_drop"]
        rows.append(("The cage displacement decreases as Phi grows", "text",
                     f"first 10% of taps {_ms(J['disp_first10pct'], 4)} D, last 10% {_ms(J['disp_last10pct'], 4)} D; "
                     f"drop {_f(dd[0], 4, dd[1])} D", verdict(dd[0], dd[1], +1)))
        if hist.get("bead"):
            b = hist["bead"]
            rows.append(("Example jump: 0.48 D at tap 46 against a mean displacement of 0.0038 D", "fig. 3",
                         f"sphere {b['sphere']} of {hist['traj_run']}: {b['d_D']:.2f} D at tap {b['tap']} "
                         f"(dz {b['dz_D']:+.2f} D); its mean displacement on the other taps "
                         f"{_g(hist['bead_other_disp'], 2)} D", "agrees (same kind of event)"))
        jt = J["jumps_total"]
        pj = next((d for d in res.get("definitions", []) if d["paper"]), None)
        if pj is not None and math.isfinite(pj["jumps_count"]):
            pc = (pj["jumps_count"], pj["jumps_count_se"])
            rows.append(("About 100 jumps in 10^4 taps for N = 4096 (a jump as the paper describes it)", "~100",
                         f"{_ms(pc, 0)} per run ({T} taps, N = {cfg.n}; {pj['size']}, {pj['direction']}, start in "
                         f"the {pj['region']}); per seed {pj['jumps_per_seed']}; the simulator's raw count "
                         f"(>= 0.25 D, dz < 0, anywhere) {_ms(jt, 0)}",
                         "agrees (30-300)" if 30 <= pc[0] <= 300 else
                         f"disagrees: {pc[0] / 100:.2g}x the paper's count"))
            ps = (pj["jumps_early_share"], pj["jumps_early_share_se"])
            rows.append(("The great majority of jumps happen in the first 250 taps", "text",
                         f"{_ms(ps, 2)} of the paper-definition jumps in taps 1-{E} (raw count: "
                         f"{_ms(J['jumps_early_fraction'], 2)})",
                         "agrees" if math.isfinite(ps[0]) and ps[0] > 0.5 else "disagrees" if math.isfinite(ps[0])
                         else "cannot tell"))
        ldf = J["large_down_fraction"]
        rows.append(("Jumps always go in the direction of gravity", "text",
                     f"{_f(ldf, 3)} of the {J['large_total']} per-tap displacements > 0.25 D have dz < 0",
                     "agrees" if math.isfinite(ldf) and ldf >= 0.9 else "disagrees" if math.isfinite(ldf)
                     else "cannot tell"))
        if "mostly_down_fraction" in J:
            md, ff = J["mostly_down_fraction"], J["falls_fraction"]
            rows.append(("... as the fall of a bead into a hole below it", "text",
                         f"{_ms(md, 2)} of the jumps move farther down than sideways; {_ms(ff, 2)} drop by "
                         f">= 0.25 D (the rest move more sideways than down)",
                         "agrees" if math.isfinite(md[0]) and md[0] > 0.5 else "disagrees: mostly rolls"
                         if math.isfinite(md[0]) else "cannot tell"))
    sf = hist.get("sim_fit")
    if sf and sf["n"] >= 20:
        rows.append(("x-displacement histogram deviates from its Gaussian fit in the tails", "fig. 2",
                     f"simulation: fitted sigma {_g(sf['sigma'])} D; beyond 3 sigma: {_g(sf['tail3'])} of {sf['n']} "
                     f"(Gaussian {_g(sf['tail3_gauss'])}: {_g(sf['tail3_ratio'])}x), beyond 5 sigma {_g(sf['tail5'])} "
                     f"(Gaussian {_g(sf['tail5_gauss'])}); excess kurtosis {_g(sf['kurtosis_excess'])}",
                     "agrees" if sf["tail3_ratio"] > 2 else "disagrees"))
    tf = hist.get("trk_fit")
    if tf is not None:
        rows.append(("... and in the experiment's images (here: the tracker on rendered images)", "fig. 2",
                     f"tracker: fitted sigma {_g(tf['sigma'])} D; beyond 3 sigma: {_g(tf['tail3'])} of "
                     f"{tf['n']} ({_g(tf['tail3_ratio'])}x Gaussian); excess kurtosis {_g(tf['kurtosis_excess'])}",
                     ("agrees" if tf["tail3_ratio"] > 2 else "disagrees") if tf["n"] >= 20 else "too few beads"))
    if J.get("n") and I.get("n"):
        d = res["jumps_diff"]
        rows.append(("Inhibition suppresses the jumps", "text",
                     f"{_ms(I['jumps_total'], 0)} per run inhibited vs {_ms(J['jumps_total'], 0)}; difference "
                     f"{_f(d['diff'], 0, d['se'])}", d["verdict"]))
        comp = res.get("compaction", [])
        if comp:
            n = comp[0]["n_pairs"]
            parts = "; ".join(f"tap {c['tap']}: {_f(c['paired_diff'], 4, c['paired_diff_se'])}" for c in comp)
            vs = [c["verdict"] for c in comp]
            shown = [c["tap"] for c in comp if c["verdict"] == "agrees"]
            against = [c["tap"] for c in comp if c["verdict"] == "contradicts"]
            word = ("agrees at every tap" if len(shown) == len(vs) else
                    "contradicts" if against and not shown else
                    f"agrees at taps {shown}, not shown at the others" if shown and not against else
                    "mixed" if shown else "the data do not show it")
            rows.append(("Without jumps Phi increases more slowly at the beginning", "fig. 4",
                         f"Phi(t) - Phi_0 of the bulk, with jumps minus inhibited, paired by initial packing over "
                         f"{n} seeds: {parts}", word))
        d = res["final_phi_diff"]
        rows.append(("The final packing is less dense without jumps", "fig. 4",
                     f"final Phi {_ms(J['phi_final'], 4)} with jumps, {_ms(I['phi_final'], 4)} inhibited; "
                     f"difference {_f(d['diff'], 4, d['se'])}", d["verdict"]))
    for mode in MODES:
        M = res["modes"].get(mode, {})
        if M.get("n"):
            e = M["msd_exponent_late"]
            rows.append((f"The MSD is subdiffusive ({LABEL[mode]})", "fig. 5",
                         f"log-log slope over taps {max(1, T // 10)}-{T}: {_ms(e, 2)}",
                         "agrees" if math.isfinite(e[0]) and e[0] < 1 else "disagrees"))
    if I.get("n") and J.get("n"):
        for v in res.get("msd_verdicts", []):
            rows.append((f"The random walk describes the MSD without jumps and fails with jumps (MSD: {v['words']})",
                         "fig. 5", f"describes the run without jumps: {v['describes_no_jumps']}; fails the run with "
                         f"jumps: {v['fails_with_jumps']}",
                         _rw_verdict(v)))
    rows.append(("The tail deviation is larger in the simulation than in the experiment", "fig. 2",
                 "no experimental data here", "not testable"))
    return rows


def _rw_verdict(v: dict) -> str:
    if v["as_paper"]:
        return "agrees"
    if v["describes_no_jumps"].startswith("yes"):
        return "disagrees: the walk describes the run with jumps too"
    if v["describes_no_jumps"].startswith("cannot"):
        return "cannot tell"
    return "disagrees: the walk does not describe the run without jumps"


def _md_table(header, rows) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        out.append("| " + " | ".join(str(c).replace("|", "/") for c in r) + " |")
    return "\n".join(out)


def _run_times(cfg, out) -> list[dict]:
    rows = []
    for mode in MODES:
        for seed in range(cfg.all_seeds):
            p = run_dir(out, mode, seed)
            row = {"run": p.name, "status": "missing", "taps": 0, "want": cfg.run_taps(seed), "wall_h": math.nan}
            try:
                status, tap = run_status(p, cfg.sim_config(mode, seed))
            except Exception as exc:  # a foreign run: reported, not used
                rows.append({**row, "status": f"unusable ({exc})"})
                continue
            row.update(status=status, taps=tap)
            if (p / "run.json").exists() and (p / "checkpoint.npz").exists():
                created = json.loads((p / "run.json").read_text()).get("created_utc")
                if created:
                    t0 = _dt.datetime.fromisoformat(created).timestamp()
                    row["wall_h"] = ((p / "checkpoint.npz").stat().st_mtime - t0) / 3600.0
            rows.append(row)
    return rows


def build_report(cfg: PaperConfig, out, sims: pd.DataFrame, *, progress: bool = True, segment: bool = True,
                 timings: dict | None = None) -> Path:
    """Analyse the finished runs, render and track the segment, and write the report files.

    Parameters
    ----------
    cfg : PaperConfig
    out : path-like
        Report directory.
    sims : DataFrame
        :func:`tapjump.validation.paper.run.run_simulations`'s table (what this call did).
    progress : bool
    segment : bool
        Render and track the imaged segment.
    timings : dict, optional
        Seconds of the earlier stages, copied into results.json.

    Returns
    -------
    Path
        ``out/report.md``.
    """
    from tqdm.auto import tqdm


    out = Path(out)
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    timings = dict(timings or {})
    t0 = time.perf_counter()
    times = _run_times(cfg, out)
    done = {r["run"] for r in times if r["status"] == "done"}
    missing = [r for r in times if r["status"] != "done"]
    analyses: dict = {m: [] for m in MODES}
    todo = [(m, s) for m in MODES for s in range(cfg.seeds) if run_dir(out, m, s).name in done]
    from tapjump.errors import SequenceError

    for mode, seed in tqdm(todo, desc="analyse", unit="run", disable=not progress):
        try:
            analyses[mode].append(analyse_run(cfg, run_dir(out, mode, seed), out / "analysis"))
        except SequenceError as exc:  # a finished run with a hole in its record: listed, not used
            row = next(r for r in times if r["run"] == run_dir(out, mode, seed).name)
            row["status"] = f"unusable: {exc}"
            missing.append(row)
    timings["analyse_s"] = time.perf_counter() - t0
    res = summarise(cfg, analyses)
    defs = definitions_summary(cfg, analyses)
    msd_rows, msd_verdicts = msd_summary(cfg, analyses)
    comp, comp_info = compaction_summary(cfg, out)
    res.update(definitions=defs.to_dict("records"), msd_readings=msd_rows.to_dict("records"),
               msd_verdicts=msd_verdicts, compaction=comp.to_dict("records"), compaction_info=comp_info)
    # histogram and trajectory: the first finished run with jumps
    hist: dict = {}
    jr = analyses["jumps"][0] if analyses["jumps"] else None
    if jr is not None:
        hist["sim_fit"] = gaussian_fit(jr["dx"])
        hist["sim_run"] = jr["run"]
        if jr["bead"] is not None:
            b = jr["bead"]
            tr = jr["traj"]
            steps = np.linalg.norm(np.diff(tr, axis=0), axis=1)
            other = np.delete(steps, b["tap"] - 1)
            hist.update(bead=b, traj_run=jr["run"], bead_other_disp=float(other.mean()) if other.size else math.nan)
    seg = None
    seg_error = None
    if segment and jr is not None:
        t0 = time.perf_counter()
        try:
            seg = render_and_track(cfg, out, run_dir(out, "jumps", jr["seed"]), progress=progress)
        except Exception as exc:  # the report still comes out, saying why
            from tapjump.errors import TapjumpError
            if not isinstance(exc, TapjumpError):
                raise
            seg_error = str(exc)
        timings["segment_s"] = time.perf_counter() - t0
    trk_dx = None
    if seg is not None:
        trk_dx = tracked_displacements(seg["positions"], seg["diameter_um"], "x")
        truth = seg["truth"]
        if "copy" in truth:
            truth = truth[truth["copy"] == 0]
        hist["trk_fit"] = gaussian_fit(trk_dx)
        hist["truth_fit"] = gaussian_fit(tracked_displacements(truth, seg["diameter_um"], "x"))
    # figures
    t0 = time.perf_counter()
    fig_phi(cfg, analyses, figs / "phi.png")
    if jr is not None:
        seg_label = "n/a"
        if seg is not None:
            seg_label = (f"tracker on rendered images ({cfg.render_preset}), {seg['run']} taps "
                         f"{seg['taps'][0]}-{seg['taps'][-1]}")
        fig_hist(jr["dx"], hist["sim_fit"], trk_dx, hist.get("trk_fit"), figs / "dx_hist.png",
                 f"simulation {jr['run']}, bulk beads, taps {cfg.hist_taps[0]}-{cfg.hist_taps[1]}", seg_label)
        if jr["bead"] is not None:
            fig_trajectory(jr, figs / "trajectory.png")
    fig_jumps(cfg, analyses, figs / "jumps.png")
    fig_msd(cfg, analyses, figs / "msd.png")
    fig_definitions(cfg, analyses, figs / "jump_definitions.png", _save)
    fig_msd_readings(cfg, analyses, figs / "msd_readings.png", _save)
    timings["figures_s"] = time.perf_counter() - t0
    # tables and files
    taps = sorted({t for t in PHI_TABLE_TAPS if t <= cfg.taps} | {int(cfg.taps)})
    pt = phi_table(analyses, taps)
    atomic_write_text(out / "phi_table.csv", pt.to_csv(index=False))
    atomic_write_text(out / "jump_definitions.csv", defs.to_csv(index=False))
    atomic_write_text(out / "msd_readings.csv", msd_rows.to_csv(index=False))
    atomic_write_text(out / "compaction.csv", comp.to_csv(index=False))
    rows = _paper_rows(cfg, res, hist, seg)
    results = {"config": cfg.to_dict(), "summary": res, "histogram": hist, "runs": times,
               "segment": None if seg is None else {k: v for k, v in seg.items()
                                                     if k not in ("positions", "truth")},
               "segment_error": seg_error, "timings_s": timings, "paper_table": rows,
               "simulated_this_call": sims.to_dict("records")}
    atomic_write_text(out / "results.json", json.dumps(results, indent=2, default=_json_default))
    md = _markdown(cfg, res, hist, seg, seg_error, pt, rows, times, missing, timings, analyses)
    atomic_write_text(out / "report.md", md)
    return out / "report.md"


def _markdown_readings(cfg, res) -> list[str]:
    """The three tables of :mod:`tapjump.validation.paper.readings`: definitions, MSD readings, compaction."""
    from tapjump.jumpdefs import PAPER_JUMP

    T, E = res["T"], res["early_taps"]
    L = ["## What a jump is: every definition beside the paper's count\n"]
    L.append(f"The paper's reading, chosen from its words before its count was looked at: **{PAPER_JUMP.describe()}**. "
             "A jump is \"the fall of a bead in a hole located under it\", so it goes down and farther down than "
             "sideways; the paper's Phi is a bulk quantity and the free surface is not a hole under a bead, so it "
             "starts in the bulk slab; 0.25 D is below both of the paper's examples (0.388 D and 0.48 D). Regions: "
             "the centre before the tap against that tap's pile (`bulk_lo_R`, `bulk_hi_R` of `phi.csv`): bulk = "
             "at least 4 R above the floor and 6 R below the free surface, surface = the top 6 R, floor = the "
             "lowest 4 R. Every definition asks dz < 0. Counts per run, mean +- s.e. over seeds "
             "(`jump_definitions.csv`); paper: ~100 per 10^4 taps, mainly in the first 250.\n")
    L.append("![jumps by definition](figures/jump_definitions.png)\n")
    rows = []
    for d in res.get("definitions", []):
        name = f"**{d['size']}; {d['direction']}; {d['region']}** (paper)" if d["paper"] else \
            f"{d['size']}; {d['direction']}; {d['region']}"
        rows.append((name, _f(d["jumps_count"], 1, d["jumps_count_se"]), d["jumps_per_seed"],
                     _f(d["jumps_early_share"], 2, d["jumps_early_share_se"]),
                     _f(d["inhibit_count"], 1, d["inhibit_count_se"]), d["verdict"]))
    L.append(_md_table(["definition (size; direction; region)", f"with jumps, per run ({T} taps)", "per seed",
                        f"share in taps 1-{E}", "inhibited, per run", "beside ~100, mainly early"], rows))
    L.append("")
    L.append("## The MSD read five ways, against the random walk (fig. 5)\n")
    L.append("![msd readings](figures/msd_readings.png)\n")
    L.append("The PRL's walk: step alpha (1/Phi - 1)^(1/3), polar angle pi - phi(t-1) + eta with variance "
             f"pi (Phi_max - Phi)/(Phi_max - Phi_0), Phi_max the mean over the last {max(1, round(0.01 * T))} "
             "taps; alpha matched to the mean per-tap displacement of the same beads (all beads for the first "
             "reading, the beads starting in the bulk slab for the others); the lateral reading is compared with "
             "the walk's lateral MSD. Mean +- s.e. over seeds (`msd_readings.csv`). dex: mean |log10(RW / sim)| "
             f"over 40 log-spaced taps; the walk describes a reading under {0.1} dex.\n")
    rows = []
    for r in res.get("msd_readings", []):
        if not r["n"]:
            continue
        rows.append((r["words"], LABEL[r["mode"]], _f(r["msd_final"], 4, r["msd_final_se"]),
                     _f(r["slope_late"], 2, r["slope_late_se"]), _f(r["alpha_D"], 4, r["alpha_D_se"]),
                     _f(r["dex"], 2, r["dex_se"]), _g(r["ratio_early"], 3), _g(r["ratio_late"], 3),
                     _g(r["uncorrelated_ratio"], 3)))
    L.append(_md_table(["reading", "mode", f"MSD(t = {T}) (D^2)", f"slope t = {max(1, T // 10)}-{T}", "alpha (D)",
                        "dex", "RW/sim taps 1-100", f"RW/sim taps {max(1, T // 10)}-{T}",
                        "MSD / uncorrelated steps"], rows))
    L.append("\nMSD / uncorrelated steps: MSD(T) over the sum of the per-tap mean |dr|^2 over taps 1..T, the MSD a "
             "walk of uncorrelated steps of the measured size would reach (above 1: successive steps are "
             "correlated).\n")
    L.append(_md_table(["reading", "describes the run without jumps?", "fails the run with jumps?", "as the paper"],
                       [(v["words"], v["describes_no_jumps"], v["fails_with_jumps"], "yes" if v["as_paper"] else "no")
                        for v in res.get("msd_verdicts", [])]))
    L.append("")
    L.append("## Early compaction, paired seeds\n")
    info = res.get("compaction_info", {})
    comp = res.get("compaction", [])
    L.append(f"Phi(t) - Phi_0 of the bulk (Phi at t: mean of `phi_bulk` over taps t - {cfg.compaction_window - 1} .. t), "
             f"mean +- s.e. over {len(info.get('pairs', []))} seeds per mode ({info.get('pairs', [])}), the first "
             f"{cfg.compaction_taps} taps of each; the paired difference is taken seed by seed (with jumps minus "
             f"inhibited, from the same initial packing: "
             f"{'every pair starts from the same Phi_0' if info.get('same_start') else 'Phi_0 DIFFERS within a pair'})"
             ". The paper: slower at the beginning without jumps, so a positive difference (`compaction.csv`).\n")
    if info.get("missing"):
        L.append(f"Not used (not finished to tap {cfg.compaction_taps}): {', '.join(info['missing'])}.\n")
    L.append(_md_table(["tap", "pairs", "with jumps", "inhibited", "paired difference", "verdict"],
                       [(c["tap"], c["n_pairs"], _f(c["jumps"], 4, c["jumps_se"]), _f(c["inhibit"], 4, c["inhibit_se"]),
                         _f(c["paired_diff"], 4, c["paired_diff_se"]), c["verdict"]) for c in comp]))
    L.append("")
    return L


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def _markdown(cfg, res, hist, seg, seg_error, pt, rows, times, missing, timings, analyses) -> str:
    T = res["T"]
    L = []
    L.append("# tapjump paper: Ribiere et al., simulation results reproduced\n")
    L.append(f"Generated {_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')} by `tapjump paper`"
             f"{' --quick' if cfg.quick else ''}; parameters in `paper.json`, every number in `results.json`.\n")
    L.append(f"Model: N = {cfg.n} spheres on a {cfg.box:g} R x {cfg.box:g} R periodic floor, eps = {cfg.eps}, "
             f"{T} taps, {cfg.seeds} seeds per mode (seeds 0-{cfg.seeds - 1}); `jumps` = the PRL's model, "
             "`inhibit` = with its jump inhibition. Means over seeds are given +- their standard error "
             "(s / sqrt(n), s with ddof = 1); a difference of modes has s.e. sqrt(se_a^2 + se_b^2), and where "
             "it is under two standard errors the report says the data do not show it.\n")
    used = {m: [a["seed"] for a in analyses.get(m, [])] for m in MODES}
    L.append("## Runs\n")
    L.append(_md_table(["run", "status", "taps done", "wall time (h, run.json created -> last checkpoint)"],
                       [(r["run"], r["status"], r["taps"], _f(r["wall_h"], 2)) for r in times]))
    L.append("")
    L.append(f"Used: with jumps seeds {used['jumps']}, inhibited seeds {used['inhibit']}.")
    if missing:
        L.append("\n**Missing runs (not used in any number below):** " +
                 ", ".join(f"{r['run']} ({r['status']}, {r['taps']} of {r['want']} taps)" for r in missing) +
                 ". Rerun the same command to finish them; finished runs are skipped.")
    L.append("")
    L.append("## The paper's statements beside the measured values\n")
    L.append(_md_table(["statement (PRL)", "paper", "measured here", "verdict"], rows))
    L.append("")
    d = res.get("final_phi_diff")
    if d:
        s = (f"**Final Phi, with jumps minus inhibited: {_f(d['diff'], 4, d['se'])}** "
             f"(final Phi = mean over the last {cfg.final_fraction:.0%} of the taps). ")
        if d["verdict"] == "the data do not show it":
            s += ("The difference is under two standard errors: **the data do not show** the paper's "
                  "statement that the packing reached without jumps is less dense.")
        elif d["verdict"].startswith("cannot"):
            s += "With fewer than two finished seeds per mode there is no standard error: nothing can be said."
        elif d["verdict"] == "agrees":
            s += "It is positive by at least two standard errors, as the paper says."
        else:
            s += "It is negative by at least two standard errors: the opposite of the paper's statement."
        L.append(s + "\n")
    L.append("## Phi(t) (fig. 4)\n")
    L.append("![Phi(t)](figures/phi.png)\n")
    hdr = ["tap"] + [f"Phi {LABEL[m]}" for m in MODES]
    trs = []
    for t in sorted(pt["tap"].unique()):
        row = [str(t)]
        for m in MODES:
            r = pt[(pt["tap"] == t) & (pt["mode"] == m)].iloc[0]
            row.append(_f(r["mean"], 5, r["se"]) if r["n_seeds"] else "n/a")
        trs.append(row)
    L.append("Bulk packing fraction, mean +- s.e. over seeds (per-seed values in `phi_table.csv`):\n")
    L.append(_md_table(hdr, trs))
    L.append("")
    L.append("## Displacement histogram (fig. 2)\n")
    if hist.get("sim_fit"):
        L.append("![histogram](figures/dx_hist.png)\n")
        f = hist["sim_fit"]
        L.append(f"Simulation ({hist['sim_run']}, beads in the bulk slab, taps {cfg.hist_taps[0]}-"
                 f"{cfg.hist_taps[1]}): Gaussian fitted to the core (parabola in log counts, bins w/8 within 2 w, "
                 f"w = IQR/1.349) "
                 f"mu = {_g(f['mu'])} D, sigma = {_g(f['sigma'])} D (sample standard deviation {_g(f['std'])} D); "
                 f"fraction beyond 3 sigma {_g(f['tail3'])} (Gaussian {_g(f['tail3_gauss'])}), beyond 5 sigma "
                 f"{_g(f['tail5'])} (Gaussian {_g(f['tail5_gauss'])}); excess kurtosis "
                 f"{_g(f['kurtosis_excess'])}.\n")
    if seg is not None:
        tf, uf = hist["trk_fit"], hist["truth_fit"]
        sc = seg["score"]
        L.append(f"Imaged segment: {seg['run']}, images after taps {seg['taps'][0]}-{seg['taps'][-1]} around the "
                 f"jump of sphere {seg['jump']['sphere']} at tap {seg['jump']['tap']} ({seg['jump']['d_D']:.2f} D), "
                 f"`{seg['preset']}` preset in a {seg['container_diameter_um'] / DIAMETER_UM:g} D container, slab "
                 f"{cfg.render_height_D:g} D tall: {seg['n_beads']} beads per image in the truth, "
                 f"{seg['n_tracked']} tracked. The tracker was given the renderer's PSF. "
                 f"Tracker histogram: fitted sigma {_g(tf['sigma'])} D, s {_g(tf['std'])} D over {tf['n']} "
                 f"displacements (truth for the same images: sigma {_g(uf['sigma'])} D, s {_g(uf['std'])} D), "
                 f"beyond 3 sigma {_g(tf['tail3'])} (truth {_g(uf['tail3'])}). "
                 f"Score against truth: recall {_g(sc.get('recall', math.nan))}, "
                 f"precision {_g(sc.get('precision', math.nan))}, x RMSE {_g(sc.get('rmse_x_D', math.nan))} D, "
                 f"displacement RMSE (x) {_g(sc.get('disp_rmse_x_D', math.nan))} D, jump recall "
                 f"{_g(sc.get('jump_recall', math.nan))}, jump precision {_g(sc.get('jump_precision', math.nan))}; "
                 f"the chosen jump is {'in' if seg['found_jump'] else 'NOT in'} the tracker's catalogue. "
                 f"Render {seg['render_s']:.0f} s, track {seg['track_s']:.0f} s.\n")
    elif seg_error:
        L.append(f"No imaged segment: {seg_error}\n")
    L.append("## Trajectory of a bead that jumps (fig. 3)\n")
    if hist.get("bead"):
        b = hist["bead"]
        L.append("![trajectory](figures/trajectory.png)\n")
        L.append(f"Sphere {b['sphere']} of {hist['traj_run']} (the largest jump in taps 1-{cfg.trajectory_taps}, a "
                 f"bulk bead): {b['d_D']:.3f} D at tap {b['tap']} (dz = {b['dz_D']:+.3f} D); mean per-tap "
                 f"displacement on its other taps {_g(hist['bead_other_disp'])} D. Paper: 0.48 D at tap 46 against "
                 "0.0038 D.\n")
    else:
        L.append(f"No jump of at least 0.25 D in the first {cfg.trajectory_taps} taps.\n")
    L.append("## Jumps per tap (paper: about 100 in 10^4 taps, most in the first 250)\n")
    L.append("![jumps](figures/jumps.png)\n")
    jrows = []
    for m in MODES:
        M = res["modes"].get(m, {})
        if M.get("n"):
            jrows.append((LABEL[m], _ms(M["jumps_total"], 1), _ms(M["jumps_early"], 1),
                          _ms(M["jumps_early_fraction"], 3), str(M["jumps_total_per_seed"])))
    L.append(_md_table(["mode", f"jumps in {T} taps", f"in taps 1-{res['early_taps']}", "fraction early",
                        "per seed"], jrows))
    L.append("\nA jump: net per-tap displacement >= 0.25 D with dz < 0 (the simulator's `jumps_025`).\n")
    rrows = []
    for m in MODES:
        M = res["modes"].get(m, {})
        if M.get("n") and "jump_regions" in M:
            g = M["jump_regions"]
            cell = lambda name: f"{_ms(g[name]['total'], 1)} ({_ms(g[name]['early_fraction'], 2)})"
            fl = (g["floor"]["total"][0] + g["near floor"]["total"][0])
            rrows.append((LABEL[m], cell("bulk"), cell("surface"), cell("top layer"), _f(fl, 1),
                          f"{_ms(M['falls'], 1)} ({_ms(M['falls_fraction'], 2)})"))
    if rrows:
        L.append(f"Where they start (pre-tap centre against the previous tap's `phi.csv` row; in brackets the "
                 f"fraction in taps 1-{res['early_taps']}), and how many fall by at least 0.25 D (in brackets: "
                 f"their fraction of all jumps):\n")
        L.append(_md_table(["mode", "bulk slab", "surface (top 6 R)", "of which top layer (2 R)",
                            "floor and near floor", "falls >= 0.25 D"], rrows))
        L.append("")
    L.append("## MSD and the random-walk model (fig. 5)\n")
    L.append("![msd](figures/msd.png)\n")
    L.append("Every reading of the MSD, with its random-walk fit and verdict, is in the next sections.\n")
    L.extend(_markdown_readings(cfg, res))
    L.append("## Timings\n")
    L.append(", ".join(f"{k.replace('_s', '')} {v:.0f} s" for k, v in timings.items()) + ".\n")
    return "\n".join(L) + "\n"
