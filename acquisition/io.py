"""Open confocal tap sequences: :func:`open_sequence`."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from tapjump.errors import SequenceError, note

from . import _tiff, _zarr
from ._vendor import open_vendor
from .metadata import SIDECAR_NAME, Container, SequenceMeta, read_sidecar
from .sequence import TapSequence, report_gaps

__all__ = ["open_sequence"]

_VOXEL_FIX = ("pass voxel_um=(dz, dy, dx) in micrometres (command line: --voxel-um dz,dy,dx), "
              "or write \"voxel_um\": [dz, dy, dx] in sequence.json beside the data")


def _sidecar_for(path: Path) -> Path | None:
    candidates = []
    if path.is_dir():
        candidates.append(path / SIDECAR_NAME)
        candidates.append(path.with_name(path.name + ".sequence.json"))
    else:
        stem = path.name
        for suffix in (".ome.tiff", ".ome.tif", ".tiff", ".tif", ".lif", ".czi"):
            if stem.lower().endswith(suffix):
                stem = stem[: -len(suffix)]
                break
        candidates.append(path.with_name(stem + ".sequence.json"))
        candidates.append(path.parent / SIDECAR_NAME)
    for c in candidates:
        if c.is_file():
            return c
    return None


def _vec3(value, name):
    try:
        vals = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise SequenceError(None, f"{name}={value!r} is not three numbers", f"give {name} as (dz, dy, dx) in micrometres") from None
    if len(vals) != 3:
        raise SequenceError(None, f"{name}={value!r} has {len(vals)} values, not 3", f"give {name} as (dz, dy, dx)")
    return vals


def _as_given(vec):
    """A vector option as the caller gave it, JSON-ready (the checks come later, with their messages)."""
    if vec is None:
        return None
    try:
        return [float(v) for v in vec]
    except (TypeError, ValueError):
        return repr(vec)


def open_sequence(path: str | os.PathLike, *, voxel_um=None, diameter_um: float | None = None,
                  channel: int | None = None, origin_um=None, z_scale: float | None = None,
                  axes: str | None = None) -> TapSequence:
    """Open a confocal tap sequence lazily.

    Parameters
    ----------
    path : path-like
        One of: a folder of per-tap TIFF files (tap number from the file name;
        other files ignored); one multi-dimensional TIFF (ImageJ hyperstack or
        OME-TIFF with axes T,Z,Y,X or T,Y,X, optional C); a zarr array or
        OME-Zarr image with a T axis; Leica ``.lif`` / Zeiss ``.czi`` through the
        optional ``vendor`` extra.
    voxel_um : sequence of 3 float, optional
        (dz, dy, dx) in micrometres; overrides the sidecar and the file.  For
        single sections dz may be NaN.
    diameter_um : float, optional
        Bead diameter D in micrometres; overrides the sidecar.
    channel : int, optional
        Channel to read; required when the file has several channels.
    origin_um : sequence of 3 float, optional
        (z, y, x) of the centre of voxel (0, 0, 0) in micrometres.
    z_scale : float, optional
        Actual over nominal focal step; multiplies dz (default: sidecar, else 1).
    axes : str, optional
        Axis letters of the stored array (e.g. ``"TZYX"``), for files whose
        metadata lack or misstate them.

    Returns
    -------
    TapSequence
        Images come out z-up: index 0 is the lowest slice.

    Raises
    ------
    SequenceError
        For anything that cannot be read as a sequence: the message names the
        file, the problem and the fix.
    """
    path = Path(path)
    if not path.exists():
        raise SequenceError(path, "no such file or folder", "check the path")
    given = {"voxel_um": _as_given(voxel_um), "axes": axes, "channel": channel, "diameter_um": diameter_um,
             "origin_um": _as_given(origin_um), "z_scale": z_scale}   # checked below, recorded as given
    side_path = _sidecar_for(path)
    side = read_sidecar(side_path) if side_path else {}
    if axes is not None and not isinstance(axes, str):
        raise SequenceError(path, f"axes={axes!r} is not a string", "give axes as letters, e.g. axes='TZYX'")

    file_origin = None
    extra: dict = {}
    notes = []
    if path.is_dir() and _zarr.is_zarr(path):
        src, extra, file_voxel, file_origin, kind, ax, shape = _zarr.open_zarr(path, axes=axes)
        n_c = shape[ax.index("C")] if "C" in ax else 1
        file_taps = extra.get("taps")
    elif path.is_dir():
        src, file_taps, file_voxel, kind = _tiff.open_tiff_folder(path, axes=axes)
        n_c = 1
        if src.infos[0].assumed_z:
            notes.append(f"the TIFF files carry no axis metadata: each is read as one stack of "
                         f"{src.shape[0]} slices (Z, Y, X), z index 0 lowest; if that is wrong, give the order "
                         "with --axes")
    elif path.suffix.lower() in _tiff.TIFF_SUFFIXES:
        info = _tiff.inspect_tiff(path, axes=axes)
        src = _tiff.TiffFileSource(path, info, channel=None)
        file_voxel, kind, file_taps = info.voxel_um, info.kind, None
        ax, shape = info.axes, info.shape
        n_c = shape[ax.index("C")] if "C" in ax else 1
        if info.assumed_z:
            notes.append(f"the file carries no axis metadata: its {shape[0]} planes are read as the slices of one "
                         "stack (Z, Y, X), z index 0 lowest: one tap; if they are taps, pass --axes TYX")
    elif path.suffix.lower() in (".lif", ".czi"):

        return open_vendor(path, voxel_um=voxel_um, diameter_um=diameter_um, channel=channel, side=side)
    else:
        raise SequenceError(path, f"unknown sequence format {path.suffix!r}",
                            "give a folder of per-tap .tif files, one .tif/.ome.tif, a .zarr store, "
                            "or a .lif/.czi file")

    # channel
    if channel is None:
        channel = side.get("channel", extra.get("channel"))
    if n_c > 1 and channel is None:
        raise SequenceError(path, f"the file has {n_c} channels and none was chosen",
                            "pass channel=k (command line: --channel k) or set \"channel\" in sequence.json "
                            "to the channel that shows the dyed fluid")
    if channel is not None:
        if isinstance(channel, bool) or not isinstance(channel, (int, np.integer)) or not 0 <= channel < n_c:
            raise SequenceError(path, f"channel {channel!r} does not exist: the data have {n_c} channel(s)",
                                f"pass channel as an index from 0 to {n_c - 1}")
        channel = int(channel)
    if hasattr(src, "_channel"):
        src._channel = channel

    # tap numbers
    if "taps" in side:
        taps = list(side["taps"])
    elif file_taps is not None:
        taps = [int(t) for t in file_taps]
    else:
        taps = list(range(src.n))
    if len(taps) != src.n:
        raise SequenceError(side_path or path, f"{len(taps)} tap numbers are given for {src.n} images",
                            "give one tap number per image in 'taps'")
    if src.n == 0:
        raise SequenceError(path, "the sequence holds no images", "check the data")
    if np.any(np.diff(taps) <= 0):
        raise SequenceError(side_path or path, "tap numbers are not strictly increasing",
                            "order the images by tap and give each its own tap number")
    missing = report_gaps(path, taps)

    # voxel size: argument > sidecar > tapjump attrs > file metadata
    is_section = len(src.shape) == 2
    vox = None
    for cand in (voxel_um, side.get("voxel_um"), extra.get("voxel_um")):
        if cand is not None:
            vox = _vec3([math.nan if v is None else v for v in cand], "voxel_um")
            break
    if vox is None:
        vox = tuple(file_voxel)
        missing_axes = [n for n, v in zip("zyx", vox) if math.isnan(v) and not (n == "z" and is_section)]
        if missing_axes:
            raise SequenceError(path, f"the voxel size is not in the file's metadata (unknown d{', d'.join(missing_axes)})",
                                _VOXEL_FIX)
    need = vox[1:] if is_section else vox
    if any(not (math.isfinite(v) and v > 0) for v in need):
        raise SequenceError(path, f"voxel size {vox} is not positive and finite", _VOXEL_FIX)
    if z_scale is None:
        z_scale = side.get("z_scale", extra.get("z_scale", 1.0))
    if not (math.isfinite(z_scale) and z_scale > 0):
        raise SequenceError(path, f"z_scale={z_scale!r} must be a positive number", "give z_scale as actual/nominal focal step")
    vox = (vox[0] * z_scale, vox[1], vox[2])

    if origin_um is not None:
        origin = _vec3(origin_um, "origin_um")
    else:
        origin = side.get("origin_um") or (tuple(extra["origin_um"]) if "origin_um" in extra else None) \
            or file_origin or (0.0, 0.0, 0.0)
    if diameter_um is None:
        diameter_um = side.get("diameter_um", extra.get("diameter_um"))
    if diameter_um is not None and not (math.isfinite(float(diameter_um)) and float(diameter_um) > 0):
        raise SequenceError(path, f"bead diameter {diameter_um!r} must be positive", "give diameter_um in micrometres, e.g. 600")

    gamma = side.get("gamma", tuple(extra["gamma"]) if extra.get("gamma") is not None else None)
    if gamma is not None:
        gamma = tuple(math.nan if g is None else float(g) for g in gamma)
        if len(gamma) != src.n:
            raise SequenceError(side_path or path, f"'gamma' has {len(gamma)} values for {src.n} images",
                                "give one tap intensity per image (null where unknown)")
    container = side.get("container")
    if container is None and extra.get("container"):

        container = Container.from_dict(extra["container"], path)
    z_dir = side.get("z_direction", extra.get("z_direction", "up"))
    provenance = dict(extra.get("provenance", {}))
    provenance.update(side.get("provenance", {}))
    provenance.setdefault("path", str(path))
    if side_path:
        provenance["sidecar"] = str(side_path)
    meta = SequenceMeta(
        voxel_um=tuple(float(v) for v in vox), origin_um=tuple(float(v) for v in origin),
        diameter_um=None if diameter_um is None else float(diameter_um), z_scale=float(z_scale),
        z_direction=z_dir, channel=channel, gamma=gamma, container=container,
        z_floor_um=side.get("z_floor_um", extra.get("z_floor_um")), source=kind, provenance=provenance,
        reading=given,
        notes=tuple(notes),
    )
    for n in notes:
        note(f"{path}: {n}")
    return TapSequence(src, meta, taps, missing_taps=missing)
