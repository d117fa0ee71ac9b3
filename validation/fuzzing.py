"""The fuzz campaign: generated malformed inputs against every reader and command (``tapjump bench fuzz``).

Each *family* draws cases with hypothesis, builds the input in a fresh
folder, runs a reader or a console command on it and checks the invariants a
user's data are owed:

* **no traceback**: a bad input ends in a :class:`~tapjump.errors.TapjumpError`
  (a reader) or one ``error:`` line and exit code 2 (a command);
* **no silent wrong answer**: whatever is read equals what was written (a
  flipped byte inside raw pixel data, which no file format can detect, may
  change at most the pixels it touches);
* **no file of the user's lost or touched**: inputs and foreign files are
  byte-identical afterwards, and no temporary or partial file is left;
* **resume = uninterrupted**: a run interrupted at a random point and resumed
  writes the same tables as a run that was never interrupted.

Families: ``tiff`` (single files and per-tap folders: shapes from 1 pixel to
5D, eight pixel types, NaN and inf, four writers, truncation, flipped bytes,
garbage, wrong options), ``sidecar`` (random ``sequence.json``), ``zarr``
(damaged stores), ``taplog`` (random accelerometer CSVs), ``cli`` (every
command that reads or writes user paths, with random options and output
paths that are files, foreign folders or the input) and ``resume``.

The test suite runs a few dozen cases per family (``tests/core/test_fuzz.py``);
``tapjump bench fuzz --cases 10000`` (:mod:`tapjump.validation.bench.fuzz`) runs the campaign and writes
``fuzz.json`` (counts per family) and ``failures.txt`` (each broken
invariant with its traceback).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import os
import shutil
import signal
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["FAMILIES", "Campaign", "FuzzConfig", "InvariantBroken", "run_campaign", "run_family"]

#: The families and their share of a campaign's cases.
FAMILIES = {"tiff": 0.42, "sidecar": 0.15, "zarr": 0.13, "taplog": 0.12, "cli": 0.17, "resume": 0.01}

VOXEL = (48.0, 24.0, 24.0)          # the small scenes: D = 600 µm is 25 voxels wide
SHAPE = (16, 64, 64)


class InvariantBroken(AssertionError):
    """A fuzz case broke an invariant (a silent wrong answer, a touched file, a partial file)."""


class CaseTimeout(BaseException):
    """A case ran past its time limit (a hang is a failure too)."""


@dataclass
class FuzzConfig:
    """Parameters of ``tapjump bench fuzz``.

    Attributes
    ----------
    cases : int
        Total number of generated cases, shared between the families by :data:`FAMILIES`.
    seed : int
        Hypothesis seed: the same seed draws the same cases.
    families : tuple of str
        Families to run.
    case_timeout_s : float
        Wall-clock limit of one case, seconds.
    """

    cases: int = 10_000
    seed: int = 0
    families: tuple = tuple(FAMILIES)
    case_timeout_s: float = 120.0

    def per_family(self) -> dict:
        share = {f: FAMILIES[f] for f in self.families}
        total = sum(share.values())
        return {f: max(3, round(self.cases * s / total)) for f, s in share.items()}


# ----------------------------------------------------------------------------------------------------------
# helpers

def _snapshot(root: Path) -> dict:
    """{relative path: sha256} of every file under ``root`` (or of ``root`` itself)."""
    if root.is_file():
        return {root.name: hashlib.sha256(root.read_bytes()).hexdigest()}
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _leftovers(root: Path) -> list[str]:
    """Temporary files of tapjump's atomic writes left under ``root``."""
    return [p.relative_to(root).as_posix() for p in root.rglob(".*") if ".tmp" in p.name or ".old-" in p.name]


def _bead_stack(seed: int, shape=SHAPE, voxel=VOXEL) -> np.ndarray:
    """A uint16 stack of four dark beads in bright noisy fluid."""
    from tapjump.tracking.geometry import Geometry
    from tapjump.tracking.refine import model_image

    rng = np.random.default_rng(seed)
    c = np.array([[300.0, 380.0 + 700 * i, 380.0 + 700 * j] for i in range(2) for j in range(2)])
    c += rng.normal(0, 2.0, c.shape)
    f = np.clip(1 - model_image(shape, c, np.full(4, 300.0), Geometry(voxel, psf_sigma_um=(voxel[0], voxel[1]))), 0, 1)
    img = 1000.0 + 2000.0 * f + rng.normal(0, 1, shape) * np.sqrt(100 + 4000 * f)
    return np.round(img).astype(np.uint16)


def _plain_taps(folder: Path, seeds) -> Path:
    """A folder of metadata-less per-tap TIFFs of :func:`_bead_stack` images, one per seed."""
    import tifffile

    folder.mkdir(parents=True)
    for t, seed in enumerate(seeds):
        tifffile.imwrite(folder / f"tap_{t}.tif", _bead_stack(seed))
    return folder


@contextlib.contextmanager
def _time_limit(seconds: float):
    if seconds <= 0 or not hasattr(signal, "SIGALRM"):
        yield
        return

    def _raise(signum, frame):
        raise CaseTimeout(f"the case ran past {seconds:g} s")

    old = signal.signal(signal.SIGALRM, _raise)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _read_all(seq):
    return [seq[i] for i in range(len(seq))]


