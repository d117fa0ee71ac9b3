"""The :class:`TapSequence`: a lazy, tap-indexed view of a confocal sequence."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from tapjump.errors import SequenceError

from .metadata import SequenceMeta

__all__ = ["TapSequence", "SequenceGapWarning"]


class SequenceGapWarning(UserWarning):
    """Tap numbers of a sequence have gaps (missing images); they are kept, not renumbered."""


class _Source:
    """Backend protocol: ``n``, ``shape`` (per image), ``dtype``, ``read(i)`` and ``close()``.

    Sources are picklable (they reopen their files lazily), so a
    :class:`TapSequence` can be shipped to dask workers.
    """

    n: int
    shape: tuple[int, ...]
    dtype: np.dtype
    path: Path

    def read(self, i: int) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:
        pass


class TapSequence:
    """A tap sequence: one image per tap, loaded lazily one at a time.

    Do not construct directly; use :func:`tapjump.acquisition.open_sequence`.

    Attributes
    ----------
    taps : numpy.ndarray of int64
        Tap number of each image (image 0 is usually the packing before the
        first tap; image t the packing after tap t).
    voxel_um : tuple of float
        (dz, dy, dx) in micrometres (dz NaN for single sections of unknown spacing).
    meta : SequenceMeta
        All metadata (origin, bead diameter, tap intensities, container, provenance).
    shape : tuple of int
        Shape of one image: (Z, Y, X) for stacks, (Y, X) for single sections.
    dtype : numpy.dtype
        Pixel type.
    path : pathlib.Path
        The file, folder or store the sequence was opened from.
    missing_taps : tuple of int
        Tap numbers absent between the first and the last image.

    Examples
    --------
    >>> seq = open_sequence("taps/")            # doctest: +SKIP
    >>> len(seq), seq.shape, seq.voxel_um       # doctest: +SKIP
    (51, (40, 256, 256), (24.0, 12.0, 12.0))
    >>> stack = seq[0]                          # (Z, Y, X), z index 0 lowest  # doctest: +SKIP
    """

    def __init__(self, source: _Source, meta: SequenceMeta, taps, *, index=None, missing_taps=()):
        self._source = source
        self.meta = meta
        self._index = np.arange(source.n) if index is None else np.asarray(index, dtype=np.int64)
        self.taps = np.asarray(taps, dtype=np.int64)
        if len(self.taps) != len(self._index):
            raise AssertionError("taps and index lengths differ")
        self.missing_taps = tuple(int(t) for t in missing_taps)

    # -- basic properties -------------------------------------------------
    @property
    def path(self) -> Path:
        return self._source.path

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self._source.shape)

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(self._source.dtype)

    @property
    def ndim(self) -> int:
        """2 for single sections, 3 for stacks."""
        return len(self._source.shape)

    @property
    def is_section(self) -> bool:
        """True when each tap is a single horizontal section (Y, X)."""
        return self.ndim == 2

    @property
    def voxel_um(self) -> tuple[float, float, float]:
        return self.meta.voxel_um

    @property
    def origin_um(self) -> tuple[float, float, float]:
        return self.meta.origin_um

    @property
    def diameter_um(self) -> float | None:
        return self.meta.diameter_um

    @property
    def nbytes_per_tap(self) -> int:
        return int(np.prod(self.shape)) * self.dtype.itemsize

    def __len__(self) -> int:
        return len(self._index)

    def __repr__(self) -> str:
        vox = ", ".join("nan" if math.isnan(v) else f"{v:g}" for v in self.voxel_um)
        gaps = f", {len(self.missing_taps)} missing taps" if self.missing_taps else ""
        span = f"taps {self.taps[0]}..{self.taps[-1]}" if len(self) else "no taps"
        return (f"<TapSequence {self.path.name!r}: {len(self)} images ({span}{gaps}), "
                f"shape {self.shape} {self.dtype}, voxel_um=({vox}), source={self.meta.source}>")

    # -- access -----------------------------------------------------------
    def __getitem__(self, key):
        if isinstance(key, slice):
            idx = range(len(self))[key]
            return TapSequence(self._source, self._meta_subset(idx), self.taps[idx],
                               index=self._index[idx], missing_taps=self.missing_taps)
        if isinstance(key, (int, np.integer)):
            i = int(key)
            if i < 0:
                i += len(self)
            if not 0 <= i < len(self):
                raise IndexError(f"image index {key} out of range for a sequence of {len(self)} images")
            return self._load(i)
        raise TypeError(f"index a TapSequence with an int or a slice, not {type(key).__name__}; "
                        "use seq.tap(t) to get an image by its tap number")

    def _meta_subset(self, idx):
        import dataclasses

        if self.meta.gamma is None:
            return self.meta
        return dataclasses.replace(self.meta, gamma=tuple(self.meta.gamma[i] for i in idx))

    def index_of(self, tap: int) -> int:
        """Position of tap number ``tap`` in the sequence (raises KeyError if absent)."""
        hits = np.flatnonzero(self.taps == tap)
        if len(hits) == 0:
            raise KeyError(f"tap {tap} is not in this sequence (taps {self.taps[0]}..{self.taps[-1]}"
                           + (f", missing {list(self.missing_taps)[:10]}" if self.missing_taps else "") + ")")
        return int(hits[0])

    def tap(self, tap: int) -> np.ndarray:
        """The image taken after tap number ``tap``."""
        return self._load(self.index_of(tap))

    def __iter__(self):
        for i in range(len(self)):
            yield self._load(i)

    def _load(self, i: int) -> np.ndarray:
        arr = self._source.read(int(self._index[i]))
        if arr.shape != self.shape or arr.dtype != self.dtype:
            raise SequenceError(self.path, f"image of tap {self.taps[i]} has shape {arr.shape} {arr.dtype}, "
                                f"but the sequence was opened as {self.shape} {self.dtype}",
                                "the data changed since opening or the files are inconsistent; reopen or rewrite them")
        if self.meta.z_direction == "down" and arr.ndim == 3:
            arr = arr[::-1]
        if arr.dtype.kind in "fc" and not np.isfinite(arr).all():
            bad = int(np.count_nonzero(~np.isfinite(arr)))
            raise SequenceError(self.path, f"image of tap {self.taps[i]} holds {bad} NaN or infinite voxels",
                                "re-export the data without NaN/inf (e.g. replace them with the fluid level)")
        return np.ascontiguousarray(arr)

    def to_dask(self):
        """The sequence as a lazy :class:`dask.array.Array` of shape (T, ...), one chunk per tap."""
        import dask
        import dask.array as da

        load = dask.delayed(_load_one, pure=True)
        parts = [da.from_delayed(load(self, i), shape=self.shape, dtype=self.dtype) for i in range(len(self))]
        return da.stack(parts)

    def close(self) -> None:
        """Release file handles (they are reopened on the next access)."""
        self._source.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _load_one(seq: TapSequence, i: int) -> np.ndarray:
    return seq[i]


def report_gaps(path, taps) -> tuple[int, ...]:
    """Tap numbers missing between the first and last of ``taps``; warns if any."""
    taps = np.asarray(taps, dtype=np.int64)
    if len(taps) < 2:
        return ()
    full = np.arange(taps.min(), taps.max() + 1)
    missing = tuple(int(t) for t in np.setdiff1d(full, taps))
    if missing:
        shown = ", ".join(map(str, missing[:10])) + (" ..." if len(missing) > 10 else "")
        warnings.warn(f"{path}: {len(missing)} tap numbers have no image ({shown}); they are kept as gaps, "
                      "not renumbered (seq.missing_taps lists them)", SequenceGapWarning, stacklevel=3)
    return missing
