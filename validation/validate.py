"""Track a rendered sequence and score it against its ground truth (``tapjump validate``).

A rendered sequence (``tapjump render``, :func:`tapjump.simulation.render.render_sequence`)
holds the images, ``truth.parquet`` (the exact centres) and ``render.json``
(the image model).  :func:`validate` runs the tracker on it, scores the
positions and the jump catalogue with :func:`tapjump.validation.score.score` (recall,
precision, centre error, displacement error, uncertainty calibration, pixel
locking, ISBI measures, the Cramer-Rao bound, jump recall and precision) and
writes, beside the tracker's own outputs:

``score.csv``
    One row per metric (``metric, value, unit``).
``score.md``
    The short table (:data:`SUMMARY`) as markdown.
``matches.parquet``
    Every matched found/true pair with its errors and reported sigmas.
``validation.png``
    Error histograms per axis (D) with the Cramer-Rao floor, calibration of
    the reported sigmas, and per-bead displacement found against truth.
``detections.png``
    Found bead sections drawn over slices of the first jump's tap (or the first tap).
``validate.json``
    The tracker configuration and the inputs.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from tapjump.conventions import DIAMETER_UM
from tapjump.errors import SequenceError
from tapjump.files import atomic_path, atomic_write_text

from .score import score

__all__ = ["validate", "ValidationResult", "SUMMARY", "summary_table"]

#: (metric, label, format) rows of the short table printed by ``validate`` and ``demo``.
SUMMARY = [
    ("n_truth_scored", "beads x taps in truth (scored)", "{:.0f}"),
    ("recall", "recall", "{:.3f}"),
    ("precision", "precision", "{:.3f}"),
    ("rmse_x_D", "centre RMSE x (D)", "{:.5f}"),
    ("rmse_y_D", "centre RMSE y (D)", "{:.5f}"),
    ("rmse_z_D", "centre RMSE z (D)", "{:.5f}"),
    ("rmse_over_crb_x", "RMSE / Cramer-Rao bound, x", "{:.2f}"),
    ("rmse_over_crb_z", "RMSE / Cramer-Rao bound, z", "{:.2f}"),
    ("disp_rmse_x_D", "displacement RMSE x (D)", "{:.5f}"),
    ("disp_rmse_z_D", "displacement RMSE z (D)", "{:.5f}"),
    ("calib_x_median", "error/sigma spread x (1 = calibrated)", "{:.2f}"),
    ("isbi_alpha", "ISBI alpha", "{:.3f}"),
    ("isbi_beta", "ISBI beta", "{:.3f}"),
    ("isbi_jaccard_tracks", "ISBI Jaccard (tracks)", "{:.3f}"),
    ("jumps_true", "jumps in truth (>= 0.25 D)", "{:.0f}"),
    ("jumps_found", "jumps catalogued", "{:.0f}"),
    ("jump_recall", "jump recall", "{:.2f}"),
    ("jump_precision", "jump precision", "{:.2f}"),
    ("section_n_band", "sections: beads with |h| in [0.1 R, 0.9 R]", "{:.0f}"),
    ("section_abs_h_rmse_D", "sections: |h| RMSE (D)", "{:.4f}"),
    ("section_h_rmse_D", "sections: h RMSE, sign included (D)", "{:.4f}"),
    ("section_sign_right", "sections: sign of h right", "{:.4f}"),
]


@dataclass
class ValidationResult:
    """What :func:`validate` produced."""

    score: object              # tapjump.validation.score.Score
    positions: pd.DataFrame
    jumps: pd.DataFrame
    out: Path
    seconds: float             # tracker wall time

    def summary(self) -> pd.DataFrame:
        """The short table (:data:`SUMMARY`): ``quantity, value``."""
        return summary_table(self.score)


def summary_table(score) -> pd.DataFrame:
    """The :data:`SUMMARY` rows of a :class:`tapjump.validation.score.Score` (missing metrics left out)."""
    t = score.table.set_index("metric")["value"]
    calib = [t[k] for k in t.index if k.startswith("calib_x_q") and np.isfinite(t[k])]
    if calib:
        t = pd.concat([t, pd.Series({"calib_x_median": float(np.median(calib))})])
    rows = []
    for name, label, fmt in SUMMARY:
        if name in t.index and np.isfinite(t[name]):
            rows.append({"quantity": label, "value": fmt.format(t[name]), "metric": name})
    return pd.DataFrame(rows, columns=["quantity", "value", "metric"])


def markdown_table(df: pd.DataFrame) -> str:
    """A two-column markdown table of :func:`summary_table`'s output."""
    lines = ["| quantity | value |", "|---|---|"]
    lines += [f"| {q} | {v} |" for q, v in zip(df["quantity"], df["value"])]
    return "\n".join(lines) + "\n"