def _check_sequence(seq, where):
    """Invariants of any sequence that opened: shapes, dtypes, voxel sizes, taps."""
    imgs = _read_all(seq)
    for img in imgs:
        if img.shape != tuple(seq.shape) or img.dtype != seq.dtype:
            raise InvariantBroken(f"{where}: an image of shape {img.shape} {img.dtype} in a sequence of "
                                  f"{seq.shape} {seq.dtype}")
    vox = seq.voxel_um
    need = vox[1:] if seq.is_section else vox
    if not all(math.isfinite(v) and v > 0 for v in need):
        raise InvariantBroken(f"{where}: opened with voxel size {vox}")
    taps = np.asarray(seq.taps)
    if len(taps) != len(imgs) or np.any(np.diff(taps) <= 0):
        raise InvariantBroken(f"{where}: tap numbers {taps.tolist()} for {len(imgs)} images")
    return imgs


def _open_checked(path, where, **kw):
    """Open ``path`` and read every image under :func:`_check_sequence`; None where it is refused."""
    from tapjump.acquisition import open_sequence
    from tapjump.errors import TapjumpError

    try:
        seq = open_sequence(path, **kw)
        return seq, _check_sequence(seq, where)
    except TapjumpError:
        return None


def _compare(imgs, expected, allowed_diff: int, where):
    if len(imgs) != len(expected):
        raise InvariantBroken(f"{where}: {len(imgs)} images read where {len(expected)} were written")
    bad = 0
    for got, want in zip(imgs, expected):
        if got.shape != want.shape:
            raise InvariantBroken(f"{where}: read an image of shape {got.shape} where {want.shape} was written")
        same = (got == want) | (np.isnan(got) & np.isnan(want) if got.dtype.kind == "f" else False)
        bad += int(np.count_nonzero(~same))
    if bad > allowed_diff:
        raise InvariantBroken(f"{where}: {bad} voxels read differ from those written (at most {allowed_diff} "
                              "may, under flipped pixel bytes)")


def _mutate(path: Path, rng_draw) -> tuple[str, int]:
    """Damage a file as transfers and disks do; returns (kind, number of flipped bytes)."""
    import hypothesis.strategies as st

    kind = rng_draw(st.sampled_from(["none", "none", "truncate", "flip", "garbage", "empty", "text"]))
    raw = path.read_bytes()
    if kind == "truncate" and len(raw) > 1:
        cut = rng_draw(st.integers(1, len(raw) - 1))
        path.write_bytes(raw[:cut])
    elif kind == "flip" and raw:
        n = rng_draw(st.integers(1, 3))
        b = bytearray(raw)
        for _ in range(n):
            at = rng_draw(st.integers(0, len(b) - 1))
            b[at] ^= rng_draw(st.integers(1, 255))
        path.write_bytes(bytes(b))
        return kind, n
    elif kind == "garbage":
        path.write_bytes(bytes(rng_draw(st.binary(min_size=0, max_size=400))))
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("time,accel\n0,1\n")
    return kind, 0


# ----------------------------------------------------------------------------------------------------------
# families: each returns an outcome ("read" / "refused" / "ok") or raises InvariantBroken

DTYPES = ["uint8", "uint16", "int16", "uint32", "float32", "float64"]


