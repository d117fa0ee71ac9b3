"""Property-based tests: random shapes, dtypes and corrupted bytes give correct data or a clear error."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import tifffile
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import tapjump.acquisition as aq

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
DTYPES = st.sampled_from([np.uint8, np.uint16, np.float32])
FORMATS = st.sampled_from(["tiff-folder", "zarr", "imagej", "ome-tiff"])
SUFFIX = {"tiff-folder": "s", "zarr": "s.zarr", "imagej": "s.tif", "ome-tiff": "s.ome.tif"}


@st.composite
def sequences(draw):
    ndim = draw(st.sampled_from([2, 3]))
    shape = tuple(draw(st.lists(st.integers(2, 9), min_size=ndim, max_size=ndim)))
    if ndim == 3:  # a one-slice stack is a section (writers refuse it; see test_one_slice_stack_refused)
        shape = (draw(st.integers(2, 6)),) + shape[1:]
    dtype = draw(DTYPES)
    n = draw(st.integers(1, 4))
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    if np.dtype(dtype).kind == "f":
        imgs = [rng.normal(0, 1e3, shape).astype(dtype) for _ in range(n)]
    else:
        imgs = [rng.integers(0, np.iinfo(dtype).max, shape, dtype=dtype, endpoint=True) for _ in range(n)]
    return imgs


def _tmpdir():
    return Path(tempfile.mkdtemp(prefix="tapjump-prop-"))


@SETTINGS
@given(imgs=sequences(), fmt=FORMATS, dz=st.floats(0.1, 50), dxy=st.floats(0.05, 20))
def test_random_sequences_roundtrip(imgs, fmt, dz, dxy):
    d = _tmpdir()
    try:
        vox = (dz if imgs[0].ndim == 3 else float("nan"), dxy, dxy * 1.5)
        out = d / SUFFIX[fmt]
        aq.write_sequence(out, imgs, taps=range(len(imgs)), voxel_um=vox, format=fmt)
        seq = aq.open_sequence(out)
        assert len(seq) == len(imgs) and seq.shape == imgs[0].shape
        for got, want in zip(seq, imgs):
            np.testing.assert_array_equal(got, want)
        np.testing.assert_allclose(seq.voxel_um[1:], vox[1:], rtol=1e-6)
    finally:
        shutil.rmtree(d)


def _read_all(path):
    seq = aq.open_sequence(path, voxel_um=(1.0, 1.0, 1.0))
    return [seq[i] for i in range(len(seq))], seq


def _write_folder(d, imgs, compression):
    for t, im in enumerate(imgs):
        tifffile.imwrite(d / f"tap_{t:03d}.tif", im, imagej=True, compression=compression,
                         resolution=(1.0, 1.0), metadata={"axes": "ZYX", "spacing": 1.0, "unit": "um"})


def _folder_with_raw_tap(compression):
    """A folder of three per-tap files; returns it, the images, the middle tap's path and its bytes."""
    imgs = [np.random.default_rng(k).integers(0, 60000, (3, 12, 10), dtype=np.uint16) for k in range(3)]
    d = _tmpdir()
    _write_folder(d, imgs, compression)
    f = d / "tap_001.tif"
    return d, imgs, f, bytearray(f.read_bytes())


@SETTINGS
@given(data=st.data(), compression=st.sampled_from([None, "zlib"]))
def test_corrupted_header_bytes_in_folder(data, compression):
    """Flip bytes outside the pixel data of one tap: the result is exact or a SequenceError."""
    d, imgs, f, raw = _folder_with_raw_tap(compression)
    try:
        with tifffile.TiffFile(f) as tif:
            pixel_ranges = [(o, o + c) for p in tif.pages for o, c in zip(p.dataoffsets, p.databytecounts)]
        header = [i for i in range(len(raw)) if not any(a <= i < b for a, b in pixel_ranges)]
        picks = data.draw(st.lists(st.sampled_from(header), min_size=1, max_size=6))
        for i in picks:
            raw[i] = data.draw(st.integers(0, 255))
        f.write_bytes(bytes(raw))
        try:
            got, _ = _read_all(d)
        except aq.SequenceError as exc:
            assert "Fix:" in str(exc)
            return
        for g, w in zip(got, imgs):
            np.testing.assert_array_equal(g, w)
    finally:
        shutil.rmtree(d)


@SETTINGS
@given(data=st.data(), fmt=st.sampled_from(["imagej", "ome-tiff", "tiff-folder"]),
       compression=st.sampled_from([None, "zlib"]))
def test_truncation_anywhere_is_an_error_or_exact(data, fmt, compression):
    imgs = [np.random.default_rng(k).integers(0, 255, (2, 16, 16), dtype=np.uint8) for k in range(3)]
    d = _tmpdir()
    try:
        out = d / SUFFIX[fmt]
        aq.write_sequence(out, imgs, taps=[0, 1, 2], voxel_um=(1, 1, 1), format=fmt, compression=compression)
        f = out / "tap_00001.tif" if fmt == "tiff-folder" else out
        raw = f.read_bytes()
        cut = data.draw(st.integers(0, len(raw) - 1))
        f.write_bytes(raw[:cut])
        try:
            got, _ = _read_all(out)
        except aq.SequenceError as exc:
            assert str(f) in str(exc) and "Fix:" in str(exc)
            return
        # only a cut inside trailing tag values of the last IFD can leave every pixel intact
        assert cut > len(raw) - 64, f"truncating {f.name} at {cut}/{len(raw)} bytes was not detected"
        for g, w in zip(got, imgs):
            np.testing.assert_array_equal(g, w)
    finally:
        shutil.rmtree(d)


@SETTINGS
@given(blob=st.binary(min_size=0, max_size=600), prefix=st.sampled_from([b"", b"II*\x00", b"MM\x00*", b"II+\x00"]))
def test_random_bytes_never_crash(blob, prefix):
    d = _tmpdir()
    try:
        f = d / "random.tif"
        f.write_bytes(prefix + blob)
        with pytest.raises(aq.SequenceError):
            _read_all(f)
    finally:
        shutil.rmtree(d)


@SETTINGS
@given(data=st.data())
def test_corrupted_zarr_metadata(data):
    imgs = [np.full((2, 4, 4), k, np.uint16) for k in range(2)]
    d = _tmpdir()
    try:
        out = d / "s.zarr"
        aq.write_sequence(out, imgs, taps=[0, 1], voxel_um=(1, 1, 1), format="zarr")
        target = data.draw(st.sampled_from([out / "zarr.json", out / "0" / "zarr.json"]))
        raw = bytearray(target.read_bytes())
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
        target.write_bytes(bytes(raw))
        try:
            got, _ = _read_all(out)
        except aq.SequenceError as exc:
            assert str(out) in str(exc)
            return
        for g, w in zip(got, imgs):
            np.testing.assert_array_equal(g, w)
    finally:
        shutil.rmtree(d)


@pytest.mark.parametrize("compression,byte,value", [("zlib", 46, 0), (None, 90, 113), (None, 90, 0)])
def test_damaged_ifd_found_by_hypothesis_is_refused(compression, byte, value):
    """Examples hypothesis found: the Compression tag turned into a second ImageWidth (a zlib plane read
    as raw pixels), and StripOffsets moved by 1 and by 112 bytes (planes read shifted or from the header)."""
    d, imgs, f, raw = _folder_with_raw_tap(compression)
    try:
        raw[byte] = value
        f.write_bytes(bytes(raw))
        with pytest.raises(aq.SequenceError, match="damaged"):
            _read_all(d)
    finally:
        shutil.rmtree(d)
