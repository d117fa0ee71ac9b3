"""``tapjump render``: synthetic confocal sequences with ground truth (stdlib imports only here)."""

from __future__ import annotations

import argparse
import json

from tapjump.acquisition._cli import parse_voxel

__all__ = ["register", "add_arguments", "run"]




def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``tapjump render`` (shared with scripts that embed it)."""
    p.add_argument("source", help="simulation run directory (positions.zarr) or positions table (.parquet/.csv "
                                  "with tap, particle, x_um, y_um, z_um[, r_um])")
    p.add_argument("--out", required=True, help="output sequence directory (TIFFs, sequence.json, truth.parquet)")
    p.add_argument("--preset", default="realistic",
                   help="ideal, realistic, lowsnr, section, or a saved parameter JSON file (default realistic)")
    p.add_argument("--set", metavar="NAME=VALUE", action="append", default=[],
                   help="override one render parameter, value in JSON (e.g. --set photons=50 "
                        "--set voxel_um=[12,6,6]); repeatable")
    p.add_argument("--taps", help="taps to render: a:b (half-open), a:b:step or a list 3,5,9 (default all stored)")
    p.add_argument("--around-jumps", type=int, metavar="K",
                   help="place the container and pick the taps so that at least K recorded jumps are imaged")
    p.add_argument("--min-taps", type=int, metavar="M",
                   help="with --around-jumps: widen the tap range to at least M images")
    p.add_argument("--diameter-um", type=float, help="bead diameter D in um (default the preset's, 600)")
    p.add_argument("--voxel-um", type=parse_voxel, metavar="DZ,DY,DX",
                   help="voxel size in um, written as for tapjump track and convert (e.g. 24,12,12)")
    p.add_argument("--x-um", type=float, nargs=2, metavar=("LO", "HI"), help="window x range in um")
    p.add_argument("--y-um", type=float, nargs=2, metavar=("LO", "HI"), help="window y range in um")
    p.add_argument("--z-um", type=float, nargs=2, metavar=("LO", "HI"), help="window z range in um")
    p.add_argument("--section-z-um", type=float, help="render one horizontal section per tap at this height (um)")
    p.add_argument("--seed", type=int, help="noise seed")
    p.add_argument("--format", default="tiff-folder", choices=("tiff-folder", "zarr"), help="output format")
    p.add_argument("--compression", default="none", choices=("zlib", "none"),
                   help="TIFF compression (default none: noisy 16-bit stacks shrink little and zlib costs "
                        "several seconds per 32 M-voxel tap)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier `tapjump render` output in --out made from other inputs or parameters")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def _overrides(args) -> dict:
    from tapjump.errors import ParameterError

    kw = {}
    for item in args.set:
        name, sep, value = item.partition("=")
        if not sep:
            raise ParameterError(f"--set {item!r}: write NAME=VALUE, e.g. --set photons=50")
        try:
            kw[name.strip()] = json.loads(value)
        except ValueError:
            kw[name.strip()] = value  # bare strings such as dtype=uint8
    for name, value in (("diameter_um", args.diameter_um), ("voxel_um", args.voxel_um),
                        ("section_z_um", args.section_z_um), ("seed", args.seed)):
        if value is not None:
            kw[name] = value
    return kw


def run(args) -> int:
    """Run ``tapjump render``; returns the exit code."""
    import time

    from tapjump.errors import ParameterError
    from tapjump.simulation.render import (
        RenderParams,
        Window,
        default_window,
        load_positions,
        parse_taps,
        render_sequence,
    )

    params = RenderParams.preset(args.preset, **_overrides(args))
    source = load_positions(args.source, diameter_um=params.diameter_um)
    taps = parse_taps(args.taps, source.taps) if args.taps else None
    window = None
    if args.x_um or args.y_um or args.z_um:
        base = default_window(source, taps or [int(t) for t in source.taps[:1]], params)
        window = Window(tuple(args.x_um or base.x_um), tuple(args.y_um or base.y_um), tuple(args.z_um or base.z_um))
    t0 = time.perf_counter()

    bar = None

    def progress(i, n):
        nonlocal bar
        if args.quiet:
            return
        if bar is None:
            from tqdm.auto import tqdm

            bar = tqdm(total=n, unit="image", desc="render")
        bar.update(1)

    if args.min_taps is not None and args.around_jumps is None:
        raise ParameterError("--min-taps widens an --around-jumps range; give --around-jumps K too "
                             "(or an explicit --taps range)")
    try:
        out = render_sequence(source, args.out, params=params, window=window, taps=taps,
                              around_jumps=args.around_jumps, min_taps=args.min_taps, format=args.format,
                              compression=None if args.compression == "none" else args.compression,
                              overwrite=args.overwrite, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    import pandas as pd

    truth = pd.read_parquet(out / "truth.parquet")
    n_img = truth["tap"].nunique()
    print(f"tapjump render: wrote {out} ({params.name}, {len(truth)} truth rows over {n_img} taps, "
          f"{int(truth['jumped'].sum())} jumps) in {time.perf_counter() - t0:.1f} s")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``render`` subcommand to the ``tapjump`` parser."""
    p = sub.add_parser("render", help="render synthetic confocal stacks or sections with exact ground truth",
                       description="Image a simulated packing (or any positions table) the way the paper's "
                                   "confocal microscope does, and write a sequence that open_sequence reads, "
                                   "plus truth.parquet and render.json (every parameter).")
    add_arguments(p)
    p.set_defaults(func=run)