def case_tiff(draw, work: Path) -> str:
    """One TIFF input (a file or a per-tap folder), maybe damaged, opened with honest or wrong options."""
    import hypothesis.strategies as st
    import tifffile


    dims = draw(st.sampled_from(["1px", "2d", "3d", "3d", "4d", "5d", "zero"]))
    dtype = np.dtype(draw(st.sampled_from(DTYPES)))
    small = st.integers(1, 9)
    if dims == "1px":
        shape, axes = (1, 1), "YX"
    elif dims == "2d":
        shape, axes = (draw(small), draw(small)), "YX"
    elif dims == "3d":
        shape, axes = (draw(st.integers(2, 5)), draw(small), draw(small)), "ZYX"
    elif dims == "4d":
        shape, axes = (draw(st.integers(1, 3)), draw(st.integers(2, 4)), draw(small), draw(small)), "TZYX"
    elif dims == "5d":
        shape, axes = (draw(st.integers(1, 3)), draw(st.integers(2, 3)), draw(st.integers(2, 4)), draw(small),
                       draw(small)), "TCZYX"
    else:
        shape, axes = (0, draw(small), draw(small)), "ZYX"
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    if dtype.kind == "f":
        arr = rng.normal(100, 20, shape).astype(dtype)
        if arr.size and draw(st.booleans()):
            flat = arr.reshape(-1)
            flat[rng.integers(0, flat.size, 2)] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    else:
        info = np.iinfo(dtype)
        arr = rng.integers(max(info.min, -1000), min(info.max, 60000), shape, endpoint=True).astype(dtype)
    writer = draw(st.sampled_from(["plain", "nometa", "imagej", "ome", "zlib"]))
    if writer == "imagej" and (dtype.name not in ("uint8", "uint16", "float32") or "C" in axes):
        writer = "plain"
    layout = draw(st.sampled_from(["file", "folder"])) if axes in ("ZYX", "YX") else "file"
    n_files = draw(st.integers(1, 3)) if layout == "folder" else 1

    def write(path, a, ax):
        kw = {"ome": False}
        if writer == "nometa":
            kw["metadata"] = None
        elif writer == "imagej":
            kw.update(imagej=True, metadata={"axes": ax})
        elif writer == "ome":
            kw.update(ome=True, metadata={"axes": ax})
        elif writer == "zlib":
            kw["compression"] = "zlib"
        try:
            tifffile.imwrite(path, a, photometric="minisblack", **kw)
        except ValueError:    # tifffile cannot describe this shape in that flavour: a plain file instead
            tifffile.imwrite(path, a, photometric="minisblack", ome=False)

    written = []
    if layout == "folder":
        target = work / "taps"
        target.mkdir()
        for k in range(n_files):
            a = (arr + k).astype(dtype) if arr.size else arr
            write(target / f"tap_{k:03d}.tif", a, axes)
            written.append(a)
        victim = target / f"tap_{draw(st.integers(0, n_files - 1)):03d}.tif"
    else:
        target = work / draw(st.sampled_from(["stack.tif", "stack.ome.tif", "stack.tiff"]))
        write(target, arr, axes)
        written.append(arr)
        victim = target
    mutation, flipped = _mutate(victim, draw)

    honest = draw(st.booleans())
    kw: dict = {"voxel_um": (24.0, 12.0, 12.0)}
    if honest:
        if axes in ("TZYX", "TCZYX") and writer in ("plain", "nometa", "zlib"):
            kw["axes"] = axes
        if "C" in axes:
            kw["channel"] = draw(st.integers(0, shape[1] - 1))
    else:
        bad = draw(st.sampled_from(["voxel", "axes", "channel", "diameter"]))
        if bad == "voxel":
            kw["voxel_um"] = draw(st.sampled_from([(-24.0, 12.0, 12.0), (0.0, 1.0, 1.0), (math.nan, math.nan, 1.0),
                                                   (1.0, 2.0), (math.inf, 1.0, 1.0), ("a", 1, 1)]))
        elif bad == "axes":
            kw["axes"] = draw(st.text(alphabet="TCZYXQIS", min_size=0, max_size=6))
        elif bad == "channel":
            kw["channel"] = draw(st.sampled_from([-1, 99, True, "0", 1.5]))
        else:
            kw["diameter_um"] = draw(st.sampled_from([-600.0, 0.0, math.nan, math.inf]))
    where = f"tiff {dims} {dtype} {writer} {layout} mutation={mutation} options={kw}"
    opened = _open_checked(target, where, **kw)
    if opened is None:
        return "refused"
    seq, imgs = opened
    if not honest:
        return "read"
    # what should have been read
    expected = []
    if axes in ("ZYX", "YX"):
        for a in written:
            a2 = a.reshape(a.shape[1:]) if (a.ndim == 3 and a.shape[0] == 1) else a
            expected.append(a2)
    elif axes == "TZYX":
        expected = [arr[t] for t in range(arr.shape[0])]
    else:
        c = kw.get("channel", 0)
        expected = [arr[t, c] for t in range(arr.shape[0])]
    if seq.meta.z_direction == "down":
        expected = [e[::-1] for e in expected]
    allowed = flipped if (mutation == "flip" and writer != "zlib") else 0
    if mutation in ("truncate", "garbage", "empty", "text"):
        allowed = 0
    _compare(imgs, expected, allowed, where)
    return "read"


def _json_values():
    import hypothesis.strategies as st

    scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                        st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
    return st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                        max_leaves=8)


SIDECAR_KEYS = ["voxel_um", "diameter_um", "taps", "gamma", "origin_um", "z_scale", "channel", "z_floor_um",
                "container", "z_direction", "provenance"]


def case_sidecar(draw, work: Path) -> str:
    """A valid per-tap folder with a random ``sequence.json`` beside its TIFFs."""
    import hypothesis.strategies as st
    import tifffile


    folder = work / "taps"
    folder.mkdir()
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    written = [rng.integers(0, 4000, (3, 6, 7)).astype(np.uint16) for _ in range(2)]
    for k, a in enumerate(written):
        tifffile.imwrite(folder / f"tap_{k}.tif", a, photometric="minisblack")
    form = draw(st.sampled_from(["keys", "keys", "any", "bytes"]))
    if form == "keys":   # a sound sidecar with up to three keys given random values
        side = {"voxel_um": [24.0, 12.0, 12.0], "diameter_um": 600}
        side.update(draw(st.dictionaries(st.sampled_from(SIDECAR_KEYS), _json_values(), max_size=3)))
        if draw(st.booleans()):
            side["voxel_um"] = draw(st.sampled_from([[24, 12, 12], [1, 1], [-1, 2, 2], [None, 1, 1], "24,12,12",
                                                     [1e308, 1, 1], [0, 1, 1]]))
        text = json.dumps(side, allow_nan=True)
    elif form == "any":
        text = json.dumps(draw(_json_values()), allow_nan=True)
    else:
        text = draw(st.binary(max_size=200)).decode("latin-1")
    (folder / "sequence.json").write_text(text, encoding="latin-1")
    where = f"sidecar {text[:120]!r}"
    opened = _open_checked(folder, where)
    if opened is None:
        return "refused"
    seq, imgs = opened
    d = seq.meta.diameter_um
    if d is not None and not (math.isfinite(d) and d > 0):
        raise InvariantBroken(f"{where}: opened with bead diameter {d}")
    if seq.meta.gamma is not None and len(seq.meta.gamma) != len(seq):
        raise InvariantBroken(f"{where}: {len(seq.meta.gamma)} Gamma values for {len(seq)} images")
    if not all(math.isfinite(v) for v in seq.origin_um):
        raise InvariantBroken(f"{where}: origin {seq.origin_um}")
    expected = [a[::-1] if seq.meta.z_direction == "down" else a for a in written]
    _compare(imgs, expected, 0, where)
    return "read"


