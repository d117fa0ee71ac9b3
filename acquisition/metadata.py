"""Sequence metadata: the ``sequence.json`` sidecar and its dataclass.

The sidecar sits beside the image data (inside a per-tap folder or a zarr
store, or next to a single file as ``sequence.json`` or
``<stem>.sequence.json``).  Every key is optional:

``voxel_um``      [dz, dy, dx] voxel size in micrometres
``origin_um``     [z, y, x] position of the centre of voxel (0, 0, 0); for single
                  sections its z is the height of the section plane
``diameter_um``   bead diameter D
``z_scale``       actual over nominal focal step (index mismatch); multiplies dz
``z_direction``   "up" (slice 0 lowest, the default) or "down" (flipped on reading)
``channel``       channel index to read from multi-channel files
``gamma``         tap intensity Gamma, one value per tap
``taps``          tap numbers of the images, when the file does not carry them
``container``     {"kind": "cylinder", "diameter_um": ..., "axis_yx_um": [y, x]}
``provenance``    free-form dictionary (renderer parameters, instrument, ...)

Precedence: explicit arguments (command line) > sidecar > the image file's
own metadata.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any

from tapjump.errors import SequenceError

__all__ = ["SequenceMeta", "Container", "read_sidecar", "write_sidecar", "SIDECAR_NAME"]

SIDECAR_NAME = "sequence.json"

_KNOWN_KEYS = {
    "voxel_um",
    "origin_um",
    "diameter_um",
    "z_scale",
    "z_direction",
    "channel",
    "gamma",
    "taps",
    "container",
    "provenance",
    "z_floor_um",
}


@dataclasses.dataclass(frozen=True)
class Container:
    """Geometry of the container in the image frame.

    Parameters
    ----------
    kind : str
        ``"cylinder"`` (the paper's glass tube) is the only kind so far.
    diameter_um : float
        Inner diameter, micrometres.
    axis_yx_um : tuple of float
        (y, x) position of the cylinder axis in the image frame, micrometres.
    """

    kind: str
    diameter_um: float
    axis_yx_um: tuple[float, float]

    @classmethod
    def from_dict(cls, d: Any, path) -> "Container":
        if not isinstance(d, dict):
            raise SequenceError(path, f"'container' must be an object, got {d!r}",
                                'write it as {"kind": "cylinder", "diameter_um": 6000, "axis_yx_um": [y, x]}')
        kind = d.get("kind", "cylinder")
        if kind != "cylinder":
            raise SequenceError(path, f"container kind {kind!r} is not supported",
                                "use kind \"cylinder\" or drop the container entry")
        try:
            diameter = float(d["diameter_um"])
            axis = tuple(float(v) for v in d["axis_yx_um"])
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise SequenceError(path, f"container entry is incomplete or not numeric ({exc})",
                                "give 'diameter_um' (a number) and 'axis_yx_um' ([y, x] numbers)") from None
        if not (math.isfinite(diameter) and diameter > 0) or len(axis) != 2 or not all(map(math.isfinite, axis)):
            raise SequenceError(path, f"container diameter {diameter} or axis {axis} is not valid",
                                "give a positive finite diameter and a finite [y, x] axis position")
        return cls(kind, diameter, (axis[0], axis[1]))

    def to_dict(self) -> dict:
        return {"kind": self.kind, "diameter_um": self.diameter_um, "axis_yx_um": list(self.axis_yx_um)}


@dataclasses.dataclass(frozen=True)
class SequenceMeta:
    """Everything known about a tap sequence besides its pixels.

    Attributes
    ----------
    voxel_um : tuple of float
        (dz, dy, dx) in micrometres, after ``z_scale`` is applied.  For single
        sections dz is the section spacing if known, else NaN.
    origin_um : tuple of float
        (z, y, x) of the centre of voxel (0, 0, 0), micrometres.
    diameter_um : float or None
        Bead diameter D in micrometres.
    z_scale : float
        Actual over nominal focal step (already folded into ``voxel_um``).
    z_direction : str
        Storage direction of the file, ``"up"`` or ``"down"``; images returned
        by :class:`~tapjump.acquisition.TapSequence` are always z-up.
    channel : int or None
        Channel read from a multi-channel file.
    gamma : tuple of float or None
        Tap intensity Gamma per image, aligned with ``taps``.
    container : Container or None
        Container geometry.
    z_floor_um : float or None
        Height of the container floor in the image frame, where known.
    source : str
        Kind of source (``"tiff-folder"``, ``"tiff"``, ``"ome-tiff"``,
        ``"imagej"``, ``"zarr"``, ``"ome-zarr"``).
    provenance : dict
        Free-form provenance (file names, renderer parameters, ...).
    reading : dict
        The options the sequence was opened with (``voxel_um``, ``axes``,
        ``channel``, ...; None where not given), so that later commands can
        reopen it the same way.
    notes : tuple of str
        How choices the metadata left open were made (:class:`~tapjump.errors.ReadingNote`).
    """

    voxel_um: tuple[float, float, float]
    origin_um: tuple[float, float, float] = (0.0, 0.0, 0.0)
    diameter_um: float | None = None
    z_scale: float = 1.0
    z_direction: str = "up"
    channel: int | None = None
    gamma: tuple[float, ...] | None = None
    container: Container | None = None
    z_floor_um: float | None = None
    source: str = ""
    provenance: dict = dataclasses.field(default_factory=dict)
    reading: dict = dataclasses.field(default_factory=dict)
    notes: tuple = ()

    def to_sidecar(self, taps=None) -> dict:
        """The ``sequence.json`` dictionary (z-up storage, nominal step = actual)."""
        d: dict[str, Any] = {
            "voxel_um": [None if math.isnan(v) else v for v in self.voxel_um],
            "origin_um": list(self.origin_um),
            "z_direction": "up",
        }
        if self.diameter_um is not None:
            d["diameter_um"] = self.diameter_um
        if self.gamma is not None:
            d["gamma"] = [None if (g is None or math.isnan(g)) else g for g in self.gamma]
        if self.container is not None:
            d["container"] = self.container.to_dict()
        if self.z_floor_um is not None:
            d["z_floor_um"] = self.z_floor_um
        if taps is not None:
            d["taps"] = [int(t) for t in taps]
        if self.provenance:
            d["provenance"] = self.provenance
        return d


def _finite_number(v) -> bool:
    """True for a JSON number that is finite as a float (an integer too large for a float is not)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _number_list(value, n, key, path, allow_null=False):
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise SequenceError(path, f"'{key}' must be a list of {n} numbers, got {value!r}",
                            f"write '{key}' as [{', '.join(['number'] * n)}]")
    out = []
    for v in value:
        if v is None and allow_null:
            out.append(math.nan)
            continue
        if not _finite_number(v):
            raise SequenceError(path, f"'{key}' holds {v!r}, not a finite number",
                                f"write '{key}' as finite numbers")
        out.append(float(v))
    return tuple(out)


def read_sidecar(path: str | os.PathLike) -> dict:
    """Read and validate a ``sequence.json`` sidecar.

    Parameters
    ----------
    path : path-like
        The JSON file.

    Returns
    -------
    dict
        Validated values (tuples of floats for vectors, a :class:`Container`
        for the container); absent keys are absent.

    Raises
    ------
    SequenceError
        If the file is not valid JSON or a value has the wrong type.
    """
    path = Path(path)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise SequenceError(path, f"cannot read the sidecar ({exc})", "check the file permissions and encoding") from None
    except json.JSONDecodeError as exc:
        raise SequenceError(path, f"the sidecar is not valid JSON ({exc})",
                            "fix the JSON syntax or remove the file") from None
    if not isinstance(raw, dict):
        raise SequenceError(path, "the sidecar must hold a JSON object", 'write it as {"voxel_um": [dz, dy, dx], ...}')
    unknown = set(raw) - _KNOWN_KEYS
    if unknown:
        raise SequenceError(path, f"unknown sidecar keys {sorted(unknown)}",
                            f"use only {sorted(_KNOWN_KEYS)} (check the spelling)")
    out: dict[str, Any] = {}
    if "voxel_um" in raw:
        vox = _number_list(raw["voxel_um"], 3, "voxel_um", path, allow_null=True)
        if any(v <= 0 for v in vox if not math.isnan(v)) or any(math.isnan(v) for v in vox[1:]):
            raise SequenceError(path, f"voxel size {list(vox)} must be positive", "give [dz, dy, dx] in micrometres, all > 0")
        out["voxel_um"] = vox
    if "origin_um" in raw:
        out["origin_um"] = _number_list(raw["origin_um"], 3, "origin_um", path)
    for key in ("diameter_um", "z_scale", "z_floor_um"):
        if key in raw:
            v = raw[key]
            if not _finite_number(v):
                raise SequenceError(path, f"'{key}' must be a finite number, got {v!r}", f"write '{key}' as a number")
            if key != "z_floor_um" and v <= 0:
                raise SequenceError(path, f"'{key}' must be positive, got {v!r}", f"write '{key}' as a positive number")
            out[key] = float(v)
    if "z_direction" in raw:
        if raw["z_direction"] not in ("up", "down"):
            raise SequenceError(path, f"'z_direction' must be \"up\" or \"down\", got {raw['z_direction']!r}",
                                'write "up" when slice 0 is the lowest, "down" otherwise')
        out["z_direction"] = raw["z_direction"]
    if "channel" in raw:
        if isinstance(raw["channel"], bool) or not isinstance(raw["channel"], int) or raw["channel"] < 0:
            raise SequenceError(path, f"'channel' must be a channel index >= 0, got {raw['channel']!r}",
                                "write the index of the channel that shows the dyed fluid")
        out["channel"] = raw["channel"]
    if "gamma" in raw:
        g = raw["gamma"]
        if not isinstance(g, list) or not all(v is None or _finite_number(v) for v in g):
            raise SequenceError(path, "'gamma' must be a list of finite numbers (null for unknown)",
                                "write one tap intensity per image, e.g. [6.0, 6.1, ...]")
        out["gamma"] = tuple(math.nan if v is None else float(v) for v in g)
    if "taps" in raw:
        t = raw["taps"]
        if not isinstance(t, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in t):
            raise SequenceError(path, "'taps' must be a list of integers", "write one tap number per image")
        if len(set(t)) != len(t):
            raise SequenceError(path, "'taps' holds repeated tap numbers", "give each image its own tap number")
        out["taps"] = tuple(t)
    if "container" in raw:
        out["container"] = Container.from_dict(raw["container"], path)
    if "provenance" in raw:
        if not isinstance(raw["provenance"], dict):
            raise SequenceError(path, "'provenance' must be a JSON object", "write it as {...} or remove it")
        out["provenance"] = raw["provenance"]
    return out


def write_sidecar(path: str | os.PathLike, data: dict) -> None:
    """Write a sidecar JSON atomically (temporary file, then rename)."""
    from tapjump.files import atomic_write_text

    atomic_write_text(Path(path), json.dumps(data, indent=2, sort_keys=True) + "\n")
