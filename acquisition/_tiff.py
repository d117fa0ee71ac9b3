"""TIFF backends: per-tap folders and single multi-dimensional files (ImageJ, OME-TIFF)."""

from __future__ import annotations

import bisect
import contextlib
import logging
import math
import re
import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tapjump.errors import SequenceError

from .sequence import _Source

TIFF_SUFFIXES = (".tif", ".tiff")

_UNIT_TO_UM = {
    "um": 1.0, "µm": 1.0, "μm": 1.0, "micron": 1.0, "microns": 1.0, "micrometer": 1.0, "micrometre": 1.0,
    "\\u00b5m": 1.0, "nm": 1e-3, "nanometer": 1e-3, "mm": 1e3, "millimeter": 1e3, "cm": 1e4,
    "centimeter": 1e4, "m": 1e6, "meter": 1e6, "inch": 25400.0, "in": 25400.0,
}


def unit_factor(unit, path) -> float | None:
    """Micrometres per ``unit``; None for 'pixel' or empty units."""
    if unit is None:
        return None
    u = str(unit).strip().lower()
    if u in ("", "pixel", "pixels", "px"):
        return None
    if u not in _UNIT_TO_UM:
        raise SequenceError(path, f"the file gives its voxel size in an unknown unit {unit!r}",
                            "pass voxel_um=(dz, dy, dx) in micrometres (--voxel-um dz,dy,dx)")
    return _UNIT_TO_UM[u]