def case_zarr(draw, work: Path) -> str:
    """A store written by tapjump, then damaged: chunks deleted, cut or flipped, metadata rewritten."""
    import hypothesis.strategies as st

    from tapjump.acquisition import write_sequence

    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    n = draw(st.integers(1, 3))
    dtype = draw(st.sampled_from(["uint8", "uint16", "float32"]))
    shape = (draw(st.integers(2, 4)), 5, 6)
    written = [rng.integers(0, 200, shape).astype(dtype) for _ in range(n)]
    store = write_sequence(work / "s.zarr", written, taps=range(n), voxel_um=(24.0, 12.0, 12.0), format="zarr")
    files = sorted(p for p in store.rglob("*") if p.is_file())
    meta = [p for p in files if p.suffix == ".json" or p.name.startswith(".z")]
    chunks = [p for p in files if p not in meta]
    kind = draw(st.sampled_from(["none", "delete_chunk", "cut_chunk", "flip_chunk", "meta_json", "meta_bytes",
                                 "delete_meta"]))
    if kind == "delete_chunk" and chunks:
        draw(st.sampled_from(chunks)).unlink()
    elif kind == "cut_chunk" and chunks:
        c = draw(st.sampled_from(chunks))
        raw = c.read_bytes()
        c.write_bytes(raw[: draw(st.integers(0, max(0, len(raw) - 1)))])
    elif kind == "flip_chunk" and chunks:
        c = draw(st.sampled_from(chunks))
        b = bytearray(c.read_bytes())
        if b:
            b[draw(st.integers(0, len(b) - 1))] ^= draw(st.integers(1, 255))
        c.write_bytes(bytes(b))
    elif kind == "meta_json" and meta:
        m = draw(st.sampled_from(meta))
        doc = json.loads(m.read_text())
        if isinstance(doc, dict) and doc:
            key = draw(st.sampled_from(sorted(doc)))
            doc[key] = draw(_json_values())
        m.write_text(json.dumps(doc, allow_nan=True))
    elif kind == "meta_bytes" and meta:
        m = draw(st.sampled_from(meta))
        m.write_bytes(draw(st.binary(max_size=100)))
    elif kind == "delete_meta" and meta:
        draw(st.sampled_from(meta)).unlink()
    where = f"zarr {dtype} {shape} x {n} damage={kind}"
    opened = _open_checked(store, where)
    if opened is None:
        return "refused"
    seq, imgs = opened
    if kind in ("none", "delete_chunk", "cut_chunk"):
        expected = [a[::-1] if seq.meta.z_direction == "down" else a for a in written]
        _compare(imgs, expected, 0, where)
    return "read"


def case_taplog(draw, work: Path) -> str:
    """A random accelerometer CSV: headers, units lines, numbers, NaN, text, missing columns."""
    import hypothesis.strategies as st

    from tapjump.acquisition.taplog import read_taplog
    from tapjump.errors import TapjumpError

    header = draw(st.sampled_from(["time_s,accel_g", "time_s,accel_g", "t [ms],a [g]", "time,accel", "a,b,c", "",
                                   "time_s"]))
    units = draw(st.sampled_from(["", "", "# units: s, g\n", "# units: time=ms, accel=m/s^2\n",
                                  "# units: parsec\n"]))
    kind = draw(st.sampled_from(["taps", "random", "text"]))
    lines = []
    if kind == "taps":
        n = draw(st.integers(0, 4000))
        t = np.arange(n) * 1e-3
        period = draw(st.floats(0.02, 0.5))
        amp = draw(st.floats(-1, 8, allow_nan=False))    # downward pulses of amp g: the taps (amp < 0: none)
        a = 1.0 - amp * np.exp(-(((t % period) - 0.01) / 0.002) ** 2)
        a += np.random.default_rng(n).normal(0, 0.05, n)
        if n and draw(st.integers(0, 3)) == 0:
            a[np.random.default_rng(n + 1).integers(0, n, 3)] = np.nan
        lines = [f"{ti:.6f},{ai:.5f}" for ti, ai in zip(t, a)]
    elif kind == "random":
        cells = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers().map(str),
                          st.text(alphabet="0123456789.,-eE ;x", max_size=6))
        lines = [",".join(draw(st.lists(cells, min_size=0, max_size=3))) for _ in range(draw(st.integers(0, 30)))]
    else:
        lines = [draw(st.text(max_size=40)).replace("\r", "") for _ in range(draw(st.integers(0, 5)))]
    path = work / "accel.csv"
    path.write_text(units + (header + "\n" if header else "") + "\n".join(lines) + "\n", encoding="utf-8",
                    errors="surrogatepass")
    opts = draw(st.sampled_from([{}, {"time_unit": "s", "accel_unit": "g"}, {"time_unit": "parsec"},
                                 {"time_col": 7}, {"accel_col": "nope"}]))
    where = f"taplog header={header!r} {kind} options={opts}"
    try:
        log = read_taplog(path, **opts)
    except TapjumpError:
        return "refused"
    tab = log.table
    if len(tab):
        if not np.all(np.isfinite(tab["t_s"])) or np.any(np.diff(tab["t_s"].to_numpy()) <= 0):
            raise InvariantBroken(f"{where}: tap times not finite and increasing: {tab['t_s'].tolist()[:5]}")
        if not np.all(np.isfinite(tab["gamma"])):
            raise InvariantBroken(f"{where}: non-finite Gamma {tab['gamma'].tolist()[:5]}")
    return "read"


