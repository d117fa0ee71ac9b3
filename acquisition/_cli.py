"""Subcommands of the acquisition stage: ``convert``."""

from __future__ import annotations

import argparse
import math


def parse_voxel(text: str):
    """``"dz,dy,dx"`` in micrometres -> tuple of 3 floats (argparse type)."""
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--voxel-um {text!r}: give three numbers dz,dy,dx in micrometres") from None
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"--voxel-um {text!r}: give three numbers dz,dy,dx in micrometres")
    if not all(math.isfinite(v) and v > 0 for v in vals[1:]) or not (math.isnan(vals[0]) or
                                                                    (math.isfinite(vals[0]) and vals[0] > 0)):
        raise argparse.ArgumentTypeError(f"--voxel-um {text!r}: voxel sizes must be positive numbers of "
                                         "micrometres, e.g. 24,12,12 (dz may be nan for single sections)")
    return vals


def add_sequence_options(p: argparse.ArgumentParser) -> None:
    """Options every command that opens a sequence shares."""
    p.add_argument("--voxel-um", type=parse_voxel, metavar="DZ,DY,DX",
                   help="voxel size in micrometres (overrides sequence.json and the file's metadata)")
    p.add_argument("--diameter-um", type=float, metavar="D", help="bead diameter in micrometres")
    p.add_argument("--channel", type=int, help="channel to read from multi-channel files")
    p.add_argument("--axes", help="axis letters of the stored data, e.g. TZYX, if the file's metadata lack them")


def sequence_kwargs(args) -> dict:
    return {"voxel_um": args.voxel_um, "diameter_um": args.diameter_um, "channel": args.channel, "axes": args.axes}


def _convert(args) -> int:
    from .convert import convert

    out = convert(args.src, args.dst, format=args.to, overwrite=args.overwrite, progress=not args.quiet,
                  **sequence_kwargs(args))
    print(f"wrote {out}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("convert", help="convert a tap sequence between TIFF folder, ImageJ/OME-TIFF and zarr",
                       description="Read a sequence in any supported format and write it in another "
                                   "(format from the output's ending: .zarr, .ome.tif, .tif, or a folder).")
    p.add_argument("src", help="input: folder of per-tap TIFFs, .tif/.ome.tif, .zarr, .lif or .czi")
    p.add_argument("dst", help="output path")
    p.add_argument("--to", choices=["tiff-folder", "zarr", "imagej", "ome-tiff"], help="output format")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    add_sequence_options(p)
    p.set_defaults(func=_convert)
