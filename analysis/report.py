"""``tapjump analyze``: every quantity of a tracked tap sequence, as tables, figures and one report.

Output folder (default ``DIR/analysis/``, built under a temporary name and renamed when complete):

=====================  ==================================================================
``analysis.json``      parameters (:class:`AnalysisConfig`), inputs, summary, notes
``report.md``          the report: header with parameters and inputs, one section per quantity
``trajectories.*``     positions as trackpy wants them (``frame, particle, x, y, z`` µm)
``msd.*``              MSD per lag, per axis and total, ``drift`` raw / layer
``msd_fits.*``         fitted exponents per lag range
``displacements.*``    per-tap displacement of every bead (raw and drift-removed)
``vanhove.*``          histograms per window and component, with the Gaussian fit
``vanhove_fits.*``     Gaussian width, alpha_2 and its sampling error per window
``jumps.*``            the catalogue analysed; ``jumps_shared.*`` the shared definition
``jumps_per_tap.*``    jumps per tap, cumulative, per bead
``jump_gamma.*``       jump rate against Gamma (with ``--taplog`` or Gamma in the metadata)
``voronoi_cells.*``    local packing fraction of every interior bead
``phi_tap.*``          packing fraction per tap; ``phi_layer.*`` per layer
``cage.*``             neighbours lost/gained per bead; ``cage_tap.*`` cage-break rate per tap
``*.png``              ``msd.png``, ``vanhove.png``, ``jumps.png``, ``voronoi.png``
``gallery/``           one PNG per jump and ``contact_sheet.png``
=====================  ==================================================================

Tables are parquet and CSV; per-bead tables carry ``tap, particle, x_um, y_um, z_um``.
"""

from __future__ import annotations

import datetime
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from tapjump.errors import ParameterError, SequenceError

from . import jumpstats, plots, vanhove, voronoi
from . import msd as msdmod
from .config import AnalysisConfig
from .gallery import gallery as draw_gallery
from .io import Experiment, load_experiment, open_images, trajectories

__all__ = ["analyze", "AnalysisResult"]


@dataclass
class AnalysisResult:
    """What :func:`analyze` computed.

    Attributes
    ----------
    out : pathlib.Path or None
        The output folder (None when nothing was written).
    tables : dict of str to pandas.DataFrame
        Every table, by the file stem it is saved under.
    summary : dict
        Headline numbers (JSON-ready).
    notes : list of str
        Quantities not computed and why (e.g. "needs more than one tap").
    experiment : Experiment
        The input as read.
    config : AnalysisConfig
    """

    out: Path | None
    tables: dict
    summary: dict
    notes: list
    experiment: Experiment
    config: AnalysisConfig
    figures: list = field(default_factory=list)


def _software():
    try:
        from importlib.metadata import version
        return version("tapjump")
    except Exception:  # noqa: BLE001
        return "0+unknown"


def _hashes(paths) -> dict:
    import hashlib

    out = {}
    for p in paths:
        h = hashlib.sha256()
        with open(p, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        out[Path(p).name] = "sha256:" + h.hexdigest()
    return out


def _gamma(exp: Experiment, taplog, taps):
    if taplog is None:
        return exp.gamma, ("sequence metadata" if exp.gamma is not None else None)
    from tapjump.acquisition.taplog import align_taps, read_taplog

    log = read_taplog(taplog)
    a = align_taps(log, taps)
    a = a[a["in_log"] & a["in_images"]]
    return a[["tap", "gamma", "lift_off"]].reset_index(drop=True), str(taplog)


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating, float)):
        return None if not math.isfinite(float(v)) else float(v)
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, Path):
        return str(v)
    return v


