"""Zarr backend: plain zarr arrays and OME-Zarr images (NGFF 0.4 on zarr v2, 0.5 on zarr v3)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from tapjump.errors import SequenceError

from ._tiff import normalise_axes, unit_factor
from .sequence import _Source

_NGFF_UNITS = {"micrometer": 1.0, "nanometer": 1e-3, "millimeter": 1e3, "centimeter": 1e4, "meter": 1e6}


def is_zarr(path: Path) -> bool:
    return path.is_dir() and (path.suffix.lower() == ".zarr" or any(
        (path / name).exists() for name in ("zarr.json", ".zarray", ".zgroup")))


def _open(path: Path):
    import zarr

    try:
        return zarr.open(str(path), mode="r")
    except Exception as exc:  # zarr raises many types for broken stores
        raise SequenceError(path, f"cannot open the zarr store ({type(exc).__name__}: {exc})",
                            "check that the path is a complete zarr store (zarr.json or .zarray inside)") from None


def _ngff(attrs):
    ome = attrs.get("ome")
    if isinstance(ome, dict) and "multiscales" in ome:
        return ome["multiscales"]
    return attrs.get("multiscales")


class ZarrSource(_Source):
    """Taps along the T axis of a zarr array; one tap decoded at a time."""

    def __init__(self, path: Path, array_path: str | None, raw_axes: str, raw_shape, axes: str, shape,
                 dtype, channel):
        self.path = Path(path)
        self._array_path = array_path
        self._raw_axes = raw_axes
        self._raw_shape = tuple(raw_shape)
        self._axes = axes
        self.n = shape[axes.index("T")] if "T" in axes else 1
        self.shape = tuple(shape[axes.index(a)] for a in "ZYX" if a in axes)
        self.dtype = np.dtype(dtype)
        self._channel = channel
        self._arr = None

    def __getstate__(self):
        d = self.__dict__.copy()
        d["_arr"] = None
        return d

    def _array(self):
        if self._arr is None:
            node = _open(self.path)
            try:
                self._arr = node[self._array_path] if self._array_path else node
            except Exception as exc:
                raise SequenceError(self.path, f"cannot open array {self._array_path!r} ({type(exc).__name__}: {exc})",
                                    "re-convert the store from the original files") from None
        return self._arr

    @staticmethod
    def _read_slabs(arr, key):
        """``arr[key]`` decoded one chunk slab at a time into one output array.

        Reading a whole tap at once lets zarr decode all its chunks concurrently,
        which holds several chunk buffers (and per-thread allocator arenas) on top
        of the output; slab by slab the overhead stays near one chunk.
        """
        axis = next((k for k, v in enumerate(key) if isinstance(v, slice)), None)
        if axis is None:
            return np.asarray(arr[tuple(key)])
        shape = tuple(arr.shape[k] for k, v in enumerate(key) if isinstance(v, slice))
        out = np.empty(shape, dtype=arr.dtype)
        step = arr.chunks[axis]
        out_axis = sum(isinstance(v, slice) for v in key[:axis])
        for start in range(0, arr.shape[axis], step):
            sub = list(key)
            sub[axis] = slice(start, min(start + step, arr.shape[axis]))
            dst = [slice(None)] * out.ndim
            dst[out_axis] = sub[axis]
            out[tuple(dst)] = arr[tuple(sub)]
        return out

    def _check_blosc_chunks(self, arr, key, i):
        """Refuse a tap whose Blosc chunk files are shorter or longer than their headers say.

        Blosc decodes a cut buffer without an error, into garbage; its header
        (bytes 12-15) holds the compressed size, so a cut chunk is seen before
        it is decoded.  Only local directory stores are checked.
        """
        meta = arr.metadata
        if "blosc" not in repr(getattr(meta, "codecs", None) or getattr(meta, "compressor", None)).lower():
            return
        root = self.path / self._array_path if self._array_path else self.path
        if not root.is_dir() or not hasattr(meta, "encode_chunk_key"):
            return
        import itertools

        ranges = [[k // c] if isinstance(k, (int, np.integer)) else range(n)
                  for k, c, n in zip(key, arr.chunks, arr.cdata_shape)]
        for coords in itertools.product(*ranges):
            f = root / meta.encode_chunk_key(tuple(int(c) for c in coords))
            try:
                with open(f, "rb") as fh:
                    head = fh.read(16)
                size = f.stat().st_size
            except FileNotFoundError:
                raise SequenceError(self.path, f"tap image {i}: chunk {f.relative_to(self.path)} is missing",
                                    "re-convert the store from the original files") from None
            if len(head) < 16 or int.from_bytes(head[12:16], "little") != size:
                raise SequenceError(self.path, f"tap image {i}: chunk {f.relative_to(self.path)} is cut or damaged "
                                    f"({size} bytes where its header says "
                                    f"{int.from_bytes(head[12:16], 'little') if len(head) >= 16 else '?'})",
                                    "re-copy the store, or re-convert it from the original files")

    def read(self, i: int) -> np.ndarray:
        arr = self._array()
        key, kept = [], []
        for a in self._raw_axes:
            if a == "T":
                key.append(i)
            elif a == "C":
                key.append(self._channel or 0)
            elif a in "ZYX":
                key.append(slice(None))
                kept.append(a)
            else:
                key.append(0)
        import zarr

        self._check_blosc_chunks(arr, key, i)
        try:
            # One decode thread: zarr's default pool keeps a malloc arena per thread, which grows the
            # resident memory by several chunks; parallel work goes over taps (dask), not within one.
            with zarr.config.set({"threading.max_workers": 1}):
                data = self._read_slabs(arr, key)
        except Exception as exc:
            raise SequenceError(self.path, f"cannot decode tap image {i} ({type(exc).__name__}: {exc})",
                                "the store is damaged; re-convert it from the original files") from None
        perm = [kept.index(a) for a in "ZYX" if a in kept]
        return np.ascontiguousarray(data.transpose(perm))  # zarr returns a fresh array: no second copy


def open_zarr(path: Path, *, axes: str | None = None):
    """Inspect a zarr store; returns (source, tapjump attrs, voxel_um, origin_um, kind, axes, shape)."""
    try:
        return _open_zarr(path, axes=axes)
    except SequenceError:
        raise
    except Exception as exc:  # damaged metadata surfaces as many exception types inside zarr
        raise SequenceError(path, f"the zarr store's metadata are damaged ({type(exc).__name__}: {exc})",
                            "re-convert the store from the original files") from None


def _open_zarr(path: Path, *, axes: str | None = None):
    node = _open(path)
    import zarr

    voxel = (math.nan, math.nan, math.nan)
    origin = None
    meta: dict = {}
    array_path = None
    names = None
    kind = "zarr"
    if isinstance(node, zarr.Group):
        attrs = dict(node.attrs)
        meta = dict(attrs.get("tapjump", {}))
        ms = _ngff(attrs)
        if ms:
            kind = "ome-zarr"
            m0 = ms[0]
            ds = m0["datasets"][0]
            array_path = ds["path"]
            names = "".join(str(a["name"] if isinstance(a, dict) else a)[0].upper() for a in m0.get("axes", []))
            scale, trans = None, None
            for tr in ds.get("coordinateTransformations", []) + m0.get("coordinateTransformations", []):
                if tr.get("type") == "scale" and scale is None:
                    scale = tr["scale"]
                if tr.get("type") == "translation" and trans is None:
                    trans = tr["translation"]
            units = [a.get("unit") if isinstance(a, dict) else None for a in m0.get("axes", [])]
            if scale is not None and names:
                v = {}
                o = {}
                for k, a in enumerate(names):
                    if a in "ZYX":
                        f = _NGFF_UNITS.get(units[k], None) if units[k] else 1.0
                        if f is None:
                            f = unit_factor(units[k], path)
                        v[a] = float(scale[k]) * f if f else math.nan
                        if trans is not None:
                            o[a] = float(trans[k]) * (f or 1.0)
                voxel = (v.get("Z", math.nan), v.get("Y", math.nan), v.get("X", math.nan))
                if trans is not None:
                    origin = (o.get("Z", 0.0), o.get("Y", 0.0), o.get("X", 0.0))
        else:
            arrays = list(node.array_keys())
            if len(arrays) != 1:
                raise SequenceError(path, f"the zarr group holds {len(arrays)} arrays and no OME-Zarr metadata",
                                    "point to the array itself (e.g. store.zarr/0) or add OME-Zarr multiscales metadata")
            array_path = arrays[0]
        try:
            arr = node[array_path]
        except KeyError:
            raise SequenceError(path, f"the OME-Zarr metadata names array {array_path!r}, which is missing",
                                "re-convert the store; it is incomplete") from None
    else:
        arr = node
        meta = dict(arr.attrs.get("tapjump", {}))
    if names is None:
        dims = getattr(arr.metadata, "dimension_names", None) or arr.attrs.get("_ARRAY_DIMENSIONS")
        if dims:
            names = "".join(str(d)[0].upper() for d in dims)
    if axes:
        names = axes.upper()
    if names is None:
        if arr.ndim == 4:
            names = "TZYX"
        else:
            raise SequenceError(path, f"the zarr array has {arr.ndim} dimensions {arr.shape} and no axis names",
                                "pass axes='TZYX' or 'TYX' (or 'ZYX' for one stack), or write dimension_names")
    raw_shape = tuple(arr.shape)
    ax, shape = normalise_axes(names, raw_shape, path, explicit=axes is not None)
    dtype = np.dtype(arr.dtype)
    if dtype.kind not in "uif":
        raise SequenceError(path, f"pixel type {dtype} is not a grey-level type", "store integer or float images")
    try:
        have, want = arr.nchunks_initialized, arr.nchunks
    except Exception:  # stores that cannot list their keys: trust them
        have = want = 0
    if have < want:
        raise SequenceError(path, f"the zarr array has only {have} of its {want} chunks: missing chunks would "
                            "read as fill values, a silently padded image",
                            "re-convert the store from the original files (tapjump convert writes every chunk)")
    src = ZarrSource(path, array_path, names, raw_shape, ax, shape, dtype, None)
    return src, meta, voxel, origin, kind, ax, shape