class _TiffLogTrap(logging.Handler):
    """Collect tifffile's log warnings: tifffile reports truncation and corruption only through logging."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(record.getMessage())


@contextlib.contextmanager
def tiff_guard(path, what="read"):
    """Turn every failure or log warning of tifffile into a :class:`SequenceError` naming ``path``."""
    logger = logging.getLogger("tifffile")
    trap = _TiffLogTrap()
    logger.addHandler(trap)
    old_propagate = logger.propagate
    logger.propagate = False
    try:
        yield
    except SequenceError:
        if trap.messages:   # the damage explains the error (e.g. a cut page chain makes the shape look wrong)
            raise SequenceError(path, f"the TIFF file is damaged or truncated (tifffile: {trap.messages[0]})",
                                "re-copy or re-export the file; a truncated transfer is the usual cause") from None
        raise
    except Exception as exc:  # a damaged file can surface as any error of tifffile or its codecs (zlib.error, ...)
        raise SequenceError(path, f"cannot {what} this TIFF file ({type(exc).__name__}: {exc})",
                            "check that the file is complete (not truncated or still being written) "
                            "and is a valid TIFF; re-export it from the microscope software") from None
    finally:
        logger.removeHandler(trap)
        logger.propagate = old_propagate
    if trap.messages:
        raise SequenceError(path, f"the TIFF file is damaged or truncated (tifffile: {trap.messages[0]})",
                            "re-copy or re-export the file; a truncated transfer is the usual cause")


@dataclass
class TiffInfo:
    """What one TIFF file holds, read from its header only."""

    raw_axes: str      # axis letters of the stored array (tifffile's, or the caller's override)
    raw_shape: tuple   # stored array shape, matching raw_axes
    axes: str          # normalised: subset of "TCZ" then "YX" (unit axes of unknown meaning dropped)
    shape: tuple       # matching axes
    dtype: np.dtype
    voxel_um: tuple    # (dz, dy, dx), NaN where unknown
    kind: str          # "imagej", "ome-tiff" or "tiff"
    memmappable: bool
    assumed_z: bool = False   # a metadata-less 3D file: its leading axis read as Z


def _check_page_header(page, counts, path) -> None:
    """A damaged IFD that still parses: a tag given twice, or uncompressed data of the wrong size.

    (One flipped byte can turn a zlib file's Compression tag into a second ImageWidth tag: the plane
    is then read as uncompressed, 251 bytes of deflate stream for 240 bytes of pixels, silently.)
    """
    tags = getattr(page, "tags", None)   # a TiffFrame (later planes of a file) shares its key frame's header
    codes = [t.code for t in tags.values()] if tags is not None else []
    if len(codes) != len(set(codes)):
        dup = sorted({c for c in codes if codes.count(c) > 1})
        raise SequenceError(path, f"the file is damaged: its image header gives tag(s) {dup} more than once",
                            "re-copy or re-export the file")
    if tags is not None and len(counts):
        # pixel data must not overlap the file header, this IFD or the values its tags point to (a flipped
        # byte in StripOffsets can make a plane read 240 header bytes as pixels)
        meta = [(0, 8), (int(page.offset), int(page.offset) + 2 + 12 * len(codes) + 4)]
        meta += [(int(t.valueoffset), int(t.valueoffset) + int(t.valuebytecount)) for t in tags.values()
                 if int(t.valuebytecount) > 4]
        for o, c in zip(page.dataoffsets, counts):
            if any(o < b and a < o + c for a, b in meta):
                raise SequenceError(path, "the file is damaged: an image plane's data overlap the file's header",
                                    "re-copy or re-export the file")
    key = getattr(page, "keyframe", None) or page
    if int(key.compression) == 1 and len(counts) and int(sum(counts)) != int(key.nbytes):
        raise SequenceError(path, f"the file is damaged: an uncompressed image plane holds {int(sum(counts))} "
                            f"bytes where its size needs {int(key.nbytes)}", "re-copy or re-export the file")


def _check_unreferenced_tail(tif, path, size: int, n_pages: int) -> None:
    """A file without a description of its shape must end with its last plane.

    Without ImageJ, OME or tifffile metadata nothing records how many planes
    a file holds; a flipped byte in a next-page offset ends the page chain
    early and the stack reads silently shorter.  The planes left out are then
    bytes after the last referenced structure.
    """
    if tif.is_imagej or tif.is_ome or tif.is_shaped or n_pages == 0:
        return
    end, plane = 0, 0
    for k in range(n_pages):
        page = tif.pages[k]
        offs, counts = page.dataoffsets, page.databytecounts
        if len(counts):
            end = max(end, max(int(o) + int(c) for o, c in zip(offs, counts)))
            plane = max(plane, int(sum(counts)))
        tags = getattr(page, "tags", None)
        if tags is not None:
            end = max(end, int(page.offset) + 2 + 12 * len(tags) + 4)
            end = max([end] + [int(t.valueoffset) + int(t.valuebytecount) for t in tags.values()
                               if int(t.valuebytecount) > 4])
    if plane and size - end >= plane:
        raise SequenceError(path, f"the file holds {size - end} bytes after its last image plane (of {plane} "
                            f"bytes): its chain of {n_pages} planes is probably cut by damage",
                            "re-copy or re-export the file")


def _check_complete(tif, series, path) -> None:
    size = tif.filehandle.size
    n_pages = len(tif.pages)  # walks the whole IFD chain: a cut chain logs an error (caught by tiff_guard)
    _check_unreferenced_tail(tif, path, size, n_pages)
    plain = not (tif.is_imagej or tif.is_ome or tif.is_shaped)
    if plain and len(tif.series) > 1:
        shapes = [tuple(x.shape) for x in tif.series]
        raise SequenceError(path, f"the file holds {len(shapes)} image series of different shapes or types "
                            f"({', '.join(map(str, shapes[:3]))}): damaged, or not one stack",
                            "re-copy the file, or export one stack (all planes alike) per file")
    offsets = [int(p.offset) for p in series.pages if p is not None]
    if len(set(offsets)) != len(offsets):
        raise SequenceError(path, "the file is damaged: its metadata map two image planes to the same page",
                            "re-copy or re-export the file")
    if len(tif.series) == 1 and series.pages and series.pages[0] is not None:
        # the metadata (ImageJ "images=", tifffile's shape) must account for every plane the file holds
        first = series.pages[0]
        per_page = int(np.prod(first.shape)) if first.shape else 0
        planes = int(np.prod(series.shape)) // per_page if per_page else n_pages
        if planes != n_pages:
            raise SequenceError(path, f"the file is damaged: its metadata describe {planes} image planes, the file "
                                f"holds {n_pages}", "re-copy or re-export the file")
    ij = tif.imagej_metadata if tif.is_imagej else None
    if ij and int(ij.get("images", n_pages)) != n_pages:
        raise SequenceError(path, f"the file is truncated: ImageJ metadata announce {ij['images']} image planes "
                            f"but the file holds {n_pages}",
                            "re-copy or re-export the file; a truncated transfer is the usual cause")
    if series.dataoffset is not None:
        if series.dataoffset + series.nbytes > size:
            raise SequenceError(path, f"the file is truncated: image data need {series.dataoffset + series.nbytes} "
                                f"bytes but the file has {size}",
                                "re-copy or re-export the file; a truncated transfer is the usual cause")
        # contiguous data are read from the first plane's offset on: every plane's own offset must agree, and
        # the first plane's header must be sound (one flipped byte of StripOffsets shifts the whole stack)
        pages = [p for p in series.pages if p is not None]
        if len(pages) == 1 and n_pages > 1 and series.nbytes == n_pages * int(pages[0].nbytes):
            pages = [tif.pages[k] for k in range(n_pages)]   # an ImageJ stack: one series page, one IFD per plane
        if pages:
            _check_page_header(pages[0], pages[0].databytecounts, path)
            step = series.nbytes // max(len(pages), 1)
            for k, page in enumerate(pages):
                offs = page.dataoffsets
                if len(offs) and int(offs[0]) != int(series.dataoffset) + k * step:
                    raise SequenceError(path, "the file is damaged: its image planes are not where its header "
                                        "says", "re-copy or re-export the file")
        return
    end = 0
    spans = []
    for page in series.pages:
        if page is None:
            raise SequenceError(path, "the file is truncated or damaged: some image planes are missing",
                                "re-copy or re-export the file")
        offs, counts = page.dataoffsets, page.databytecounts
        if len(offs) and any(c == 0 for c in counts):
            raise SequenceError(path, "the file is damaged: an image plane has no data",
                                "re-copy or re-export the file")
        _check_page_header(page, counts, path)
        if len(offs):
            end = max(end, max(o + c for o, c in zip(offs, counts)))
            spans.extend((int(o), int(o) + int(c)) for o, c in zip(offs, counts))
    spans.sort()
    if any(b[0] < a[1] for a, b in zip(spans[:-1], spans[1:])):
        raise SequenceError(path, "the file is damaged: the data of two image planes overlap (a wrong strip offset)",
                            "re-copy or re-export the file")
    # nor may a plane's data overlap any page's header (a strip offset moved by a flipped bit reads a plane
    # shifted into the next page's header)
    heads = []
    fmt, fh = tif.tiff, tif.filehandle
    for k in range(n_pages):
        page = tif.pages[k]
        tags = getattr(page, "tags", None)
        if tags is None:   # a TiffFrame keeps no tags: its header's size from its own tag count
            fh.seek(int(page.offset))
            raw = fh.read(fmt.tagnosize)
            if len(raw) == fmt.tagnosize:
                n = struct.unpack(fmt.tagnoformat, raw)[0]
                heads.append((int(page.offset), int(page.offset) + fmt.tagnosize + fmt.tagsize * n + fmt.offsetsize))
        else:
            heads.append((int(page.offset), int(page.offset) + fmt.tagnosize + fmt.tagsize * len(tags)
                          + fmt.offsetsize))
            heads += [(int(t.valueoffset), int(t.valueoffset) + int(t.valuebytecount)) for t in tags.values()
                      if int(t.valuebytecount) > 4 and t.code not in (273, 279, 324, 325)]   # not the data offsets
    heads = sorted(set(heads))
    starts = [h[0] for h in heads]
    for a, b in spans:
        j = bisect.bisect_left(starts, b)   # headers starting before the span's end
        if j and heads[j - 1][1] > a:
            raise SequenceError(path, "the file is damaged: an image plane's data overlap a page header (a wrong "
                                "strip offset)", "re-copy or re-export the file")
    if end > size:
        raise SequenceError(path, f"the file is truncated: image data need {end} bytes but the file has {size}",
                            "re-copy or re-export the file; a truncated transfer is the usual cause")


def _ome_voxel(tif, path):
    try:
        root = ET.fromstring(tif.ome_metadata)
    except ET.ParseError as exc:
        raise SequenceError(path, f"the OME-XML metadata cannot be parsed ({exc})",
                            "pass voxel_um=(dz, dy, dx) and re-export the file") from None
    pixels = None
    for el in root.iter():
        if el.tag.endswith("Pixels"):
            pixels = el
            break
    if pixels is None:
        return (math.nan, math.nan, math.nan)
    # the pixel type is recorded twice, in the XML and in the page header: a damaged header shows
    ome_type = {"float": "float32", "double": "float64"}.get(pixels.get("Type", ""), pixels.get("Type"))
    page_type = np.dtype(tif.series[0].dtype).name
    if ome_type and ome_type in ("int8", "uint8", "int16", "uint16", "int32", "uint32", "float32", "float64") \
            and ome_type != page_type:
        raise SequenceError(path, f"the file is damaged: its OME metadata say {ome_type} pixels, its image header "
                            f"{page_type}", "re-copy or re-export the file")
    out = []
    for ax in ("Z", "Y", "X"):
        v = pixels.get(f"PhysicalSize{ax}")
        if v is None:
            out.append(math.nan)
            continue
        f = unit_factor(pixels.get(f"PhysicalSize{ax}Unit", "µm"), path) or math.nan
        try:
            out.append(float(v) * f)
        except ValueError:
            out.append(math.nan)
    return tuple(out)


def _tag_voxel(page, path):
    """(dy, dx) from the resolution tags, NaN where the file does not say."""
    tags = page.tags
    xr, yr = tags.get("XResolution"), tags.get("YResolution")
    unit_tag = tags.get("ResolutionUnit")
    unit = int(unit_tag.value) if unit_tag is not None else 2
    per = {2: 25400.0, 3: 1e4, 4: 1e3, 5: 1.0}.get(unit)  # inch, cm, mm, um (tifffile extensions)
    out = []
    for tag in (yr, xr):
        if tag is None:
            out.append(math.nan)
            continue
        num, den = tag.value if isinstance(tag.value, tuple) else (tag.value, 1)
        px_per_unit = num / den if den else 0.0
        if px_per_unit <= 0 or not math.isfinite(px_per_unit):
            out.append(math.nan)
        elif per is None:
            out.append(math.nan if px_per_unit == 1 else math.nan)
        else:
            out.append(per / px_per_unit)
    return tuple(out)


def _imagej_voxel(tif, page, path):
    ij = tif.imagej_metadata or {}
    factor = unit_factor(ij.get("unit"), path)
    tags = page.tags
    out = []
    for name in ("YResolution", "XResolution"):
        tag = tags.get(name)
        if tag is None or factor is None:
            out.append(math.nan)
            continue
        num, den = tag.value
        ppu = num / den if den else 0.0
        out.append(factor / ppu if ppu > 0 else math.nan)
    dz = ij.get("spacing")
    dz = float(dz) * factor if (dz is not None and factor is not None) else math.nan
    return (dz, out[0], out[1])


def normalise_axes(axes: str, shape: tuple, path, *, explicit: bool) -> tuple[str, tuple]:
    """Validate tifffile/zarr axes and return them in canonical form.

    Canonical axes are a subset of ``T``, ``C``, ``Z`` in any order followed by
    ``YX``.  ``S`` (samples) counts as a channel axis; size-1 axes of unknown
    meaning are dropped.
    """
    axes = axes.upper()
    if len(axes) != len(shape):
        raise SequenceError(path, f"axes {axes!r} do not match the data shape {shape}",
                            "give one axis letter per dimension, e.g. axes='TZYX'")
    if any(s == 0 for s in shape):
        raise SequenceError(path, f"the data have a zero-size axis (shape {shape}, axes {axes!r})",
                            "the file holds no image data; re-export it")
    keep_axes, keep_shape = [], []
    for a, s in zip(axes, shape):
        if a == "S":
            a = "C"
        if a not in "TCZYX":
            if s == 1:
                continue
            how = ("pass the stored order with --axes (command line, e.g. --axes TZYX for a file of taps of stacks, "
                   "--axes CZYX for one tap with channels; Python: open_sequence(..., axes='TZYX'))"
                   if not explicit else "use only the letters T, C, Z, Y, X")
            raise SequenceError(path, f"axis {a!r} of size {s} in axes {axes!r} has no known meaning",
                                f"{how}, or write the file with axes metadata "
                                "(tifffile.imwrite(..., imagej=True, metadata={'axes': 'ZYX'}))")
        keep_axes.append(a)
        keep_shape.append(s)
    ax = "".join(keep_axes)
    if len(set(ax)) != len(ax):
        raise SequenceError(path, f"axes {axes!r} repeat a letter", "give each axis once, e.g. axes='TZYX'")
    if not ax.endswith("YX"):
        where = "X before Y" if ax.endswith("XY") else "the image axes Y, X are not the last two"
        raise SequenceError(path, f"wrong axis order {axes!r}: {where}",
                            "store the data as (T, Z, Y, X) with Y then X last, or pass the true order "
                            "with axes='...'")
    return ax, tuple(keep_shape)


def inspect_tiff(path: Path, *, axes: str | None = None) -> TiffInfo:
    """Read the header of one TIFF file (no pixel data)."""
    import tifffile

    with tiff_guard(path, "open"):
        with tifffile.TiffFile(path) as tif:
            if not tif.series:
                raise SequenceError(path, "the TIFF file holds no image series", "re-export the file")
            series = tif.series[0]
            _check_complete(tif, series, path)
            raw_axes, raw_shape = series.axes, tuple(series.shape)
            assumed_z = False
            if not axes and tif.is_shaped and len(raw_axes) >= 2 and set(raw_axes) <= set("QIYX"):
                # tifffile's own files store planes of shape[-2:]; its axis guess moves Y and X where a
                # dimension has size 1 ('YQX' for (2, 1, 1)): the last two are the image rows and columns
                raw_axes = "Q" * (len(raw_axes) - 2) + "YX"
            if not axes and len(raw_axes) == 3 and raw_axes[1:] == "YX" and raw_axes[0] in "IQ" \
                    and raw_shape[0] > 1:
                # a plain 3D TIFF without axis metadata (tifffile.imwrite(path, stack)'s default): a stack
                raw_axes, assumed_z = "Z" + raw_axes[1:], True
            if axes:
                raw_axes = axes.upper()
                full_axes = series.get_axes(False)
                if len(axes) != len(raw_shape) and len(axes) == len(full_axes):
                    # unit dimensions tifffile squeezed away: the letters apply to the full shape, provided the
                    # image rows and columns fall where the file stores them
                    if all(raw_axes.find(a) == full_axes.find(a) for a in "YX"):
                        raw_shape = tuple(series.get_shape(False))
            ax, shape = normalise_axes(raw_axes, raw_shape, path, explicit=axes is not None)
            page = series.pages[0] if series.pages else tif.pages[0]
            if tif.is_ome:
                kind, vox = "ome-tiff", _ome_voxel(tif, path)
            elif tif.is_imagej:
                kind, vox = "imagej", _imagej_voxel(tif, page, path)
            else:
                kind = "tiff"
                dy, dx = _tag_voxel(page, path)
                vox = (math.nan, dy, dx)
            memmappable = bool(series.dataoffset is not None and page.is_contiguous and
                               (series.dtype.byteorder in "=|" or series.dtype.isnative))
            dtype = np.dtype(series.dtype)
    if dtype.kind not in "uif" or dtype.itemsize > 8:
        raise SequenceError(path, f"pixel type {dtype} is not a grey-level type",
                            "export single-channel integer or float images")
    return TiffInfo(raw_axes, raw_shape, ax, shape, dtype, vox, kind, memmappable, assumed_z)


def select_planes(arr, info: TiffInfo, *, t: int, channel: int | None) -> np.ndarray:
    """Image ``t`` (and ``channel``) of a stored array, as a (Z, Y, X) or (Y, X) copy."""
    key, kept = [], []
    for a in info.raw_axes:
        a = "C" if a == "S" else a
        if a == "T":
            key.append(t)
        elif a == "C":
            key.append(channel or 0)
        elif a in "ZYX":
            key.append(slice(None))
            kept.append(a)
        else:  # unit axis of unknown meaning
            key.append(0)
    data = np.asarray(arr[tuple(key)])
    perm = [kept.index(a) for a in "ZYX" if a in kept]
    return np.array(data.transpose(perm), copy=True)


class TiffFileSource(_Source):
    """Images of one multi-dimensional TIFF: tap t = index along its T axis.

    Uncompressed contiguous files are memory-mapped; others are read plane by
    plane through tifffile's zarr interface, so only one tap is in memory.
    """

    def __init__(self, path: Path, info: TiffInfo, *, channel: int | None):
        self.path = Path(path)
        self._info = info
        ax = info.axes
        self.n = info.shape[ax.index("T")] if "T" in ax else 1
        self._channel = channel
        self.shape = tuple(info.shape[ax.index(a)] for a in "ZYX" if a in ax)
        self.dtype = info.dtype
        self._arr = None
        self._fh = None

    def __getstate__(self):
        d = self.__dict__.copy()
        d["_arr"] = d["_fh"] = None
        return d

    def _array(self):
        if self._arr is None:
            import tifffile
            import zarr

            with tiff_guard(self.path, "open"):
                if self._info.memmappable:
                    arr = tifffile.memmap(self.path, series=0, mode="r")
                else:
                    self._fh = tifffile.TiffFile(self.path)
                    arr = zarr.open_array(self._fh.series[0].aszarr(), mode="r")
                if tuple(arr.shape) != tuple(self._info.raw_shape):
                    arr = np.asarray(arr).reshape(self._info.raw_shape)  # unit axes squeezed differently
            self._arr = arr
        return self._arr

    def read(self, i: int) -> np.ndarray:
        arr = self._array()
        with tiff_guard(self.path, "read"):
            return select_planes(arr, self._info, t=i, channel=self._channel)

    def close(self):
        if self._fh is not None:
            self._fh.close()
        self._fh = None
        self._arr = None

    def __del__(self):
        self.close()


class TiffFolderSource(_Source):
    """One TIFF file per tap."""

    def __init__(self, path: Path, files: list[Path], infos: list[TiffInfo], shape, dtype):
        self.path = Path(path)
        self.files = list(files)
        self.infos = list(infos)
        self.n = len(files)
        self.shape = tuple(shape)
        self.dtype = np.dtype(dtype)

    def read(self, i: int) -> np.ndarray:
        import tifffile

        f, info = self.files[i], self.infos[i]
        with tiff_guard(f, "read"):
            with tifffile.TiffFile(f) as tif:
                series = tif.series[0]
                _check_complete(tif, series, f)
                data = np.asarray(series.asarray())
            if data.shape != tuple(info.raw_shape):
                data = data.reshape(info.raw_shape)
            return select_planes(data, info, t=0, channel=0)


_INT_RE = re.compile(r"(\d+)")


def tap_numbers_from_names(files: list[Path], folder) -> list[int]:
    """Tap number of each file from its name: the one integer field that varies between names."""
    tokens = [_INT_RE.split(f.stem) for f in files]
    if len(files) == 1:
        nums = [int(t) for t in tokens[0][1::2]]
        return [nums[-1] if nums else 0]
    lengths = {len(t) for t in tokens}
    if len(lengths) == 1:
        n = lengths.pop()
        varying = [k for k in range(1, n, 2) if len({t[k] for t in tokens}) > 1]
        fixed_text_ok = all(len({t[k] for t in tokens}) == 1 for k in range(0, n, 2))
        if len(varying) == 1 and fixed_text_ok:
            return [int(t[varying[0]]) for t in tokens]
    raise SequenceError(folder, "cannot tell the tap number from the file names (e.g. "
                        f"{files[0].name!r}, {files[1].name!r}): they must differ in exactly one number",
                        "name the files like tap_0000.tif, tap_0001.tif, ... or put the taps in one "
                        "multi-dimensional TIFF")


def list_tiff_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir()
                  if p.is_file() and p.suffix.lower() in TIFF_SUFFIXES and not p.name.startswith("."))


def open_tiff_folder(folder: Path, *, axes: str | None):
    """Inspect every file of a per-tap folder; returns (source, taps, voxel, kind)."""
    files = list_tiff_files(folder)
    if not files:
        others = sorted(p.name for p in folder.iterdir())[:5]
        raise SequenceError(folder, "the folder holds no .tif/.tiff files" + (f" (found {others})" if others else " (it is empty)"),
                            "point to the folder with one TIFF per tap, or to a single TIFF or zarr store")
    taps = tap_numbers_from_names(files, folder)
    if len(set(taps)) != len(taps):
        dup = sorted({t for t in taps if taps.count(t) > 1})[:5]
        raise SequenceError(folder, f"several files have the same tap number {dup}",
                            "keep one file per tap number")
    order = np.argsort(taps, kind="stable")
    files = [files[i] for i in order]
    taps = [taps[i] for i in order]
    infos = [inspect_tiff(f, axes=axes) for f in files]
    first = infos[0]
    for f, info in zip(files, infos):
        if "T" in info.axes and info.shape[info.axes.index("T")] > 1:
            raise SequenceError(f, f"a per-tap file holds several time points (axes {info.axes!r})",
                                "keep one tap per file, or open the multi-dimensional file on its own")
        if "C" in info.axes and info.shape[info.axes.index("C")] > 1:
            raise SequenceError(f, f"per-tap files with several channels are not supported (axes {info.raw_axes!r}, "
                                f"shape {info.raw_shape})",
                                "export the fluid channel only; if the planes are the Z slices of one stack "
                                "(a 3- or 4-slice stack is often stored as RGB), pass --axes ZYX")
    def spatial(info):
        return tuple(s for a, s in zip(info.axes, info.shape) if a in "ZYX")
    for f, info in zip(files, infos):
        if len(spatial(info)) != len(spatial(first)):
            raise SequenceError(f, f"2D and 3D files are mixed: this one is {len(spatial(info))}D "
                                f"({spatial(info)}), {files[0].name} is {len(spatial(first))}D ({spatial(first)})",
                                "keep only stacks or only single sections in one sequence folder")
        if spatial(info) != spatial(first) or info.dtype != first.dtype:
            raise SequenceError(f, f"taps differ in shape or pixel type: {spatial(info)} {info.dtype} here, "
                                f"{spatial(first)} {first.dtype} in {files[0].name}",
                                "all taps of a sequence must have the same shape and pixel type; crop or convert them")
        same = all((math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-6)
                   for a, b in zip(info.voxel_um, first.voxel_um))
        if not same:
            raise SequenceError(f, f"taps differ in voxel size: {info.voxel_um} here, {first.voxel_um} in {files[0].name}",
                                "re-export the files with one voxel size, or set voxel_um in sequence.json")
    src = TiffFolderSource(folder, files, infos, spatial(first), first.dtype)
    return src, taps, first.voxel_um, "tiff-folder"