def compute(exp: Experiment, config: AnalysisConfig | None = None, *, taplog=None,
            progress: bool = False) -> tuple[dict, dict, list]:
    """Every table of the analysis from an :class:`Experiment` (no files written).

    Parameters
    ----------
    exp : Experiment
        From :func:`tapjump.analysis.load_experiment`.
    config : AnalysisConfig, optional
    taplog : path-like, optional
        Accelerometer log (CSV) for the jump rate against Gamma.
    progress : bool
        Progress bars on the per-tap loops.

    Returns
    -------
    (dict, dict, list)
        Tables by name, summary, notes.
    """
    cfg = config or AnalysisConfig()
    D = float(cfg.diameter_um or exp.diameter_um)
    pos = exp.positions
    taps = exp.taps
    z0 = exp.z_floor_um if exp.z_floor_um is not None else float(pos["z_um"].min())
    notes = []
    multi = len(taps) >= 2
    if not multi:
        notes.append(f"only one image (tap {int(taps[0])}): the MSD, the displacement distributions (van Hove, "
                     "alpha_2), the jump statistics, the jump gallery and the neighbour-change rate need at least "
                     "two consecutive taps; only the Voronoi packing fraction is computed")
    t = {"trajectories": trajectories(pos)}
    # --- MSD
    m = [msdmod.msd(pos, diameter_um=D, origin=cfg.msd_origin, drift=k, layer_D=cfg.layer_D, z0_um=z0)
         for k in ("raw", "layer")]
    t["msd"] = pd.concat(m, ignore_index=True)
    fits = []
    for k, mk in zip(("raw", "layer"), m):
        f = msdmod.fit_exponent(mk, cfg.fit_ranges)
        f.insert(0, "drift", k)
        fits.append(f)
    t["msd_fits"] = pd.concat(fits, ignore_index=True)
    # --- displacements and van Hove
    dr = vanhove.displacements(pos, diameter_um=D)
    dl = vanhove.displacements(pos, diameter_um=D, drift="layer", layer_D=cfg.layer_D, z0_um=z0)
    t["displacements"] = pd.concat([dr.assign(drift="raw"), dl.assign(drift="layer")], ignore_index=True)
    win = vanhove.windows(dr["tap"], cfg.window_taps)
    hs, fs = [], []
    for k, d in (("raw", dr), ("layer", dl)):
        h, f = vanhove.van_hove(d, win=win, bins=cfg.bins, bootstrap=cfg.bootstrap, seed=cfg.seed, diameter_um=D)
        hs.append(h.assign(drift=k))
        fs.append(f.assign(drift=k))
    t["vanhove"] = pd.concat(hs, ignore_index=True)
    t["vanhove_fits"] = pd.concat(fs, ignore_index=True)
    if multi and "late" not in win:
        notes.append("a single displacement tap: the van Hove distribution has one window (early = late)")
    # --- jumps
    shared, amb = jumpstats.threshold_jumps(pos, diameter_um=D, jump_D=cfg.jump_D, ambiguous_D=cfg.ambiguous_D, disp=dr)
    t["jumps_shared"] = shared
    t["jumps_ambiguous"] = amb
    if exp.catalogue is not None:
        cat = exp.catalogue.copy()
        source = "tracker catalogue (jumps.parquet: displacement over the layer mean, cage test)"
    else:
        cat = shared
        source = f"shared definition (net displacement >= {cfg.jump_D} D between consecutive images)"
    t["jumps"] = cat
    per = jumpstats.per_tap(cat, dr)
    t["jumps_per_tap"] = per
    js = jumpstats.summary(cat, per, early_taps=cfg.early_taps, n_ambiguous=len(amb))
    js["source"] = source
    js["n_shared"] = len(shared)
    js["n_shared_err"] = float(np.sqrt(len(shared)))
    if multi and not js["early_complete"]:
        notes.append(f"the sequence does not cover taps 1..{cfg.early_taps}: the fraction of jumps in the first "
                     f"{cfg.early_taps} taps is over the taps it has ({int(per['tap'].min()) if len(per) else '-'}"
                     f"..{int(per['tap'].max()) if len(per) else '-'})")
    t["jump_definitions"] = jumpstats.by_definition(dr, diameter_um=D, early_taps=cfg.early_taps)
    lengths, dirs = jumpstats.length_direction(cat)
    t["jump_lengths"], t["jump_directions"] = lengths, dirs
    gam, gsrc = _gamma(exp, taplog, taps)
    gnote = None
    if gam is None:
        notes.append("no tap intensity Gamma (no --taplog and none in the sequence metadata): the jump rate "
                     "against Gamma is not computed")
        t["jump_gamma"] = pd.DataFrame(columns=["gamma_lo", "gamma_hi", "gamma_mean", "n_taps", "bead_taps",
                                                "n_jumps", "rate", "rate_err"])
    else:
        gt, gnote = jumpstats.rate_vs_gamma(per, gam, bins=cfg.gamma_bins, lift_off_gamma=cfg.lift_off_gamma)
        gnote["source"] = gsrc
        t["jump_gamma"] = gt
        if gnote["n_excluded"]:
            notes.append(f"{gnote['n_excluded']} taps at or under the lift-off threshold (Gamma <= "
                         f"{cfg.lift_off_gamma:g}) are excluded from the jump rate against Gamma: taps "
                         f"{gnote['excluded_taps'][:20]}{' ...' if gnote['n_excluded'] > 20 else ''}")
    # --- Voronoi and cages
    vpos = pos if cfg.voronoi_every == 1 else pos[(pos["tap"] - int(taps[0])) % cfg.voronoi_every == 0]
    cells = voronoi.voronoi_cells(vpos, diameter_um=D, edge_D=cfg.edge_D, layer_D=cfg.layer_D, z0_um=z0,
                                  progress=progress)
    t["voronoi_cells"] = cells
    t["phi_tap"] = voronoi.phi_summary(cells, diameter_um=D, by=("tap",)) if len(cells) else pd.DataFrame(
        columns=["tap", "n_cells", "phi", "phi_mean", "phi_std", "phi_err"])
    t["phi_layer"] = voronoi.phi_summary(cells, diameter_um=D, by=("layer",)) if len(cells) else pd.DataFrame(
        columns=["layer", "n_cells", "phi", "phi_mean", "phi_std", "phi_err"])
    t["phi_tap_layer"] = voronoi.phi_summary(cells, diameter_um=D, by=("tap", "layer")) if len(cells) else \
        pd.DataFrame(columns=["tap", "layer", "n_cells", "phi", "phi_mean", "phi_std", "phi_err"])
    if cells.empty:
        notes.append("no interior Voronoi cell (every cell reaches beyond the convex hull of the centres: too "
                     "few beads or too thin a volume): no packing fraction and no neighbour-change rate")
    cage, cage_tap = voronoi.neighbour_changes(pos, diameter_um=D, edge_D=cfg.edge_D,
                                               neighbour_cut_D=cfg.neighbour_cut_D,
                                               cage_min_change=cfg.cage_min_change, progress=progress)
    t["cage"], t["cage_tap"] = cage, cage_tap
    # --- summary
    mr = t["msd"]
    last = {k: mr[mr["drift"] == k].iloc[-1] for k in ("raw", "layer") if (mr["drift"] == k).any()}
    fl = t["vanhove_fits"]
    a2 = {f"{r.drift}_{r.window}_{r.component}": [r.alpha2, r.alpha2_err] for r in fl.itertuples()}
    summary = {
        "input_kind": exp.kind, "diameter_um": D, "n_images": int(len(taps)),
        "taps": [int(taps[0]), int(taps[-1])], "n_particles": int(pos["particle"].nunique()),
        "n_positions": int(len(pos)), "z0_um": z0,
        "msd_longest_lag": {k: {"lag": int(v["lag"]), "msd_um2": float(v["msd_um2"]), "msd_D2": float(v["msd_D2"]),
                                "n": int(v["n"])} for k, v in last.items()},
        "msd_alpha": [{"drift": r.drift, "range": [r.lag_lo, r.lag_hi], "alpha": r.alpha, "alpha_err": r.alpha_err}
                      for r in t["msd_fits"].itertuples() if r.alpha == r.alpha],
        "windows": win, "alpha2": a2, "jumps": js, "jump_gamma_note": gnote,
        "phi": {"mean_over_taps": float(t["phi_tap"]["phi"].mean()) if len(cells) else None,
                "n_cells": int(len(cells))},
        "cage_break_rate": (float(cage_tap["n_broken"].sum() / cage_tap["n_beads"].sum())
                            if len(cage_tap) and cage_tap["n_beads"].sum() else None),
    }
    return t, _jsonable(summary), notes