class _CliPool:
    """Inputs shared by the ``cli`` cases, made once: a plain sequence, its tracked output, foreign files."""

    def __init__(self, root: Path):
        import tifffile

        from tapjump.cli import main

        self.root = root
        self.seq = _plain_taps(root / "seq", seeds=range(2))
        self.foreign = root / "foreign"
        self.foreign.mkdir()
        (self.foreign / "notes.txt").write_text("lab notes")
        tifffile.imwrite(self.foreign / "raw.tif", np.zeros((2, 4, 4), np.uint16))
        self.afile = root / "results.csv"
        self.afile.write_text("a,b\n1,2\n")
        self.badtif = root / "cut.tif"
        tifffile.imwrite(self.badtif, _bead_stack(0))
        self.badtif.write_bytes(self.badtif.read_bytes()[:5000])
        self.nantif = root / "nan.tif"
        a = _bead_stack(0).astype(np.float32)
        a[2, 3, 4] = np.nan
        tifffile.imwrite(self.nantif, a)
        self.table = root / "beads.csv"
        self.table.write_text("tap,particle,x_um,y_um,z_um\n0,0,400,400,300\n0,1,1100,400,300\n"
                              "1,0,400,400,300\n1,1,1100,402,300\n")
        self.tracked = root / "tracked"
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            rc = main(["track", str(self.seq), "--out", str(self.tracked), "--voxel-um", ",".join(map(str, VOXEL)),
                       "--diameter-um", "600", "--psf-um", "48,24", "-q"])
        if rc != 0:
            raise RuntimeError("the fuzz pool's sequence could not be tracked")
        self.guarded = [self.seq, self.foreign, self.afile, self.badtif, self.nantif, self.table, self.tracked]
        self.before = {str(p): _snapshot(p) for p in self.guarded}

    #: new files a command may add inside the pool: ``analyze``'s documented default output
    ALLOWED_NEW = ("tracked/analysis/",)

    def check_untouched(self, where):
        """Every file of the pool unchanged; new files only where a command's default output goes (then removed)."""
        for p in self.guarded:
            before = self.before[str(p)]
            now = _snapshot(p) if p.exists() else {}
            changed = [k for k, h in before.items() if now.get(k) != h]
            if changed:
                raise InvariantBroken(f"{where}: {p.name}/{changed[0]} was changed or removed, and this command did "
                                      "not make it")
            new = [k for k in now if k not in before]
            rel = [f"{p.name}/{k}" for k in new]
            bad = [r for r in rel if not r.startswith(self.ALLOWED_NEW)]
            if bad:
                raise InvariantBroken(f"{where}: wrote {bad[0]} into a folder it did not make")
        extra = self.root / "tracked" / "analysis"
        if extra.exists():
            shutil.rmtree(extra)
        left = _leftovers(self.root)
        if left:
            raise InvariantBroken(f"{where}: temporary files left behind: {left[:3]}")


NUMBERS = ["1", "2", "0", "-1", "-24,12,12", "24,12,12", "48,24,24", "nan", "inf", "1e9", "abc", "", "0.5",
           "2,4,4", "auto", "48,24", "-0.1", "3,3"]

