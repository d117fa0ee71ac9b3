"""Write tap sequences in the formats :func:`tapjump.acquisition.open_sequence` reads.

All writers stream (one tap in memory at a time) and are atomic: the output
is built under a temporary name beside its destination and renamed at the
end, so an error or an interruption never leaves a partial sequence behind.
"""

from __future__ import annotations

import itertools
import math
import os
from pathlib import Path
from typing import Iterable

import numpy as np

from tapjump.errors import SequenceError
from tapjump.files import atomic_path

from .metadata import SIDECAR_NAME, Container, write_sidecar

__all__ = ["write_sequence", "FORMATS"]

#: Output formats and their usual path endings.
FORMATS = {"tiff-folder": "", "zarr": ".zarr", "imagej": ".tif", "ome-tiff": ".ome.tif"}

_IMAGEJ_DTYPES = (np.uint8, np.uint16, np.float32)


def _check_vec(value, name, path, allow_nan_first=False):
    vals = tuple(float(v) for v in value)
    if len(vals) != 3:
        raise SequenceError(path, f"{name} must have 3 values, got {value!r}", f"give {name} as (z, y, x) values")
    for k, v in enumerate(vals):
        if math.isnan(v) and k == 0 and allow_nan_first:
            continue
        if not math.isfinite(v):
            raise SequenceError(path, f"{name}={value!r} holds a non-finite value", f"give finite {name}")
    return vals


def _sidecar_dict(taps, voxel_um, origin_um, diameter_um, container, gamma, provenance, z_floor_um):
    d = {
        "taps": [int(t) for t in taps],
        "voxel_um": [None if math.isnan(v) else v for v in voxel_um],
        "origin_um": list(origin_um),
        "z_direction": "up",
    }
    if diameter_um is not None:
        d["diameter_um"] = float(diameter_um)
    if container is not None:
        d["container"] = (container if isinstance(container, Container) else Container.from_dict(container, None)).to_dict()
    if gamma is not None:
        g = [None if (v is None or not math.isfinite(float(v))) else float(v) for v in gamma]
        if len(g) != len(d["taps"]):
            raise SequenceError(None, f"{len(g)} gamma values for {len(d['taps'])} taps", "give one gamma per tap")
        d["gamma"] = g
    if z_floor_um is not None:
        d["z_floor_um"] = float(z_floor_um)
    if provenance:
        d["provenance"] = provenance
    return d


def _checked_images(images: Iterable[np.ndarray], n: int, path):
    """Yield the images, checking that there are ``n`` of one shape and dtype."""
    first = None
    count = 0
    for img in images:
        img = np.asarray(img)
        if first is None:
            first = (img.shape, img.dtype)
            if img.ndim not in (2, 3) or img.size == 0:
                raise SequenceError(path, f"images must be non-empty (Z, Y, X) or (Y, X) arrays, got shape {img.shape}",
                                    "pass one 3D stack or 2D section per tap")
            if img.dtype.kind not in "uif":
                raise SequenceError(path, f"pixel type {img.dtype} cannot be written", "use integer or float images")
        elif (img.shape, img.dtype) != first:
            raise SequenceError(path, f"image {count} is {img.shape} {img.dtype}, image 0 is {first[0]} {first[1]}",
                                "all taps must share one shape and pixel type")
        if img.dtype.kind == "f" and not np.isfinite(img).all():
            raise SequenceError(path, f"image {count} holds NaN or infinite values", "replace them before writing")
        count += 1
        if count > n:
            raise SequenceError(path, f"more images than the {n} tap numbers given", "give one tap number per image")
        yield img
    if count != n:
        raise SequenceError(path, f"{count} images for {n} tap numbers", "give one tap number per image")


def _peek(images):
    it = iter(images)
    try:
        first = next(it)
    except StopIteration:
        raise SequenceError(None, "no images to write", "pass at least one image") from None
    first = np.asarray(first)
    return first, itertools.chain([first], it)