def _write_table(df: pd.DataFrame, folder: Path, name: str) -> None:
    df = df.copy()
    for c in df.columns:        # parquet needs uniform column types
        if df[c].dtype == object:
            df[c] = df[c].astype(str)
    df.to_parquet(folder / f"{name}.parquet", index=False)
    df.to_csv(folder / f"{name}.csv", index=False)


def _md_table(df: pd.DataFrame, cols, fmt="{:.4g}", max_rows=12) -> str:
    if df is None or df.empty:
        return "_(empty)_\n"
    d = df[cols].head(max_rows)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in d.itertuples(index=False):
        cells = []
        for v in r:
            if isinstance(v, (float, np.floating)):
                cells.append("–" if not np.isfinite(v) else fmt.format(v))
            else:
                cells.append(str(v))
        lines.append("| " + " | ".join(cells) + " |")
    more = f"\n_({len(df) - max_rows} more rows in the table file)_" if len(df) > max_rows else ""
    return "\n".join(lines) + more + "\n"


def _report(exp: Experiment, cfg: AnalysisConfig, t: dict, s: dict, notes: list, figures: list, taplog,
            gal: pd.DataFrame | None, hashes: dict) -> str:
    D = s["diameter_um"]
    js = s["jumps"]
    L = [f"# tapjump analysis of `{exp.path}`", "",
         f"- generated: {datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds')} by tapjump "
         f"{_software()}",
         f"- input: {exp.kind} positions, {s['n_images']} images (taps {s['taps'][0]}..{s['taps'][1]}), "
         f"{s['n_particles']} particles, {s['n_positions']} positions",
         f"- images: `{exp.sequence_path}`" if exp.sequence_path else "- images: none (gallery without slices)",
         f"- accelerometer log: `{taplog}`" if taplog else "- accelerometer log: none",
         "- files read: " + ", ".join(f"`{k}` ({v[:19]}…)" for k, v in hashes.items()),
         f"- bead diameter D = {D:g} µm; layers of {cfg.layer_D:g} D from z = {s['z0_um']:.1f} µm",
         "- parameters (`analysis.json`):", "", "```json",
         re.sub(r"\[\s+([^\[\]]*?)\s+\]", lambda m: "[" + re.sub(r"\s+", " ", m.group(1)) + "]", cfg.to_json()),
         "```", ""]
    if notes:
        L += ["## What could not be computed", ""] + [f"- {n}" for n in notes] + [""]
    L += ["## Mean squared displacement", "",
          f"<Δr²(t)> over beads ({'from the first image, as in the paper' if cfg.msd_origin == 'start' else 'over all time origins (trackpy.emsd)'}),"
          " raw and with each layer's median step removed. Units D².", ""]
    if "msd.png" in figures:
        L += ["![MSD](msd.png)", ""]
    for k, v in s["msd_longest_lag"].items():
        L.append(f"- {k}: <Δr²> = {v['msd_D2']:.3g} D² at the longest lag, {v['lag']} taps ({v['n']} beads)")
    L += ["", _md_table(t["msd_fits"], ["drift", "lag_lo", "lag_hi", "n_lags", "alpha", "alpha_err", "note"]), ""]
    L += ["## Displacement distributions (van Hove)", "",
          "Per-tap displacements dx, dy, dz (images t-1 to t) in the early and late windows, with Gaussian fits of the "
          "core; alpha_2 = <dx⁴>/(3<dx²>²) - 1 (component) or 3<dr⁴>/(5<dr²>²) - 1 (vector, `r`), errors from a "
          "bootstrap over beads.", ""]
    if "vanhove.png" in figures:
        L += ["![van Hove](vanhove.png)", ""]
    vf = t["vanhove_fits"].assign(fit_sigma_D=lambda d: d["fit_sigma_um"] / D)
    L += [_md_table(vf, ["drift", "window", "tap_lo", "tap_hi", "component", "n", "fit_sigma_D", "alpha2",
                         "alpha2_err"], max_rows=16), ""]
    L += ["## Jumps", "", f"Catalogue: {js['source']}.", "",
          f"- {js['n_jumps']} ± {js['n_jumps_err']:.1f} jumps (Poisson), {js['rate']:.3g} per bead per tap"
          if js["n_taps"] else "- no displacement taps",
          f"- by the shared definition (>= {cfg.jump_D} D): {js['n_shared']} jumps; {js['n_ambiguous']} ambiguous "
          f"displacements ({cfg.ambiguous_D}-{cfg.jump_D} D)",
          f"- in the first {cfg.early_taps} taps: {js['n_early']} "
          + ("" if js["fraction_early"] is None else f"({100 * js['fraction_early']:.0f}% of the jumps)")
          + ("" if js["early_complete"] else " — the sequence does not cover all of these taps"),
          f"- mean length {js['mean_d_D']:.3f} D, downward: "
          + ("–" if js["downward_fraction"] is None else f"{100 * js['downward_fraction']:.0f}%")
          if js["n_jumps"] else "- no jump", ""]
    jd = t["jump_definitions"]
    if len(jd):
        L += [f"Every definition of a jump that images can measure (tapjump.jumpdefs; the simulator's region "
              f"definitions need a free surface the images do not show); early: taps 1-{cfg.early_taps}:", "",
              _md_table(jd, ["size", "direction", "count", "early", "early_share"]), ""]
    if s["jump_gamma_note"]:
        g = s["jump_gamma_note"]
        L += [f"Rate against Γ from {g['source']}: {g['n_excluded']} taps under lift-off (Γ <= {g['lift_off_gamma']:g})"
              f" excluded, {g['n_no_gamma']} taps without Γ.", "",
              _md_table(t["jump_gamma"], ["gamma_mean", "n_taps", "bead_taps", "n_jumps", "rate", "rate_err"]), ""]
    if "jumps.png" in figures:
        L += ["![jumps](jumps.png)", ""]
    L += [_md_table(t["jumps"], [c for c in ("tap", "particle", "x_um", "y_um", "z_um", "d_D", "dz_um", "ratio", "score")
                                 if c in t["jumps"].columns]), ""]
    L += ["## Jump gallery", ""]
    if gal is None or gal.empty:
        L += ["_(no jump to draw)_", ""]
    else:
        sheet = gal.attrs.get("contact_sheet")
        if sheet:
            L += [f"![contact sheet](gallery/{sheet})", ""]
        L += [f"- [tap {r.tap}, particle {r.particle}, {r.d_D:.3f} D](gallery/{r.png})" for r in gal.itertuples()]
        L += [""]
    L += ["## Voronoi packing fraction and cage breaks", "",
          "Interior cells only (bounded, every vertex inside the convex hull of the tap's centres"
          + (f", bead at least {cfg.edge_D:g} D inside it" if cfg.edge_D else "") + "); "
          f"neighbours: Delaunay edges < {cfg.neighbour_cut_D:g} D; a cage breaks when lost + gained >= "
          f"{cfg.cage_min_change}.", ""]
    if "voronoi.png" in figures:
        L += ["![Voronoi](voronoi.png)", ""]
    ph = s["phi"]
    L += [f"- Φ averaged over taps: {ph['mean_over_taps']:.4f} ({ph['n_cells']} cells)" if ph["mean_over_taps"]
          else "- no interior cell",
          f"- cage-break rate: {s['cage_break_rate']:.4g} per bead per tap" if s["cage_break_rate"] is not None
          else "- cage-break rate: needs two consecutive taps", "",
          _md_table(t["phi_layer"], ["layer", "n_cells", "phi", "phi_mean", "phi_err"]), ""]
    return "\n".join(L)