COMMAND_OPTIONS = {
    "track": {"--voxel-um": NUMBERS, "--diameter-um": NUMBERS, "--psf-um": NUMBERS, "--axes": ["ZYX", "TZYX",
              "QQ", "yx", ""], "--channel": NUMBERS, "--stride": ["1", "2", "0", "-1", "x"], "--fit-bin": NUMBERS,
              "--floor-um": NUMBERS, "--fast": None, "--cold": None, "--csv": None, "--overwrite": None},
    "analyze": {"--diameter-um": NUMBERS, "--set": ["layer_D=2", "layer_D=-1", "nope=1", "bootstrap=0",
                "fit_ranges=[[1,5]]", "layer_D", "=3"], "--no-gallery": None, "--overwrite": None,
                "--taplog": ["POOL:afile", "POOL:missing", "POOL:table"], "--seq": ["POOL:seq", "POOL:missing",
                                                                                      "POOL:afile"]},
    "jumps": {"--threshold": NUMBERS, "--ratio": NUMBERS, "--cage": ["0", "2", "-3", "x"], "--overwrite": None},
    "convert": {"--to": ["zarr", "imagej", "ome-tiff", "tiff-folder", "png"], "--voxel-um": NUMBERS,
                "--axes": ["ZYX", "TZYX", "Q"], "--overwrite": None},
    "render": {"--preset": ["ideal", "realistic", "section", "nope", "POOL:afile"], "--set": [
               "photons=50", "voxel_um=[96,48,48]", "photons=-1", "voxel_um=[0,1,1]", "nope=2", "dtype=uint8"],
               "--taps": ["0:2", "5:9", "a", "0", "1,0"], "--seed": ["1", "-1", "x"], "--diameter-um": NUMBERS,
               "--voxel-um": ["96,48,48", "-1,1,1", "1,1"], "--overwrite": None},
    "validate": {"--overwrite": None},
    "view": {},
    "simulate": {"--n": ["8", "16", "0", "-4", "x", "nan"], "--taps": ["1", "2", "0", "-1", "x"],
                 "--eps": ["0.05", "-1", "nan", "x", "0"], "--seed": ["0", "-3", "x"]},
}


def _commands() -> list[str]:
    """The commands drawn: ``view`` only where it can open a window (no napari, or a display)."""
    import importlib.util

    names = sorted(COMMAND_OPTIONS)
    if importlib.util.find_spec("napari") is not None and not os.environ.get("DISPLAY"):
        names.remove("view")    # Qt aborts the process without a display
    return names


def _cli_argv(draw, pool: _CliPool, work: Path) -> tuple[list[str], Path | None]:
    import hypothesis.strategies as st

    command = draw(st.sampled_from(_commands()))
    sane = draw(st.integers(0, 3)) == 0     # a quarter of the cases: a sound input and a new output
    inputs = {"seq": pool.seq, "tracked": pool.tracked, "foreign": pool.foreign, "afile": pool.afile,
              "missing": pool.root / "missing", "badtif": pool.badtif, "nantif": pool.nantif, "table": pool.table}
    sound = {"track": "seq", "analyze": "tracked", "jumps": "tracked", "convert": "seq", "render": "table",
             "validate": "seq", "view": "tracked", "simulate": "seq"}
    src = inputs[sound[command] if sane else draw(st.sampled_from(sorted(inputs)))]
    outs = {"new": work / "out", "nested": work / "a" / "b", "afile": pool.afile, "foreign": pool.foreign,
            "seq": pool.seq, "tracked": pool.tracked, "input": src, "above": pool.root,
            "under_file": pool.afile / "out"}
    out_key = "new" if sane else draw(st.sampled_from(sorted(outs)))
    out = outs[out_key]

    def value(v):
        if isinstance(v, str) and v.startswith("POOL:"):
            return str(inputs[v[5:]])
        return v

    argv = [command]
    if command != "simulate":
        argv.append(str(src))
    if command == "convert":
        argv.append(str(out if out_key != "new" else work / draw(st.sampled_from(["o.zarr", "o.tif", "o.ome.tif",
                                                                                   "o"]))))
    elif command != "view" and (command in ("track", "jumps", "render", "simulate") or draw(st.booleans())):
        argv += ["--out", str(out)]
    opts = COMMAND_OPTIONS[command]
    for name in draw(st.lists(st.sampled_from(sorted(opts)), max_size=3, unique=True)) if opts else []:
        vals = opts[name]
        if vals is None:
            argv.append(name)
        else:
            argv += [name, value(draw(st.sampled_from(vals)))]
    if command == "track" and "--voxel-um" not in argv and (sane or draw(st.booleans())):
        argv += ["--voxel-um", "48,24,24", "--psf-um", "48,24"]
    if command in ("track", "analyze", "render", "simulate"):
        argv.append("-q")
    if command == "simulate" and "--n" not in argv:
        argv += ["--n", "8"]
    if command == "simulate" and "--taps" not in argv:
        argv += ["--taps", "1"]
    return argv, out


@contextlib.contextmanager
def _no_event_loop():
    """``tapjump view`` opens its window and returns at once (napari's event loop is not entered), then closes."""
    try:
        import napari
    except ImportError:
        yield
        return
    real = napari.run
    napari.run = lambda *a, **k: None
    try:
        yield
    finally:
        napari.run = real
        napari.Viewer.close_all()


def case_cli(draw, work: Path, pool: _CliPool) -> str:
    """One console command with random inputs, options and output path."""
    from tapjump.cli import main

    argv, _ = _cli_argv(draw, pool, work)
    where = "tapjump " + " ".join(argv)
    err, stdout = io.StringIO(), io.StringIO()
    code = None
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(stdout), _no_event_loop():
        try:
            code = main(argv)
        except SystemExit as exc:      # argparse: a usage error
            code = exc.code
    text = err.getvalue()
    if "Traceback" in text or "Traceback" in stdout.getvalue():
        raise InvariantBroken(f"{where}: printed a traceback:\n{text[-2000:]}")
    if code not in (0, 2):
        raise InvariantBroken(f"{where}: exit code {code!r}")
    if code == 2 and "error" not in text:
        raise InvariantBroken(f"{where}: exit code 2 without an error line")
    pool.check_untouched(where)
    if _leftovers(work):
        raise InvariantBroken(f"{where}: temporary files left behind: {_leftovers(work)[:3]}")
    return "ok" if code == 0 else "refused"