def write_sequence(path: str | os.PathLike, images: Iterable[np.ndarray], *, taps, voxel_um,
                   origin_um=(0.0, 0.0, 0.0), diameter_um: float | None = None, container=None, gamma=None,
                   provenance: dict | None = None, format: str = "tiff-folder", overwrite: bool = True,
                   compression: str | None = "zlib", chunk_mb: float = 4.0, z_floor_um: float | None = None) -> Path:
    """Write a tap sequence, one image per tap, atomically.

    Parameters
    ----------
    path : path-like
        Destination: a folder (``tiff-folder``), a ``.zarr`` store (``zarr``),
        or a file (``imagej``: ``.tif``; ``ome-tiff``: ``.ome.tif``).
    images : iterable of numpy.ndarray
        One (Z, Y, X) stack (z index 0 = lowest slice) or (Y, X) section per
        tap; a generator keeps one tap in memory at a time.
    taps : sequence of int
        Tap number of each image, strictly increasing.
    voxel_um : sequence of 3 float
        (dz, dy, dx) in micrometres; dz may be NaN for single sections.
    origin_um : sequence of 3 float
        (z, y, x) of the centre of voxel (0, 0, 0), micrometres.
    diameter_um : float, optional
        Bead diameter D, micrometres.
    container : dict or Container, optional
        ``{"kind": "cylinder", "diameter_um": ..., "axis_yx_um": [y, x]}``.
    gamma : sequence of float, optional
        Tap intensity Gamma per image.
    provenance : dict, optional
        JSON-able record of how the data were made.
    format : {"tiff-folder", "zarr", "imagej", "ome-tiff"}
        Output format.
    overwrite : bool
        Replace an existing output.
    compression : str or None
        TIFF compression (``"zlib"`` by default; None writes uncompressed,
        memory-mappable files). Zarr always uses Blosc/zstd.
    chunk_mb : float
        Target zarr chunk size in MiB (chunks never span two taps).
    z_floor_um : float, optional
        Height of the container floor in the image frame.

    Returns
    -------
    pathlib.Path
        The written path.
    """
    path = Path(path)
    if format not in FORMATS:
        raise SequenceError(path, f"unknown format {format!r}", f"use one of {sorted(FORMATS)}")
    taps = [int(t) for t in taps]
    if len(taps) == 0:
        raise SequenceError(path, "no tap numbers given", "pass taps=[...] with one number per image")
    if any(b <= a for a, b in zip(taps, taps[1:])):
        raise SequenceError(path, "tap numbers are not strictly increasing", "give each image its own, increasing tap number")
    voxel_um = _check_vec(voxel_um, "voxel_um", path, allow_nan_first=True)
    if any(v <= 0 for v in voxel_um if not math.isnan(v)):
        raise SequenceError(path, f"voxel_um={voxel_um} must be positive", "give (dz, dy, dx) in micrometres")
    origin_um = _check_vec(origin_um, "origin_um", path)
    side = _sidecar_dict(taps, voxel_um, origin_um, diameter_um, container, gamma, provenance, z_floor_um)
    first, images = _peek(images)
    if min(first.shape[-2:]) < 2:
        raise SequenceError(path, f"images of shape {first.shape} have fewer than 2 pixels along Y or X",
                            "write images at least 2 x 2 pixels wide (TIFF readers mistake 1-pixel axes for samples)")
    if first.ndim == 3 and first.shape[0] == 1:
        raise SequenceError(path, f"a one-slice stack {first.shape} is a single section in every format read back",
                            "pass (Y, X) images (e.g. image[0]) for single sections")
    if first.ndim == 3 and math.isnan(voxel_um[0]):
        raise SequenceError(path, "dz is NaN for 3D stacks", "give the focal step dz in voxel_um")
    images = _checked_images(images, len(taps), path)
    writer = {"tiff-folder": _write_tiff_folder, "zarr": _write_zarr,
              "imagej": _write_single_tiff, "ome-tiff": _write_single_tiff}[format]
    try:
        writer(path, images, first, side, format=format, overwrite=overwrite, compression=compression,
               chunk_mb=chunk_mb)
    except FileExistsError as exc:
        raise SequenceError(path, "the output exists", "pass overwrite=True or choose another path") from exc
    return path


def _imagej_kwargs(first, side):
    dz, dy, dx = (math.nan if v is None else v for v in side["voxel_um"])
    md = {"axes": "ZYX" if first.ndim == 3 else "YX", "unit": "um"}
    if first.ndim == 3:
        md["spacing"] = dz
    return dict(imagej=True, resolution=(1.0 / dx, 1.0 / dy), metadata=md)


def _write_tiff_folder(path, images, first, side, *, format, overwrite, compression, chunk_mb):
    import tifffile

    width = max(5, len(str(max(side["taps"]))))
    ij = first.dtype in _IMAGEJ_DTYPES
    with atomic_path(path, overwrite=overwrite) as tmp:
        tmp.mkdir()
        for tap, img in zip(side["taps"], images):
            f = tmp / f"tap_{tap:0{width}d}.tif"
            if ij:
                tifffile.imwrite(f, img, compression=compression, **_imagej_kwargs(first, side))
            else:
                tifffile.imwrite(f, img, compression=compression, photometric="minisblack",
                                 metadata={"axes": "ZYX" if img.ndim == 3 else "YX"})
        write_sidecar(tmp / SIDECAR_NAME, side)