def analyze(path, out=None, *, config: AnalysisConfig | None = None, taplog=None, sequence=None,
            progress: bool = True, gallery: bool = True, overwrite: bool = False) -> AnalysisResult:
    """Analyse a tracked tap sequence: tables, figures, gallery and report in one folder.

    Parameters
    ----------
    path : path-like
        Output folder of ``tapjump track`` (or a simulation run directory, or a rendered sequence with
        ``truth.parquet``; see :func:`tapjump.analysis.load_experiment`).
    out : path-like, optional
        Output folder (default ``path/analysis``); written atomically.  It must
        be new, empty, or this command's earlier output (a folder with its
        ``tapjump.json`` manifest); never the input or a folder above it.
    config : AnalysisConfig, optional
        Parameters (saved as ``analysis.json``).
    taplog : path-like, optional
        Accelerometer CSV (:func:`tapjump.acquisition.taplog.read_taplog`) giving Gamma per tap.
    sequence : path-like, optional
        The images, when not where the tracker's ``run.json`` says.
    progress : bool
        Progress bars.
    gallery : bool
        Draw the jump gallery.
    overwrite : bool
        Replace this command's earlier output made from other inputs or settings
        (without it such a folder is refused, with the differences).

    Returns
    -------
    AnalysisResult

    Raises
    ------
    SequenceError
        Unreadable or incomplete inputs (the message names the file, the problem and the fix).
    ParameterError
        Bad parameters.
    """
    from tapjump.files import atomic_path
    from tapjump.outputs import claim_output, fingerprint, make_manifest, write_manifest

    cfg = config or AnalysisConfig()
    if not isinstance(cfg, AnalysisConfig):
        raise ParameterError(f"config must be an AnalysisConfig, not {type(cfg).__name__}")
    exp = load_experiment(path, diameter_um=cfg.diameter_um, sequence=sequence)
    path = Path(path)
    out = Path(out) if out is not None else (path / "analysis" if path.is_dir() else path.with_suffix("") .with_name(
        path.stem + "_analysis"))
    if taplog is not None and not Path(taplog).is_file():
        raise SequenceError(taplog, "the accelerometer log does not exist", "give the CSV written by the "
                            "accelerometer (time and acceleration columns) or leave --taplog out")
    inputs = {"files": {f.name: next(iter(fingerprint(f).values())) for f in exp.files},
              "taplog": None if taplog is None else next(iter(fingerprint(taplog).values())),
              "sequence": None if exp.sequence_path is None else str(Path(exp.sequence_path).resolve())}
    manifest = make_manifest("analyze", inputs, {"config": cfg.to_dict(), "gallery": bool(gallery)})
    manifest["paths"] = {"input": str(path.resolve())}
    claim_output(out, manifest, overwrite=overwrite, inputs=[path] + ([exp.sequence_path] if exp.sequence_path
                                                                       else []))
    tables, summary, notes = compute(exp, cfg, taplog=taplog, progress=progress)
    D = summary["diameter_um"]
    seq = None
    if exp.sequence_path is not None and gallery:
        try:
            seq = open_images(exp.sequence_path, exp.reading)
        except SequenceError as exc:
            notes.append(f"the images at {exp.sequence_path} cannot be read ({exc.problem}): gallery without slices")
    elif gallery and exp.missing_sequence:
        notes.append(f"the images named in run.json ({exp.missing_sequence}) are not there: the gallery shows "
                     "trajectories only (give the sequence with --seq)")
    elif gallery:
        notes.append("no images known for these positions: the gallery shows trajectories only")
    figures = []
    hashes = _hashes(exp.files + ([Path(taplog)] if taplog is not None else []))
    with atomic_path(out, overwrite=True) as tmp:   # claim_output has checked that out may be replaced
        tmp.mkdir(parents=True)
        for name, df in tables.items():
            _write_table(df, tmp, name)
        title = f"{exp.path.name} ({exp.kind})"
        plots.plot_msd(tables["msd"], tables["msd_fits"], tmp / "msd.png", title=f"MSD, {title}")
        plots.plot_vanhove(tables["vanhove"], tables["vanhove_fits"], tmp / "vanhove.png", diameter_um=D,
                           title=f"displacements per tap (per-layer drift removed), {title}")
        plots.plot_jumps(tables["jumps_per_tap"], tables["jump_lengths"], tables["jump_directions"],
                         tables["jump_gamma"] if summary["jump_gamma_note"] else None, summary["jump_gamma_note"],
                         tmp / "jumps.png", summary=summary["jumps"], title=f"jumps, {title}")
        plots.plot_voronoi(tables["phi_tap"], tables["phi_layer"], tables["cage_tap"], tmp / "voronoi.png",
                           diameter_um=D, z0_um=summary["z0_um"], layer_D=cfg.layer_D, title=f"Voronoi Φ, {title}")
        figures += ["msd.png", "vanhove.png", "jumps.png", "voronoi.png"]
        gal = None
        if gallery and len(tables["jumps"]):
            gal = draw_gallery(tables["jumps"], exp.positions, tmp / "gallery", seq=seq, diameter_um=D,
                               taps_around=cfg.gallery_taps, max_jumps=cfg.gallery_max, progress=progress)
            tables["gallery"] = gal
            _write_table(gal, tmp, "gallery")
        (tmp / "report.md").write_text(_report(exp, cfg, tables, summary, notes, figures, taplog, gal, hashes))
        side = {"software": {"name": "tapjump", "version": _software()}, "config": cfg.to_dict(),
                "input": {"path": str(exp.path), "kind": exp.kind, "hashes": hashes,
                          "sequence": None if exp.sequence_path is None else str(Path(exp.sequence_path).resolve()),
                          "taplog": None if taplog is None else str(taplog)},
                "units": {"length": "um", "msd_D2": "bead diameters squared", "lag": "taps"},
                "summary": summary, "notes": notes}
        (tmp / "analysis.json").write_text(json.dumps(_jsonable(side), indent=2))
        write_manifest(tmp, manifest)
    return AnalysisResult(out, tables, summary, notes, exp, cfg, figures)
