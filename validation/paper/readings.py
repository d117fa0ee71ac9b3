"""The paper's quantities as the paper counts them: jump definitions, MSD readings, early compaction.

Three tables of ``tapjump paper``, each also written as CSV beside the report:

* :func:`definitions_summary` (``jump_definitions.csv``): the jump count per
  run under every definition of :mod:`tapjump.jumpdefs`, mean +- s.e. over
  seeds, with its share in the first ``early_taps`` taps, set beside the
  paper's "about 100 in 10^4 taps, mainly at the beginning";
* :func:`msd_summary` (``msd_readings.csv``): the MSD read five ways (raw over
  all beads; over the bulk beads raw, with the collective settling removed as
  an affine compaction or per layer, and lateral only), each against the PRL's
  random walk with alpha matched to the same beads' mean displacement, and
  whether the walk describes the run without jumps and fails the one with
  jumps;
* :func:`compaction_summary` (``compaction.csv``): Phi(t) - Phi_0 of the
  bulk at a few early taps, both modes, over ``compaction_seeds`` paired
  seeds (the inhibited run of a seed starts from the same packing as its run
  with jumps), with the paired difference and its standard error.

Verdict rules (fixed before any full run was looked at): a count "agrees with
~100" within 30-300 per run; "mainly at the beginning" is an early share
above one half; the walk "describes" a reading when the mean |log10(RW / sim)|
over log-spaced taps is under 0.1 dex (26 %); a paired difference is shown
when it is at least two standard errors from 0.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd

from tapjump.jumpdefs import DEFINITIONS, PAPER_JUMP, REGION_BOUNDS
from tapjump.validation.paper.config import MODES, run_dir
from tapjump.validation.paper.stats import dex, geometric_ratio, log_taps, loglog_slope, mean_se, verdict

__all__ = ["READINGS", "definitions_summary", "msd_summary", "compaction_summary", "fig_definitions",
           "fig_msd_readings", "DESCRIBES_DEX", "PAPER_COUNT"]

#: The paper's count: about 100 jumps in 10^4 taps at N = 4096, mainly in the first 250.
PAPER_COUNT = 100
#: A count "agrees" with the paper's within this range per run (a factor 3 either way).
COUNT_RANGE = (30, 300)
#: The random walk describes an MSD reading when the mean |log10(RW / sim)| is under this (dex).
DESCRIBES_DEX = 0.1

#: (key, words, simulated MSD array, random-walk array) of each MSD reading.
READINGS = (
    ("raw_all", "raw, all beads", "msd", "msd_rw"),
    ("raw_bulk", "raw, bulk beads", "msd_bulk", "msd_rw_bulk"),
    ("affine_bulk", "bulk beads, affine settling z(0) h(t)/h(0) removed", "msd_bulk_affine", "msd_rw_bulk"),
    ("layer_bulk", "bulk beads, each layer's mean displacement removed", "msd_bulk_layer", "msd_rw_bulk"),
    ("lateral_bulk", "bulk beads, lateral (x, y) only; RW lateral", "msd_bulk_lateral", "msd_rw_bulk_lateral"),
)


# ---------------------------------------------------------------------------------------------- jumps
def definitions_summary(cfg, analyses: dict) -> pd.DataFrame:
    """The jump count per run under each definition, both modes, mean +- s.e. over the seeds.

    Parameters
    ----------
    cfg : PaperConfig
        ``taps``, ``early_taps``.
    analyses : dict
        ``{mode: [analyse_run output, ...]}`` (each with ``jumps_by_definition``).

    Returns
    -------
    DataFrame
        One row per definition: its terms (``size, direction, region,
        region_bounds``), ``paper`` (the one taken as the paper's), then per
        mode ``<mode>_count, <mode>_count_se, <mode>_early_share,
        <mode>_early_share_se, <mode>_per_seed``, and ``verdict`` (the
        with-jumps count against "~100, mainly in the first ``early_taps``").
    """
    T = int(cfg.taps)
    E = min(int(cfg.early_taps), T)
    rows = []
    for d in DEFINITIONS:
        row = {"definition": d.name, "size": d.size, "direction": d.direction, "region": d.region,
               "region_bounds": REGION_BOUNDS[d.region], "paper": d == PAPER_JUMP}
        for mode in MODES:
            runs = analyses.get(mode, [])
            tot = [float(a["jumps_by_definition"][d.name][1:T + 1].sum()) for a in runs]
            early = [float(a["jumps_by_definition"][d.name][1:E + 1].sum()) for a in runs]
            share = [e / t if t > 0 else math.nan for e, t in zip(early, tot)]
            row[f"{mode}_count"], row[f"{mode}_count_se"] = mean_se(tot)
            row[f"{mode}_early_share"], row[f"{mode}_early_share_se"] = mean_se(share)
            row[f"{mode}_per_seed"] = " ".join(str(int(v)) for v in tot)
        c, sh = row["jumps_count"], row["jumps_early_share"]
        if not math.isfinite(c):
            row["verdict"] = "cannot tell (no finished run with jumps)"
        else:
            lo, hi = COUNT_RANGE
            count_ok = lo <= c <= hi
            early_ok = math.isfinite(sh) and sh > 0.5
            words = (f"count {'agrees' if count_ok else f'{c / PAPER_COUNT:.2g}x the paper'}; "
                     f"{'mainly' if early_ok else 'not mainly'} early ({sh:.0%} in taps 1-{E})"
                     if math.isfinite(sh) else "no jump")
            row["verdict"] = ("reproduced: " if count_ok and early_ok else "not reproduced: ") + words + \
                ("" if T == 10000 else f" (a run of {T} taps: the paper's count is for 10^4)")
        rows.append(row)
    return pd.DataFrame(rows)


def fig_definitions(cfg, analyses: dict, path: Path, save) -> None:
    """Cumulative jumps against tap (log axes), one curve per definition, mean over the seeds; a panel per mode."""
    import matplotlib.pyplot as plt

    T = int(cfg.taps)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    t = np.arange(1, T + 1)
    cmap = plt.get_cmap("tab10")
    for ax, mode in zip(axes, MODES):
        runs = analyses.get(mode, [])
        for i, d in enumerate(DEFINITIONS):
            if not runs:
                continue
            cum = np.mean([np.cumsum(a["jumps_by_definition"][d.name][1:T + 1]) for a in runs], axis=0)
            ok = cum > 0
            if ok.any():
                ax.plot(t[ok], cum[ok], color=cmap(i % 10), lw=2.2 if d == PAPER_JUMP else 1.0,
                        ls="-" if i < 10 else "--", label=f"{d.describe()}{'  (paper)' if d == PAPER_JUMP else ''}")
        ax.axhline(PAPER_COUNT, color="k", ls=":", lw=0.9)
        ax.axvline(min(int(cfg.early_taps), T), color="k", ls="--", lw=0.6)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("tap t")
        ax.set_title({"jumps": "with jumps", "inhibit": "jumps inhibited"}[mode], fontsize=9)
    axes[0].set_ylabel("cumulative jumps per run (mean over seeds)")
    handles, labels = axes[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.02), ncol=3, fontsize=7, frameon=False)
    fig.suptitle(f"Jumps under each definition (dotted: the paper's ~{PAPER_COUNT} in 10^4 taps; dashed: tap "
                 f"{min(int(cfg.early_taps), T)})", fontsize=10)
    save(fig, path)


# ---------------------------------------------------------------------------------------------- MSD
def msd_summary(cfg, analyses: dict) -> tuple[pd.DataFrame, list[dict]]:
    """Each MSD reading against the PRL's random walk, both modes.

    Returns
    -------
    (DataFrame, list of dict)
        One row per (reading, mode): ``reading, words, mode, n, msd_final``
        (D^2, at t = T), ``slope_late`` (log-log over taps T/10 .. T),
        ``alpha_D``, ``dex`` (mean |log10(RW / sim)| over 40 log-spaced taps),
        ``ratio_early`` (geometric mean RW / sim over taps 1-100),
        ``ratio_late`` (taps T/10 .. T), ``uncorrelated_ratio`` (MSD(T) over the
        sum of the per-tap mean |dr|^2, i.e. over a walk of uncorrelated steps of
        the measured size; raw readings only), each with ``_se`` over seeds; and one
        verdict dict per reading: ``reading, words, describes_no_jumps,
        fails_with_jumps, as_paper``.
    """
    T = int(cfg.taps)
    t = np.arange(T + 1)
    lt = log_taps(T)
    early = lt[lt <= min(100, T)]
    late_lo = max(1, T // 10)
    late = lt[lt >= late_lo]
    rows, verdicts = [], []
    for key, words, sim_k, rw_k in READINGS:
        per_mode = {}
        for mode in MODES:
            runs = analyses.get(mode, [])
            row = {"reading": key, "words": words, "mode": mode, "n": len(runs)}
            alpha_k = "alpha_D" if rw_k == "msd_rw" else "alpha_bulk_D"
            d2 = {"raw_all": "disp2_all", "raw_bulk": "disp2_bulk"}.get(key)
            vals = {"msd_final": [a[sim_k][-1] for a in runs],
                    # MSD(T) over the MSD of a walk of uncorrelated steps of the measured mean square size
                    "uncorrelated_ratio": [a[sim_k][T] / a[d2][1:T + 1].sum() if d2 else math.nan for a in runs],
                    "slope_late": [loglog_slope(t[late_lo:], a[sim_k][late_lo:]) for a in runs],
                    "alpha_D": [a[alpha_k] for a in runs],
                    "dex": [dex(a[rw_k][lt], a[sim_k][lt]) for a in runs],
                    "ratio_early": [geometric_ratio(a[rw_k][early], a[sim_k][early]) for a in runs],
                    "ratio_late": [geometric_ratio(a[rw_k][late], a[sim_k][late]) for a in runs]}
            for k, v in vals.items():
                row[k], row[f"{k}_se"] = mean_se(v)
            rows.append(row)
            per_mode[mode] = row
        inh, jmp = per_mode["inhibit"], per_mode["jumps"]
        desc = _words(inh, inh["dex"] < DESCRIBES_DEX)
        fails = _words(jmp, jmp["dex"] >= DESCRIBES_DEX)
        verdicts.append({"reading": key, "words": words, "describes_no_jumps": desc, "fails_with_jumps": fails,
                         "as_paper": desc.startswith("yes") and fails.startswith("yes")})
    return pd.DataFrame(rows), verdicts


def _words(row: dict, yes: bool) -> str:
    """``"yes (0.05 dex; RW/sim 0.9 over taps 1-100, 1.1 late)"``, or ``"no (...)"``."""
    if not math.isfinite(row["dex"]):
        return "cannot tell"
    return (f"{'yes' if yes else 'no'} ({row['dex']:.2f} dex; RW/sim {row['ratio_early']:.2g} over taps 1-100, "
            f"{row['ratio_late']:.2g} late)")


def fig_msd_readings(cfg, analyses: dict, path: Path, save) -> None:
    """Fig. 5 read five ways: each panel a reading, both modes, the random walk dashed; inset taps 1-100."""
    import matplotlib.pyplot as plt

    T = int(cfg.taps)
    t = np.arange(T + 1)
    n = len(READINGS)
    fig, axes = plt.subplots(1, n, figsize=(3.3 * n, 3.6))
    colors = {"jumps": "tab:blue", "inhibit": "tab:red"}
    for ax, (key, words, sim_k, rw_k) in zip(axes, READINGS):
        ins = ax.inset_axes([0.58, 0.08, 0.38, 0.32])
        e = t <= min(100, T)
        for mode in MODES:
            runs = analyses.get(mode, [])
            if not runs:
                continue
            sim = np.mean([a[sim_k] for a in runs], axis=0)
            rw = np.mean([a[rw_k] for a in runs], axis=0)
            ax.loglog(t[1:], sim[1:], color=colors[mode], lw=1.2, label=f"sim, {mode}")
            ax.loglog(t[1:], rw[1:], color=colors[mode], lw=1.0, ls="--", label=f"random walk, {mode}")
            ins.plot(t[e], sim[e], color=colors[mode], lw=1.0)
            ins.plot(t[e], rw[e], color=colors[mode], lw=0.8, ls="--")
        ins.tick_params(labelsize=5)
        ins.set_title(f"taps 0-{min(100, T)}", fontsize=5)
        ax.set_title(textwrap.fill(words, 34), fontsize=7)
        ax.set_xlabel("tap t")
    axes[0].set_ylabel("MSD (D^2)")
    axes[0].legend(fontsize=6, loc="upper left")
    fig.suptitle("MSD readings and the PRL's random walk, alpha matched to the same beads' mean displacement "
                 "(paper fig. 5)", fontsize=9, y=1.06)
    save(fig, path)


# ---------------------------------------------------------------------------------------------- compaction
def _phi_gain(phi: pd.DataFrame, t: int, w: int) -> float:
    p = phi.set_index("tap")["phi_bulk"]
    w = max(1, min(int(w), int(t)))
    return float(p.loc[t - w + 1:t].mean() - p.loc[0])


def compaction_summary(cfg, out) -> tuple[pd.DataFrame, dict]:
    """Phi(t) - Phi_0 of the bulk at ``cfg.compaction_at``, both modes, paired by seed.

    Reads ``phi.csv`` of runs ``<mode>_seed<k>`` for k < ``cfg.compaction_seeds``
    (a run counts when it holds taps 0 .. ``compaction_taps``).  Phi "at t" is
    the mean over taps t - w + 1 .. t (w = ``compaction_window``, clipped to t).

    Returns
    -------
    (DataFrame, dict)
        One row per tap: ``tap, n_pairs, jumps, jumps_se, inhibit, inhibit_se,
        paired_diff, paired_diff_se, verdict`` (paired difference = with jumps
        minus inhibited, per seed, then mean +- s.e.; the paper expects it
        positive); and ``{"pairs": [seeds], "same_start": bool, "missing":
        [run names]}`` (``same_start``: every pair has the same Phi_0).
    """
    K = int(cfg.compaction_taps)
    phis: dict = {m: {} for m in MODES}
    missing = []
    for mode in MODES:
        for seed in range(int(cfg.compaction_seeds)):
            p = run_dir(out, mode, seed) / "phi.csv"
            try:
                df = pd.read_csv(p)
            except (OSError, ValueError):
                missing.append(p.parent.name)
                continue
            if not set(range(K + 1)) <= set(df["tap"].astype(int)):
                missing.append(p.parent.name)
                continue
            phis[mode][seed] = df[df["tap"] <= K]
    pairs = sorted(set(phis["jumps"]) & set(phis["inhibit"]))
    same = all(phis["jumps"][s].set_index("tap")["phi_bulk"].loc[0] ==
               phis["inhibit"][s].set_index("tap")["phi_bulk"].loc[0] for s in pairs)
    rows = []
    for t in cfg.compaction_at:
        g = {m: [_phi_gain(phis[m][s], t, cfg.compaction_window) for s in pairs] for m in MODES}
        row = {"tap": int(t), "n_pairs": len(pairs)}
        for m in MODES:
            row[m], row[f"{m}_se"] = mean_se(g[m])
        row["paired_diff"], row["paired_diff_se"] = mean_se(np.subtract(g["jumps"], g["inhibit"]))
        row["verdict"] = verdict(row["paired_diff"], row["paired_diff_se"], +1)
        rows.append(row)
    return pd.DataFrame(rows), {"pairs": pairs, "same_start": bool(same), "missing": missing}