class _ResumePool:
    """A three-tap sequence and its uninterrupted tracking, the reference for the ``resume`` cases."""

    def __init__(self, root: Path):
        from tapjump.tracking import TrackConfig, track
        from tapjump.tracking.config import preset_changes

        self.root = root
        self.seq = _plain_taps(root / "seq", seeds=range(10, 13))
        base = TrackConfig(diameter_um=600.0, psf_sigma_um=(48.0, 24.0))
        self.configs = {"default": base, "fast": base.replace(**preset_changes(fast=True)),
                        "cold": base.replace(warm_start=False)}
        self.reference = {}
        for name, cfg in self.configs.items():
            ref = track(self.open(), root / f"reference-{name}", config=cfg, progress=False)
            self.reference[name] = (ref.positions, ref.jumps)

    def open(self):
        from tapjump.acquisition import open_sequence
        from tapjump.errors import notes_to

        with notes_to(lambda message: None):
            return open_sequence(self.seq, voxel_um=VOXEL)


def case_resume(draw, work: Path, pool: _ResumePool) -> str:
    """Interrupt ``track`` at a random write or tap, resume it, and compare with the uninterrupted run."""
    import hypothesis.strategies as st
    import pandas as pd

    import tapjump.tracking.pipeline as pl

    where_kind = draw(st.sampled_from(["before_write", "inside_write", "locate"]))
    k = draw(st.integers(1, 16))
    setting = draw(st.sampled_from(sorted(pool.configs)))
    config = pool.configs[setting]
    out = work / "trk"
    calls = {"n": 0}
    real_path, real_text, real_locate = pl.atomic_path, pl.atomic_write_text, pl.locate_stack

    def tick():
        calls["n"] += 1
        return calls["n"] == k

    @contextlib.contextmanager
    def path_hook(final, **kw):
        if where_kind == "before_write" and tick():
            raise KeyboardInterrupt
        with real_path(final, **kw) as tmp:
            yield tmp
            if where_kind == "inside_write" and tick():
                raise KeyboardInterrupt

    def text_hook(path, text):
        if where_kind == "before_write" and tick():
            raise KeyboardInterrupt
        real_text(path, text)

    def locate_hook(*a, **kw):
        if where_kind == "locate" and tick():
            raise KeyboardInterrupt
        return real_locate(*a, **kw)

    pl.atomic_path, pl.atomic_write_text, pl.locate_stack = path_hook, text_hook, locate_hook
    interrupted = False
    try:
        pl.track(pool.open(), out, config=config, progress=False)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        pl.atomic_path, pl.atomic_write_text, pl.locate_stack = real_path, real_text, real_locate
    where = f"resume ({setting} settings) after an interruption {where_kind} #{k}"
    if _leftovers(work):
        raise InvariantBroken(f"{where}: temporary files left behind: {_leftovers(work)[:3]}")
    res = pl.track(pool.open(), out, config=config, progress=False)
    ref_pos, ref_jumps = pool.reference[setting]
    for name, got, want in (("positions", res.positions, ref_pos), ("jumps", res.jumps, ref_jumps)):
        disk = pd.read_parquet(out / f"{name}.parquet")
        for table in (got, disk):
            if list(table.columns) != list(want.columns) or len(table) != len(want):
                raise InvariantBroken(f"{where}: {name} differ from the uninterrupted run's in shape")
            num = [c for c in want.columns if pd.api.types.is_numeric_dtype(want[c])]
            if len(want) and not np.allclose(table[num].to_numpy(float), want[num].to_numpy(float), atol=1e-9,
                                             equal_nan=True):
                raise InvariantBroken(f"{where}: {name} differ from the uninterrupted run's")
    return "resumed" if interrupted else "ok"


# ----------------------------------------------------------------------------------------------------------
# running

@dataclass
class Campaign:
    """Counts of one family's run."""

    family: str
    cases: int = 0
    outcomes: dict = None
    failures: list = None
    seconds: float = 0.0

    def __post_init__(self):
        self.outcomes = self.outcomes or {}
        self.failures = self.failures or []

    def row(self) -> dict:
        kinds = {}
        for f in self.failures:
            kinds[f["kind"]] = kinds.get(f["kind"], 0) + 1
        return {"family": self.family, "cases": self.cases, **{f"outcome_{k}": v for k, v in
                                                                  sorted(self.outcomes.items())},
                "tracebacks": kinds.get("traceback", 0), "broken_invariants": kinds.get("invariant", 0),
                "timeouts": kinds.get("timeout", 0), "seconds": round(self.seconds, 1)}


