"""Subcommands of the analysis: ``analyze`` and ``view`` (imports only argparse at module level)."""

from __future__ import annotations

import json


def _analyze(args) -> int:
    from .config import AnalysisConfig
    from .report import analyze

    over = {}
    for item in args.set or []:
        key, _, value = item.partition("=")
        try:
            over[key.strip()] = json.loads(value)
        except ValueError:
            over[key.strip()] = value
    if args.diameter_um is not None:
        over["diameter_um"] = args.diameter_um
    base = AnalysisConfig().to_dict()
    base.update(over)
    cfg = AnalysisConfig.from_dict(base)
    res = analyze(args.dir, args.out, config=cfg, taplog=args.taplog, sequence=args.seq, progress=not args.quiet,
                  gallery=not args.no_gallery, overwrite=args.overwrite)
    s = res.summary
    print(f"{s['n_images']} images, {s['n_particles']} beads; {s['jumps']['n_jumps']} jumps "
          f"({s['jumps']['source'].split(' (')[0]})")
    for n in res.notes:
        print(f"note: {n}")
    print(f"wrote {res.out}/report.md with its tables and figures")
    return 0


def _view(args) -> int:
    from .napari_plugin import view

    view(args.dir, sequence=args.seq)
    return 0


def _export(args) -> int:
    from pathlib import Path

    from tapjump.errors import ParameterError
    from tapjump.outputs import OutputError, refuse_input_as_output

    from .io import load_experiment
    from .trackmate import GENERATOR, write_trackmate

    if not args.trackmate and not args.csv:
        raise ParameterError("tapjump export: give --trackmate FILE.xml and/or --csv FILE.csv")
    exp = load_experiment(args.dir)
    for target in (args.trackmate, args.csv):
        if target is None:
            continue
        t = Path(target)
        refuse_input_as_output(t, [exp.path] + list(exp.files), option="the export", command="export")
        if t.exists():
            ours = t.is_file() and target == args.trackmate and GENERATOR in t.read_bytes()[:400].decode("utf-8",
                                                                                                         "replace")
            if not (args.overwrite and ours):
                raise OutputError(t, "exists" + ("" if ours else " and was not written by tapjump export"),
                                  "choose a new file name" + (" or pass --overwrite" if ours else ""))
    pos = exp.positions
    if args.trackmate:
        meta = exp.meta.get("input") or {}
        write_trackmate(pos, args.trackmate, diameter_um=exp.diameter_um, voxel_um=meta.get("voxel_um"),
                        shape=meta.get("shape"), image_path=exp.sequence_path)
        print(f"wrote {args.trackmate}: {len(pos)} spots, {pos['particle'].nunique()} tracks (Fiji: Plugins > "
              "Tracking > Load a TrackMate file)")
    if args.csv:
        from tapjump.files import atomic_path

        cols = [c for c in ("frame", "tap", "particle", "x", "y", "z", "x_um", "y_um", "z_um", "r_um")
                if c in pos.columns]
        with atomic_path(args.csv) as tmp:
            pos[cols + [c for c in pos.columns if c not in cols]].to_csv(tmp, index=False)
        print(f"wrote {args.csv}: the trackpy-shaped table ({len(pos)} rows)")
    return 0


def register(sub) -> None:
    p = sub.add_parser("analyze", help="physics of a tracked sequence: MSD, van Hove, jumps, Voronoi, gallery, report",
                       description="Compute the MSD (raw and per-layer drift removed), the displacement distributions "
                                   "with alpha_2, the jump statistics (against Gamma with --taplog), the Voronoi packing "
                                   "fraction and cage breaks, a gallery of every jump and one report, from the output "
                                   "of `tapjump track` (or a simulation run, or a rendered sequence's truth).")
    p.add_argument("dir", help="output folder of tapjump track (or a simulation run / rendered sequence folder)")
    p.add_argument("--out", help="output folder, new or empty (default DIR/analysis); never DIR itself")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier `tapjump analyze` output in --out made from other inputs or settings")
    p.add_argument("--taplog", help="accelerometer log (CSV): Gamma per tap for the jump rate")
    p.add_argument("--seq", help="the image sequence, when not where DIR/run.json says")
    p.add_argument("--diameter-um", type=float, help="bead diameter D in µm (default from run.json, else 600)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="analysis parameter (AnalysisConfig field), e.g. --set layer_D=2 --set 'fit_ranges=[[1,5]]'")
    p.add_argument("--no-gallery", action="store_true", help="skip the jump gallery")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_analyze)

    e = sub.add_parser("export", help="the tracks for other programs: TrackMate XML (Fiji), trackpy-shaped CSV",
                       description="Write a tracked folder's beads and links as a TrackMate XML file that Fiji's "
                                   "TrackMate opens, and/or as one CSV table in trackpy's shape.")
    e.add_argument("dir", help="output folder of tapjump track (or a simulation run / rendered sequence folder)")
    e.add_argument("--trackmate", metavar="FILE.xml", help="TrackMate XML file to write")
    e.add_argument("--csv", metavar="FILE.csv", help="CSV file to write (frame, tap, particle, x, y, z, x_um, ...)")
    e.add_argument("--overwrite", action="store_true", help="replace a TrackMate file tapjump export wrote")
    e.set_defaults(func=_export)

    v = sub.add_parser("view", help="open the stacks with beads, tracks and jumps in napari (optional extra)")
    v.add_argument("dir", help="output folder of tapjump track")
    v.add_argument("--seq", help="the image sequence, when not where DIR/run.json says")
    v.set_defaults(func=_view)
