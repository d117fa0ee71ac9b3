"""Vendor formats through maintained reader libraries (optional extra ``tapjump[vendor]``).

* Zeiss ``.czi`` through Zeiss' own ``pylibCZIrw``;
* Leica ``.lif`` through ``readlif``.

Both are read one (Z, Y, X) stack per time point T, lazily.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from tapjump.errors import SequenceError

from .metadata import SequenceMeta
from .sequence import TapSequence, _Source, report_gaps

_INSTALL = "install the optional readers: pip install 'tapjump[vendor]'"


def _need(module: str, path):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise SequenceError(path, f"reading {Path(path).suffix} files needs the {module.split('.')[0]} package, "
                            "which is not installed", _INSTALL) from None


class CziSource(_Source):
    def __init__(self, path: Path, n_t: int, n_z: int, shape, dtype, channel: int, scene: int | None):
        self.path, self.n, self._nz = Path(path), n_t, n_z
        self.shape, self.dtype, self._channel, self._scene = tuple(shape), np.dtype(dtype), channel, scene

    def read(self, i: int) -> np.ndarray:
        pyczi = _need("pylibCZIrw.czi", self.path)
        out = np.empty((self._nz,) + self.shape[-2:], self.dtype)
        try:
            with pyczi.open_czi(str(self.path)) as r:
                for z in range(self._nz):
                    out[z] = r.read(plane={"T": i, "Z": z, "C": self._channel}, scene=self._scene)[..., 0]
        except Exception as exc:
            raise SequenceError(self.path, f"cannot read tap {i} ({type(exc).__name__}: {exc})",
                                "check that the file is complete; re-export it from ZEN") from None
        return out if len(self.shape) == 3 else out[0]


class LifSource(_Source):
    def __init__(self, path: Path, image: int, n_t: int, n_z: int, shape, dtype, channel: int):
        self.path, self._image, self.n, self._nz = Path(path), image, n_t, n_z
        self.shape, self.dtype, self._channel = tuple(shape), np.dtype(dtype), channel

    def read(self, i: int) -> np.ndarray:
        reader = _need("readlif.reader", self.path)
        try:
            img = reader.LifFile(str(self.path)).get_image(self._image)
            planes = [np.asarray(img.get_frame(z=z, t=i, c=self._channel)) for z in range(self._nz)]
        except Exception as exc:
            raise SequenceError(self.path, f"cannot read tap {i} ({type(exc).__name__}: {exc})",
                                "check that the file is complete; re-export it from LAS X") from None
        out = np.stack(planes).astype(self.dtype, copy=False)
        return out if len(self.shape) == 3 else out[0]


def _czi(path: Path, channel):
    pyczi = _need("pylibCZIrw.czi", path)
    try:
        with pyczi.open_czi(str(path)) as r:
            box = r.total_bounding_box
            rect = r.total_bounding_rectangle
            ptype = r.pixel_types.get(0, "Gray16")
            scaling = r.metadata["ImageDocument"]["Metadata"].get("Scaling", {})
    except SequenceError:
        raise
    except Exception as exc:
        raise SequenceError(path, f"cannot open the CZI file ({type(exc).__name__}: {exc})",
                            "check that the file is a complete Zeiss CZI") from None
    dtypes = {"Gray8": np.uint8, "Gray16": np.uint16, "Gray32Float": np.float32}
    if ptype not in dtypes:
        raise SequenceError(path, f"pixel type {ptype} is not a grey-level type", "export a single grey channel")
    n = {k: v[1] - v[0] for k, v in box.items()}
    n_t, n_z, n_c = n.get("T", 1), n.get("Z", 1), n.get("C", 1)
    dist = scaling.get("Items", {}).get("Distance", [])
    dist = dist if isinstance(dist, list) else [dist]
    vox = {d["@Id"]: float(d["Value"]) * 1e6 for d in dist if "@Id" in d and "Value" in d}
    shape = ((n_z,) if n_z > 1 else ()) + (rect.h, rect.w)
    return CziSource(path, n_t, n_z, shape, dtypes[ptype], channel or 0, None), n_c, \
        (vox.get("Z", math.nan), vox.get("Y", math.nan), vox.get("X", math.nan))


def _lif(path: Path, channel):
    reader = _need("readlif.reader", path)
    try:
        lif = reader.LifFile(str(path))
        img = lif.get_image(0)
        dims = img.dims  # (x, y, z, t, m)
        scale = img.scale  # pixels per micrometre (x, y, z), frames per second (t)
        bits = img.bit_depth[0] if isinstance(img.bit_depth, (tuple, list)) else img.bit_depth
        n_c = img.channels
    except SequenceError:
        raise
    except Exception as exc:
        raise SequenceError(path, f"cannot open the LIF file ({type(exc).__name__}: {exc})",
                            "check that the file is a complete Leica LIF") from None
    n_z, n_t = dims[2], dims[3]
    vox = tuple(1.0 / s if s else math.nan for s in (scale[2], scale[1], scale[0]))
    shape = ((n_z,) if n_z > 1 else ()) + (dims[1], dims[0])
    return LifSource(path, 0, n_t, n_z, shape, np.uint8 if bits <= 8 else np.uint16, channel or 0), n_c, vox


def open_vendor(path: Path, *, voxel_um, diameter_um, channel, side) -> TapSequence:
    """Open a ``.czi`` or ``.lif`` file as a :class:`TapSequence`."""
    if channel is None:
        channel = side.get("channel")
    src, n_c, file_vox = (_czi if path.suffix.lower() == ".czi" else _lif)(path, channel)
    if n_c > 1 and channel is None:
        raise SequenceError(path, f"the file has {n_c} channels and none was chosen",
                            "pass channel=k (command line: --channel k) or set \"channel\" in sequence.json")
    if channel is not None and not 0 <= channel < n_c:
        raise SequenceError(path, f"channel {channel} does not exist: the file has {n_c}", f"pass 0..{n_c - 1}")
    vox = voxel_um or side.get("voxel_um") or file_vox
    vox = tuple(float(v) for v in vox)
    is_section = len(src.shape) == 2
    if any(math.isnan(v) for v in (vox[1:] if is_section else vox)):
        raise SequenceError(path, "the voxel size is not in the file's metadata",
                            "pass voxel_um=(dz, dy, dx) in micrometres (--voxel-um dz,dy,dx)")
    z_scale = side.get("z_scale", 1.0)
    taps = list(side.get("taps", range(src.n)))
    meta = SequenceMeta(voxel_um=(vox[0] * z_scale, vox[1], vox[2]), origin_um=side.get("origin_um", (0.0, 0.0, 0.0)),
                        diameter_um=diameter_um or side.get("diameter_um"), z_scale=z_scale,
                        z_direction=side.get("z_direction", "up"), channel=channel, gamma=side.get("gamma"),
                        container=side.get("container"), source=path.suffix.lower()[1:],
                        provenance={"path": str(path)})
    return TapSequence(src, meta, taps, missing_taps=report_gaps(path, taps))
