"""Subcommands of the tracker: ``track`` and ``jumps``."""

from __future__ import annotations

import argparse



def _track(args) -> int:
    from tapjump.acquisition import open_sequence

    from .config import TrackConfig, preset_changes
    from .pipeline import track

    seq = open_sequence(args.seq, voxel_um=args.voxel_um, diameter_um=args.diameter_um, channel=args.channel,
                        axes=args.axes)
    psf = tuple(args.psf_um) if args.psf_um else None
    preset = preset_changes(fast=args.fast, fit_bin=args.fit_bin)
    cfg = TrackConfig(diameter_um=args.diameter_um, workers=args.workers, psf_sigma_um=psf,
                      warm_start=not args.cold, stride=args.stride, z_floor_um=args.floor_um, **preset)
    res = track(seq, args.out, config=cfg, progress=not args.quiet, scheduler=args.scheduler, csv=args.csv,
                overwrite=args.overwrite)
    for d in res.run.get("diagnoses", []):
        kind = "warning" if ("no contrast" in d or "saturated" in d) else "note"
        print(f"tapjump track: {kind}: {d}")
    if args.plot and len(res.positions):
        from .plots import overlay_slices

        t0 = int(res.positions.tap.min())
        png = overlay_slices(seq[seq.index_of(t0)], res.positions[res.positions.tap == t0], voxel_um=seq.voxel_um,
                             origin_um=seq.origin_um, path=res.out / "detections.png",
                             title=f"{seq.path.name}, tap {t0}: tapjump detections")
        print(f"drew the detections of tap {t0} over its slices: {png}")
    s = res.run["summary"]
    print(f"{s['n_positions']} positions of {s['n_particles']} beads over {len(seq)} taps; {s['n_jumps']} jumps"
          + (f" ({s['empty_catalogue_reason']})" if s["empty_catalogue_reason"] else ""))
    print(f"wrote {res.out}/positions.parquet, jumps.parquet, run.json")
    if s.get("compile_seconds", 0) >= 0.5:
        print(f"{s['compile_seconds']:.0f} s of the {s['seconds']:.0f} s went to compiling numba kernels; they are "
              "cached now, and later runs skip it")
    return 0


def _jumps(args) -> int:
    from .pipeline import rerun_jumps

    j = rerun_jumps(args.dir, args.out, jump_ratio=args.ratio, jump_min_D=args.threshold, cage_min_change=args.cage,
                    overwrite=args.overwrite)
    print(f"{len(j)} jumps; wrote {args.out}/jumps.parquet, jumps.csv, jumps.json ({args.dir} is unchanged)")
    return 0


def _numbers(n, cast, what, auto=False, wrap=list):
    def parse(text):
        if auto and text.strip().lower() == "auto":
            return "auto"
        try:
            vals = [cast(v) for v in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: give {n} comma-separated {what}") from None
        if len(vals) != n:
            raise argparse.ArgumentTypeError(f"{text!r}: give {n} comma-separated {what}")
        return wrap(vals)

    return parse


def _ints(n, auto=False):
    return _numbers(n, int, "whole numbers", auto, tuple)


def _floats(n):
    return _numbers(n, float, "numbers")


def register(sub) -> None:
    from tapjump.acquisition._cli import add_sequence_options

    p = sub.add_parser("track", help="track beads in a tap sequence: positions and jump catalogue",
                       description="Find every bead in every tap (dark circles -> height from apparent radius -> "
                                   "3D refinement), link them across taps and catalogue the jumps.")
    p.add_argument("seq", help="the sequence: folder of per-tap TIFFs, .tif/.ome.tif, .zarr")
    p.add_argument("--out", required=True,
                   help="output folder, new or empty (rerun with the same images and settings to resume; "
                        "finished taps are kept)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier `tapjump track` output in --out made from other images or settings")
    add_sequence_options(p)
    p.add_argument("--workers", type=int, default=1, help="parallel dask worker processes (default 1)")
    p.add_argument("--scheduler", help="address of a running dask scheduler (e.g. tcp://host:8786; the taps are split into "
                        "max(--workers, 2) blocks, each starting cold), or 'synchronous' to run those blocks "
                        "one after another in this process")
    p.add_argument("--psf-um", type=_floats(2), metavar="SZ,SXY",
                   help="Gaussian PSF widths sigma_z,sigma_xy in µm (default: fitted on the first tap)")
    p.add_argument("--cold", action="store_true", help="no warm start: detect every tap from scratch")
    p.add_argument("--stride", type=int, default=1, metavar="S",
                   help="refine on every S-th row and column (~S^2 faster refinement, errors ~S times larger; "
                        "default 1)")
    p.add_argument("--fast", action="store_true",
                   help="the fast preset (tapjump.tracking.config.FAST): fits on block means of R/6 whatever the "
                        "PSF (2,4,4 for 600 um beads on 24x12x12 um voxels), 2 cold sweeps, 1 warm sweep, no "
                        "settling; ~2x faster than the defaults, errors ~2x theirs, sigmas too small")
    p.add_argument("--fit-bin", type=_ints(3, auto=True), metavar="BZ,BY,BX",
                   help="refine on block means of BZ x BY x BX voxels; 1,1,1: every voxel; default 'auto': blocks "
                        "of at most R/6 and two PSF widths per axis (2,2,2 for 600 um beads on 24x12x12 um voxels "
                        "with a 24/12 um PSF), chosen on the first tap and recorded in run.json")
    p.add_argument("--floor-um", type=float, metavar="Z",
                   help="single sections: height of the container floor in the image frame, µm (no bead centre "
                        "lies below Z + R, which decides the side of the deep beads); default: the sequence's "
                        "z_floor_um, else unused")
    p.add_argument("--csv", action="store_true", help="also write positions.csv")
    p.add_argument("--plot", action="store_true", help="draw the first tap's detections over its slices (detections.png)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_track)

    j = sub.add_parser("jumps", help="re-run the jump stage of a tracked folder with other thresholds")
    j.add_argument("dir", help="output folder of tapjump track (only read)")
    j.add_argument("--out", required=True, help="new folder for the re-run catalogue (jumps.parquet, jumps.csv, "
                                                "jumps.json)")
    j.add_argument("--overwrite", action="store_true", help="replace this command's earlier output in --out")
    j.add_argument("--threshold", type=float, help="absolute displacement floor in D (default: as tracked)")
    j.add_argument("--ratio", type=float, help="displacement over layer mean (default: as tracked)")
    j.add_argument("--cage", type=int, help="neighbours lost+gained that break a cage (default: as tracked)")
    j.set_defaults(func=_jumps)
