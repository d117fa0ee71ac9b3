"""Convert tap sequences between formats, preserving pixels and metadata."""

from __future__ import annotations

import math
import os
from pathlib import Path

from .io import open_sequence
from .writers import FORMATS, write_sequence

__all__ = ["convert", "guess_format"]


def guess_format(path: str | os.PathLike) -> str:
    """Output format from a path's ending: ``.zarr``, ``.ome.tif``, ``.tif`` or a folder."""
    name = Path(path).name.lower()
    if name.endswith(".zarr"):
        return "zarr"
    if name.endswith((".ome.tif", ".ome.tiff")):
        return "ome-tiff"
    if name.endswith((".tif", ".tiff")):
        return "imagej"
    return "tiff-folder"


def convert(src, dst, *, format: str | None = None, overwrite: bool = False, progress: bool = True,
            **open_kwargs) -> Path:
    """Read a sequence in any supported format and write it in another.

    Parameters
    ----------
    src, dst : path-like
        Input sequence and output path.
    format : str, optional
        One of :data:`tapjump.acquisition.FORMATS`; guessed from ``dst`` if omitted.
    overwrite : bool
        Replace an earlier output of this command at ``dst`` (a folder or
        store with its ``tapjump.json`` manifest, or a file whose
        ``.sequence.json`` records the conversion); nothing else is ever
        replaced.
    progress : bool
        Show a progress bar (one step per tap).
    **open_kwargs
        Passed to :func:`open_sequence` (``voxel_um``, ``channel``, ...).

    Returns
    -------
    pathlib.Path
        ``dst``.
    """
    from tapjump.errors import SequenceError
    from tapjump.outputs import (
        OutputError,
        claim_output,
        fingerprint,
        make_manifest,
        refuse_input_as_output,
        write_manifest,
    )

    seq = open_sequence(src, **open_kwargs)
    fmt = format or guess_format(dst)
    if fmt not in FORMATS:
        raise SequenceError(dst, f"unknown output format {fmt!r}", f"use one of {sorted(FORMATS)}")
    dst = Path(dst)
    manifest = make_manifest("convert", {"files": fingerprint(src), "reading": seq.meta.reading},
                             {"format": fmt})
    if fmt in ("tiff-folder", "zarr"):
        claim_output(dst, manifest, overwrite=overwrite, inputs=[src], option="the output")
    else:
        refuse_input_as_output(dst, [src], option="the output", command="convert")
        if dst.exists() and overwrite and not _own_single_file(dst):
            raise OutputError(dst, "the output file exists and was not written by tapjump convert (no "
                              f"{_side_name(dst)} beside it recording a conversion)",
                              "choose a new output path; tapjump never replaces files it did not make")
    images = iter(seq)
    if progress:
        from tqdm.auto import tqdm

        images = tqdm(images, total=len(seq), unit="tap", desc=f"convert -> {Path(dst).name}")
    m = seq.meta
    provenance = dict(m.provenance)
    provenance["converted_from"] = {"path": str(src), "format": m.source}
    provenance.pop("sidecar", None)
    provenance.pop("path", None)
    out = write_sequence(
        dst, images, taps=seq.taps, voxel_um=m.voxel_um, origin_um=m.origin_um, diameter_um=m.diameter_um,
        container=m.container, gamma=None if m.gamma is None else [None if math.isnan(g) else g for g in m.gamma],
        provenance=provenance, format=fmt, overwrite=overwrite, z_floor_um=m.z_floor_um,
    )
    if fmt in ("tiff-folder", "zarr"):
        write_manifest(out, manifest)
    return out


def _side_name(path: Path) -> str:
    name = path.name
    for suffix in (".ome.tiff", ".ome.tif", ".tiff", ".tif"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)] + ".sequence.json"
    return path.stem + ".sequence.json"


def _own_single_file(path: Path) -> bool:
    """True where ``path`` is a single-file sequence tapjump convert wrote (its sidecar records the conversion)."""
    import json

    try:
        side = json.loads((path.with_name(_side_name(path))).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(side, dict) and "converted_from" in (side.get("provenance") or {})