def _read_truth(seqdir: Path):
    from tapjump.simulation.render import RenderParams

    truth_path = seqdir / "truth.parquet"
    if not truth_path.is_file():
        raise SequenceError(seqdir, "no truth.parquet: this is not a rendered sequence with ground truth",
                            "validate sequences written by `tapjump render` (or render_sequence); "
                            "track real data with `tapjump track`")
    truth = pd.read_parquet(truth_path)
    need = {"tap", "particle", "x_um", "y_um", "z_um", "visible", "d_D"}
    if not need <= set(truth.columns):
        raise SequenceError(truth_path, f"lacks the columns {sorted(need - set(truth.columns))}",
                            "re-render the sequence with this version of tapjump")
    params = RenderParams.load(seqdir / "render.json") if (seqdir / "render.json").is_file() else None
    return truth, params


def validate(seqdir, out=None, *, config=None, progress: bool = True,
             overwrite: bool = False) -> ValidationResult:
    """Track a rendered sequence and score it against ``truth.parquet``.

    Parameters
    ----------
    seqdir : path-like
        Rendered sequence directory (images, ``sequence.json``,
        ``truth.parquet``, ``render.json``).
    out : path-like, optional
        Output folder (default ``<seqdir>-validate`` beside it); the tracker's
        outputs and the score files go there.  Finished taps are reused when
        the same command is run again.
    config : tapjump.tracking.TrackConfig, optional
        Tracker settings (default: all defaults, PSF fitted on the first tap).
    overwrite : bool
        Replace an earlier output in ``out`` tracked from other images or
        settings (see :func:`tapjump.tracking.track`).
    progress : bool
        Progress bar over taps.

    Returns
    -------
    ValidationResult
    """
    import time

    from tapjump.acquisition import open_sequence
    from tapjump.tracking import TrackConfig, track


    seqdir = Path(seqdir)
    if not seqdir.is_dir():
        raise SequenceError(seqdir, "not a directory", "pass the folder `tapjump render --out` wrote")
    truth, params = _read_truth(seqdir)
    out = Path(out) if out is not None else seqdir.with_name(seqdir.name + "-validate")
    config = config or TrackConfig()
    seq = open_sequence(seqdir)
    t0 = time.perf_counter()
    res = track(seq, out, config=config, progress=progress, overwrite=overwrite)
    seconds = time.perf_counter() - t0
    sc = score(res.positions, truth, diameter_um=seq.diameter_um or DIAMETER_UM, voxel_um=seq.voxel_um,
               origin_um=seq.origin_um, jumps=res.jumps, render_params=params,
               shape=None if seq.is_section else seq.shape)
    with atomic_path(out / "score.csv") as tmp:
        sc.table.to_csv(tmp, index=False)
    with atomic_path(out / "matches.parquet") as tmp:
        sc.matches.to_parquet(tmp, index=False)
    table = summary_table(sc)
    atomic_write_text(out / "score.md", f"# Validation of {seqdir}\n\n" + markdown_table(table))
    atomic_write_text(out / "validate.json", json.dumps({
        "sequence": str(seqdir), "track_config": config.to_dict(), "tracker_seconds": seconds,
        "render": None if params is None else params.name}, indent=2))
    diameter = seq.diameter_um or DIAMETER_UM
    plot_validation(sc, res.positions, truth, diameter_um=diameter, path=out / "validation.png")
    if len(res.positions):
        from tapjump.tracking.plots import overlay_slices

        tap = int(res.jumps["tap"].iloc[0]) if len(res.jumps) else int(res.positions["tap"].min())
        overlay_slices(seq[seq.index_of(tap)], res.positions[res.positions["tap"] == tap], voxel_um=seq.voxel_um,
                       origin_um=seq.origin_um, path=out / "detections.png",
                       title=f"{seqdir.name}, tap {tap}: tapjump detections")
    return ValidationResult(sc, res.positions, res.jumps, out, seconds)