def run_family(family: str, n: int, *, seed: int = 0, raise_on_failure: bool = False, timeout_s: float = 120.0,
               work: Path | None = None, progress=None) -> Campaign:
    """Run ``n`` generated cases of one family.

    Parameters
    ----------
    family : str
        One of :data:`FAMILIES`.
    n : int
        Number of cases.
    seed : int
        Hypothesis seed.
    raise_on_failure : bool
        Let the first failure propagate, so that hypothesis shrinks it and
        reports the smallest failing case (the test suite); otherwise every
        failure is recorded and the campaign goes on (the bench).
    timeout_s : float
        Limit of one case, seconds.
    work : path-like, optional
        Scratch folder (default: a temporary one, removed afterwards).
    progress : callable, optional
        Called after each case.

    Returns
    -------
    Campaign
    """
    import warnings

    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hseed
    from hypothesis import strategies as st

    from tapjump.errors import ReadingNote, notes_to

    if family not in FAMILIES:
        raise ValueError(f"family {family!r}: choose from {sorted(FAMILIES)}")
    camp = Campaign(family)
    own = work is None
    root = Path(tempfile.mkdtemp(prefix=f"tapjump-fuzz-{family}-")) if own else Path(work)
    t0 = time.perf_counter()
    try:
        pool = None
        if family == "cli":
            pool = _CliPool(root / "pool")
        elif family == "resume":
            pool = _ResumePool(root / "pool")
        fn = {"tiff": case_tiff, "sidecar": case_sidecar, "zarr": case_zarr, "taplog": case_taplog,
              "cli": case_cli, "resume": case_resume}[family]
        counter = {"i": 0}

        phases = [Phase.generate, Phase.shrink] if raise_on_failure else [Phase.generate]

        @hseed(seed)
        @settings(max_examples=n, deadline=None, database=None, phases=phases, derandomize=False,
                  suppress_health_check=list(HealthCheck))
        @given(st.data())
        def one(data):
            counter["i"] += 1
            case_dir = root / f"case-{counter['i']:06d}"
            case_dir.mkdir(parents=True)
            try:
                with _time_limit(timeout_s), warnings.catch_warnings(), notes_to(lambda message: None):
                    warnings.simplefilter("ignore")
                    warnings.simplefilter("ignore", ReadingNote)
                    args = (data.draw, case_dir) + ((pool,) if pool is not None else ())
                    outcome = fn(*args)
                camp.outcomes[outcome] = camp.outcomes.get(outcome, 0) + 1
                camp.cases += 1
            except Exception as exc:
                if raise_on_failure:
                    raise
                kind = "invariant" if isinstance(exc, InvariantBroken) else "traceback"
                camp.failures.append({"kind": kind, "case": counter["i"], "message": str(exc)[:2000],
                                      "traceback": traceback.format_exc()[-4000:]})
                camp.cases += 1
            except CaseTimeout as exc:
                if raise_on_failure:
                    raise
                camp.failures.append({"kind": "timeout", "case": counter["i"], "message": str(exc),
                                      "traceback": ""})
                camp.cases += 1
            finally:   # (a draw hypothesis cuts short is not a case)
                shutil.rmtree(case_dir, ignore_errors=True)
                if progress is not None:
                    progress()

        one()
    finally:
        camp.seconds = time.perf_counter() - t0
        if own:
            shutil.rmtree(root, ignore_errors=True)
    return camp


def run_campaign(config: FuzzConfig, out, *, progress: bool = True) -> list[Campaign]:
    """Run every family of ``config`` and write ``fuzz.json`` and ``failures.txt`` into ``out``.

    Returns
    -------
    list of Campaign
    """
    import platform

    from tapjump.files import atomic_write_text
    from tapjump.outputs import make_manifest, prepare_folder

    out = Path(out)
    prepare_folder(out, make_manifest("bench fuzz", {}, {"cases": config.cases, "seed": config.seed,
                                                         "families": list(config.families)}), overwrite=True)
    sizes = config.per_family()
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=sum(sizes.values()), unit="case", desc="fuzz")
    camps = []
    try:
        for fam, n in sizes.items():
            if bar is not None:
                bar.set_postfix_str(fam)
            camps.append(run_family(fam, n, seed=config.seed, timeout_s=config.case_timeout_s,
                                    progress=(lambda: bar.update(1)) if bar is not None else None))
    finally:
        if bar is not None:
            bar.close()
    rows = [c.row() for c in camps]
    report = {"machine": f"{platform.machine()}, {os.cpu_count()} cores", "config": {
        "cases": config.cases, "seed": config.seed, "families": list(config.families)}, "families": rows,
        "total": {"cases": sum(r["cases"] for r in rows), "tracebacks": sum(r["tracebacks"] for r in rows),
                  "broken_invariants": sum(r["broken_invariants"] for r in rows),
                  "timeouts": sum(r["timeouts"] for r in rows)}}
    atomic_write_text(out / "fuzz.json", json.dumps(report, indent=2) + "\n")
    lines = []
    for c in camps:
        for f in c.failures:
            lines += [f"== {c.family} case {f['case']} ({f['kind']}): {f['message']}", f["traceback"], ""]
    atomic_write_text(out / "failures.txt", "\n".join(lines) or "no failure\n")
    return camps