def _write_single_tiff(path, images, first, side, *, format, overwrite, compression, chunk_mb):
    import tifffile

    n = len(side["taps"])
    shape = (n,) + first.shape
    dz, dy, dx = (math.nan if v is None else v for v in side["voxel_um"])
    axes = "TZYX" if first.ndim == 3 else "TYX"

    def planes():
        for img in images:
            if img.ndim == 3:
                yield from img
            else:
                yield img

    stem = path.name
    for suffix in (".ome.tiff", ".ome.tif", ".tiff", ".tif"):
        if stem.lower().endswith(suffix):
            stem = stem[: -len(suffix)]
            break
    side_path = path.with_name(stem + ".sequence.json")
    with atomic_path(path, overwrite=overwrite) as tmp, atomic_path(side_path, overwrite=True) as tmp_side:
        if format == "imagej":
            if first.dtype not in _IMAGEJ_DTYPES:
                raise SequenceError(path, f"ImageJ hyperstacks cannot hold {first.dtype} pixels",
                                    "write uint8, uint16 or float32 images, or use format='ome-tiff' or 'zarr'")
            md = {"axes": axes, "unit": "um"}
            if first.ndim == 3:
                md["spacing"] = dz
            tifffile.imwrite(tmp, planes(), shape=shape, dtype=first.dtype, imagej=True,
                             resolution=(1.0 / dx, 1.0 / dy), metadata=md, compression=compression)
        else:
            md = {"axes": axes, "PhysicalSizeX": dx, "PhysicalSizeY": dy,
                  "PhysicalSizeXUnit": "µm", "PhysicalSizeYUnit": "µm"}
            if first.ndim == 3:
                md.update(PhysicalSizeZ=dz, PhysicalSizeZUnit="µm")
            tifffile.imwrite(tmp, planes(), shape=shape, dtype=first.dtype, ome=True, metadata=md,
                             photometric="minisblack",
                             compression=compression, bigtiff=int(np.prod(shape)) * first.dtype.itemsize > 2**31)
        write_sidecar(tmp_side, side)


def zarr_chunks(shape, itemsize, chunk_mb):
    """Chunk shape (1, zc, Y, X) or (1, yc, X) of at most ``chunk_mb`` MiB, never spanning two taps."""
    target = max(1, int(chunk_mb * 2**20 / itemsize))
    if len(shape) == 3:
        z, y, x = shape
        zc = max(1, min(z, target // (y * x)))
        if zc == 1 and y * x > target:
            return (1, 1, max(1, min(y, target // x)), x)
        return (1, zc, y, x)
    y, x = shape
    return (1, max(1, min(y, target // x)), x)


def _write_zarr(path, images, first, side, *, format, overwrite, compression, chunk_mb):
    import zarr
    from zarr.codecs import BloscCodec

    n = len(side["taps"])
    shape = (n,) + first.shape
    dz, dy, dx = (math.nan if v is None else v for v in side["voxel_um"])
    oz, oy, ox = side["origin_um"]
    if first.ndim == 3:
        axes = [{"name": "t", "type": "time"}] + [{"name": a, "type": "space", "unit": "micrometer"} for a in "zyx"]
        scale, trans, names = [1.0, dz, dy, dx], [0.0, oz, oy, ox], ("t", "z", "y", "x")
    else:
        axes = [{"name": "t", "type": "time"}] + [{"name": a, "type": "space", "unit": "micrometer"} for a in "yx"]
        scale, trans, names = [1.0, dy, dx], [0.0, oy, ox], ("t", "y", "x")
    chunks = zarr_chunks(first.shape, first.dtype.itemsize, chunk_mb)
    with atomic_path(path, overwrite=overwrite) as tmp:
        root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        root.attrs["ome"] = {"version": "0.5", "multiscales": [{
            "name": path.stem, "axes": axes,
            "datasets": [{"path": "0", "coordinateTransformations": [
                {"type": "scale", "scale": scale}, {"type": "translation", "translation": trans}]}],
        }]}
        tj = dict(side)
        if first.ndim == 2 and math.isnan(dz):
            tj["voxel_um"] = [None, dy, dx]
        root.attrs["tapjump"] = tj
        arr = root.create_array("0", shape=shape, chunks=chunks, dtype=first.dtype, dimension_names=names,
                                compressors=BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle"),
                                fill_value=0, config={"write_empty_chunks": True})
        for t, img in enumerate(images):
            arr[t] = img