def _displacements(df: pd.DataFrame, key: str) -> pd.DataFrame:
    d = df.sort_values([key, "tap"])[[key, "tap", "x_um", "y_um", "z_um"]].copy()
    taps = np.sort(df["tap"].unique())
    frame = np.searchsorted(taps, d["tap"].to_numpy())
    same = np.r_[False, (d[key].to_numpy()[1:] == d[key].to_numpy()[:-1]) & (np.diff(frame) == 1)]
    step = np.r_[np.zeros((1, 3)), np.diff(d[["x_um", "y_um", "z_um"]].to_numpy(), axis=0)]
    d["d_um"] = np.where(same, np.linalg.norm(step, axis=1), np.nan)
    return d


def plot_validation(sc, positions, truth, *, diameter_um: float, path) -> Path:
    """Draw the validation figure (errors with the CRB floor, calibration, displacements).

    Parameters
    ----------
    sc : tapjump.validation.score.Score
    positions, truth : DataFrame
        Tracker output and ``truth.parquet`` rows.
    diameter_um : float
        Bead diameter D (errors are shown in D).
    path : path-like
        PNG written atomically.

    Returns
    -------
    Path
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = sc.matches[sc.matches["scored"]] if len(sc.matches) else sc.matches
    t = sc.table.set_index("metric")["value"]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    ax = axes[0]
    for a, colour in zip("xyz", ("C0", "C1", "C2")):
        if len(m):
            e = m[f"e{a}_um"].to_numpy() / diameter_um
            ax.hist(1e3 * e, bins=40, histtype="step", color=colour,
                    label=f"{a}: RMSE {np.sqrt(np.mean(e**2)):.2e} D")
        crb = t.get(f"crb_{a}_um", np.nan)
        if np.isfinite(crb):
            ax.axvline(1e3 * crb / diameter_um, color=colour, ls=":", lw=1)
            ax.axvline(-1e3 * crb / diameter_um, color=colour, ls=":", lw=1)
    # in units of 1e-3 D: tick labels like -0.0008 would overlap each other
    ax.set_xlabel("found - true centre (10^-3 D); dotted: +-Cramer-Rao bound")
    ax.set_ylabel("beads x taps")
    ax.legend(fontsize=8)
    ax.set_title("centre error")
    ax = axes[1]
    grid = np.linspace(-5, 5, 201)
    for a, colour in zip("xyz", ("C0", "C1", "C2")):
        if len(m):
            s = m[f"sigma_{a}_um"].to_numpy()
            ok = np.isfinite(s) & (s > 0)
            if ok.sum() > 2:
                z = np.clip(m[f"e{a}_um"].to_numpy()[ok] / s[ok], -5, 5)
                ax.hist(z, bins=np.linspace(-5, 5, 41), density=True, histtype="step", color=colour,
                        label=f"{a}: spread {np.std(z):.2f}")
    ax.plot(grid, np.exp(-0.5 * grid**2) / np.sqrt(2 * np.pi), "k--", lw=1, label="unit Gaussian (calibrated)")
    ax.set_xlabel("error / reported sigma (clipped at +-5)")
    ax.set_ylabel("density")
    ax.set_title("uncertainty calibration")
    ax.legend(fontsize=8)
    ax = axes[2]
    dt = truth.loc[truth["visible"] >= 0.5, "d_D"].dropna()
    df = _displacements(positions, "particle")
    bins = np.logspace(-4, 0, 41)
    ax.hist(np.clip(dt, 1e-4, 1), bins=bins, histtype="step", color="k", label="truth")
    ax.hist(np.clip(df["d_um"].dropna() / diameter_um, 1e-4, 1), bins=bins, histtype="step", color="C3",
            label="tracker")
    ax.axvline(0.25, color="grey", ls="--", lw=1, label="jump threshold 0.25 D")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("displacement per tap (D)")
    ax.set_ylabel("beads")
    ax.set_title("cage motion and jumps")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path
