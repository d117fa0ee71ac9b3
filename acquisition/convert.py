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
        Replace an existing ``dst``.
    progress : bool
        Show a progress bar (one step per tap).
    **open_kwargs
        Passed to :func:`open_sequence` (``voxel_um``, ``channel``, ...).

    Returns
    -------
    pathlib.Path
        ``dst``.
    """
    seq = open_sequence(src, **open_kwargs)
    fmt = format or guess_format(dst)
    if fmt not in FORMATS:
        from tapjump.errors import SequenceError

        raise SequenceError(dst, f"unknown output format {fmt!r}", f"use one of {sorted(FORMATS)}")
    images = iter(seq)
    if progress:
        from tqdm.auto import tqdm

        images = tqdm(images, total=len(seq), unit="tap", desc=f"convert -> {Path(dst).name}")
    m = seq.meta
    provenance = dict(m.provenance)
    provenance["converted_from"] = {"path": str(src), "format": m.source}
    provenance.pop("sidecar", None)
    provenance.pop("path", None)
    return write_sequence(
        dst, images, taps=seq.taps, voxel_um=m.voxel_um, origin_um=m.origin_um, diameter_um=m.diameter_um,
        container=m.container, gamma=None if m.gamma is None else [None if math.isnan(g) else g for g in m.gamma],
        provenance=provenance, format=fmt, overwrite=overwrite, z_floor_um=m.z_floor_um,
    )
