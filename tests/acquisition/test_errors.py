"""Bad input gets a SequenceError naming the file, the problem and the fix."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import tifffile

import tapjump.acquisition as aq


def _ij(path, data, axes, spacing=1.0, res=1.0):
    tifffile.imwrite(path, data, imagej=True, resolution=(res, res),
                     metadata={"axes": axes, "spacing": spacing, "unit": "um"})


def _stack(shape=(3, 8, 8), dtype=np.uint16, seed=0):
    return np.random.default_rng(seed).integers(0, 200, shape).astype(dtype)


def assert_names(err, path):
    msg = str(err.value)
    assert str(path) in msg and "Fix:" in msg


def test_missing_path(tmp_path):
    with pytest.raises(aq.SequenceError, match="no such file or folder") as e:
        aq.open_sequence(tmp_path / "nope")
    assert_names(e, tmp_path / "nope")


def test_empty_folder(tmp_path):
    with pytest.raises(aq.SequenceError, match=r"holds no \.tif/\.tiff files \(it is empty\)") as e:
        aq.open_sequence(tmp_path)
    assert_names(e, tmp_path)


def test_folder_without_tiffs_lists_what_it_found(tmp_path):
    (tmp_path / "a.png").write_bytes(b"x")
    with pytest.raises(aq.SequenceError, match=r"found \['a.png'\]"):
        aq.open_sequence(tmp_path)


@pytest.mark.parametrize("cut", [0.5, 0.9, 0.99])
def test_truncated_single_tiff(tmp_path, cut):
    f = tmp_path / "t.tif"
    _ij(f, _stack((4, 3, 32, 32)), "TZYX")
    raw = f.read_bytes()
    f.write_bytes(raw[: int(len(raw) * cut)])
    with pytest.raises(aq.SequenceError, match="truncated") as e:
        seq = aq.open_sequence(f)
        [seq[i] for i in range(len(seq))]
    assert_names(e, f)


def test_truncated_file_in_folder(tmp_path):
    for t in range(3):
        _ij(tmp_path / f"tap_{t}.tif", _stack(seed=t), "ZYX")
    f = tmp_path / "tap_1.tif"
    f.write_bytes(f.read_bytes()[:-200])
    with pytest.raises(aq.SequenceError, match="truncated") as e:
        aq.open_sequence(tmp_path)
    assert_names(e, f)


def test_truncated_compressed_tiff(tmp_path):
    f = tmp_path / "c.tif"
    tifffile.imwrite(f, _stack((3, 4, 64, 64)), imagej=True, compression="zlib", metadata={"axes": "TZYX"})
    raw = f.read_bytes()
    f.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(aq.SequenceError, match="truncated|damaged|cannot"):
        seq = aq.open_sequence(f, voxel_um=(1, 1, 1))
        [seq[i] for i in range(len(seq))]


def test_unreadable_bytes(tmp_path):
    f = tmp_path / "junk.tif"
    f.write_bytes(b"this is not a tiff at all" * 10)
    with pytest.raises(aq.SequenceError, match="cannot open this TIFF file") as e:
        aq.open_sequence(f)
    assert_names(e, f)


def test_taps_of_different_shapes(tmp_path):
    _ij(tmp_path / "tap_0.tif", _stack((3, 8, 8)), "ZYX")
    _ij(tmp_path / "tap_1.tif", _stack((3, 8, 9)), "ZYX")
    with pytest.raises(aq.SequenceError, match=r"taps differ in shape or pixel type: \(3, 8, 9\)") as e:
        aq.open_sequence(tmp_path)
    assert_names(e, tmp_path / "tap_1.tif")


def test_taps_of_different_dtypes(tmp_path):
    _ij(tmp_path / "tap_0.tif", _stack(dtype=np.uint16), "ZYX")
    _ij(tmp_path / "tap_1.tif", _stack(dtype=np.uint8), "ZYX")
    with pytest.raises(aq.SequenceError, match="uint8 here, .* uint16 in tap_0.tif"):
        aq.open_sequence(tmp_path)


def test_2d_and_3d_mixed(tmp_path):
    _ij(tmp_path / "tap_0.tif", _stack((3, 8, 8)), "ZYX")
    _ij(tmp_path / "tap_1.tif", _stack((8, 8)), "YX")
    with pytest.raises(aq.SequenceError, match="2D and 3D files are mixed") as e:
        aq.open_sequence(tmp_path)
    assert_names(e, tmp_path / "tap_1.tif")


def test_voxel_sizes_differ_between_taps(tmp_path):
    _ij(tmp_path / "tap_0.tif", _stack(), "ZYX", res=1.0)
    _ij(tmp_path / "tap_1.tif", _stack(), "ZYX", res=2.0)
    with pytest.raises(aq.SequenceError, match="taps differ in voxel size"):
        aq.open_sequence(tmp_path)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("fmt,suffix", [("tiff-folder", "s"), ("zarr", "s.zarr"), ("ome-tiff", "s.ome.tif")])
def test_nan_or_inf_voxels(tmp_path, bad, fmt, suffix):
    good = np.ones((2, 4, 4), np.float32)
    # writers refuse non-finite data ...
    with pytest.raises(aq.SequenceError, match="NaN or infinite"):
        aq.write_sequence(tmp_path / suffix, [good, np.full_like(good, bad)], taps=[0, 1], voxel_um=(1, 1, 1), format=fmt)
    assert not (tmp_path / suffix).exists()
    # ... and readers refuse files that hold them
    data = np.stack([good, good])
    data[1, 1, 2, 3] = bad
    f = tmp_path / "nan.tif"
    _ij(f, data, "TZYX")
    seq = aq.open_sequence(f)
    np.testing.assert_array_equal(seq[0], good)
    with pytest.raises(aq.SequenceError, match="tap 1 holds 1 NaN or infinite voxels") as e:
        seq[1]
    assert_names(e, f)


def test_missing_voxel_size_names_the_option(tmp_path):
    f = tmp_path / "novox.tif"
    tifffile.imwrite(f, _stack((2, 3, 8, 8)), metadata={"axes": "TZYX"}, photometric="minisblack")
    with pytest.raises(aq.SequenceError, match=r"voxel size is not in the file's metadata.*voxel_um=\(dz, dy, dx\)"
                       r".*--voxel-um dz,dy,dx.*sequence\.json") as e:
        aq.open_sequence(f)
    assert_names(e, f)
    assert aq.open_sequence(f, voxel_um=(2, 1, 1)).voxel_um == (2.0, 1.0, 1.0)


def test_imagej_stack_without_spacing_misses_dz(tmp_path):
    f = tmp_path / "nodz.tif"
    tifffile.imwrite(f, _stack((2, 3, 8, 8)), imagej=True, resolution=(2.0, 2.0), metadata={"axes": "TZYX", "unit": "um"})
    with pytest.raises(aq.SequenceError, match=r"unknown dz\)"):
        aq.open_sequence(f)


@pytest.mark.parametrize("axes,match", [("TZXY", "X before Y"), ("YXZ", "not the last two"),
                                        ("QQYX", "has no known meaning"), ("TTYX", "repeat a letter")])
def test_wrong_axis_order(tmp_path, axes, match):
    f = tmp_path / "axes.tif"
    data = _stack((2, 3, 8, 9)) if len(axes) == 4 else _stack((8, 9, 3))
    tifffile.imwrite(f, data, metadata={"axes": axes}, photometric="minisblack")
    with pytest.raises(aq.SequenceError, match=match) as e:
        aq.open_sequence(f, voxel_um=(1, 1, 1))
    assert_names(e, f)


def test_axes_override_fixes_unknown_axes(tmp_path):
    f = tmp_path / "q.tif"
    data = _stack((2, 3, 8, 9))
    tifffile.imwrite(f, data, photometric="minisblack")  # no axes metadata
    seq = aq.open_sequence(f, voxel_um=(1, 1, 1), axes="TZYX")
    np.testing.assert_array_equal(seq[1], data[1])


def test_zero_size_axis(tmp_path):
    import zarr

    arr = zarr.create_array(str(tmp_path / "z.zarr"), shape=(0, 3, 4, 4), dtype="uint8", chunks=(1, 3, 4, 4))
    assert arr.shape[0] == 0
    with pytest.raises(aq.SequenceError, match="zero-size axis") as e:
        aq.open_sequence(tmp_path / "z.zarr", voxel_um=(1, 1, 1))
    assert_names(e, tmp_path / "z.zarr")


def test_zarr_missing_chunk_is_not_silently_padded(tmp_path):
    out = tmp_path / "s.zarr"
    aq.write_sequence(out, [_stack(seed=k) for k in range(3)], taps=[0, 1, 2], voxel_um=(1, 1, 1), format="zarr")
    chunk = next(p for p in (out / "0").rglob("*") if p.is_file() and p.name != "zarr.json")
    chunk.unlink()
    with pytest.raises(aq.SequenceError, match="only 2 of its 3 chunks") as e:
        aq.open_sequence(out)
    assert_names(e, out)


def test_zarr_corrupted_chunk(tmp_path):
    out = tmp_path / "s.zarr"
    aq.write_sequence(out, [_stack(seed=k) for k in range(2)], taps=[0, 1], voxel_um=(1, 1, 1), format="zarr")
    chunks = sorted(p for p in (out / "0").rglob("*") if p.is_file() and p.name != "zarr.json")
    chunks[1].write_bytes(b"\x00garbage" * 4)
    seq = aq.open_sequence(out)
    with pytest.raises(aq.SequenceError, match="tap image 1: chunk 0/c/1/0/0/0 is cut or damaged") as e:
        seq[1]
    assert_names(e, out)


def test_zarr_cut_chunk_is_refused_not_decoded_into_garbage(tmp_path):
    """Blosc decodes a cut chunk without an error; the header's compressed size gives it away."""
    out = tmp_path / "s.zarr"
    imgs = [_stack(seed=k) for k in range(2)]
    aq.write_sequence(out, imgs, taps=[0, 1], voxel_um=(1, 1, 1), format="zarr")
    chunk = min(p for p in (out / "0").rglob("*") if p.is_file() and p.name != "zarr.json")
    raw = chunk.read_bytes()
    seq = aq.open_sequence(out)
    np.testing.assert_array_equal(seq[0], imgs[0])
    for cut in (13, 16, len(raw) // 2, len(raw) - 1):
        chunk.write_bytes(raw[:cut])
        with pytest.raises(aq.SequenceError, match=r"tap image 0: chunk .* is cut or damaged \(\d+ bytes where"):
            aq.open_sequence(out)[0]
    chunk.write_bytes(raw)
    np.testing.assert_array_equal(aq.open_sequence(out)[0], imgs[0])


def test_bad_sidecar(tmp_path):
    aq.write_sequence(tmp_path / "s", [_stack()], taps=[0], voxel_um=(1, 1, 1))
    side = tmp_path / "s" / "sequence.json"
    side.write_text("{not json")
    with pytest.raises(aq.SequenceError, match="not valid JSON") as e:
        aq.open_sequence(tmp_path / "s")
    assert_names(e, side)
    side.write_text(json.dumps({"voxel_size": [1, 1, 1]}))
    with pytest.raises(aq.SequenceError, match=r"unknown sidecar keys \['voxel_size'\]"):
        aq.open_sequence(tmp_path / "s")
    side.write_text(json.dumps({"voxel_um": [1, -1, 1]}))
    with pytest.raises(aq.SequenceError, match="must be positive"):
        aq.open_sequence(tmp_path / "s")
    side.write_text(json.dumps({"gamma": [1, 2]}))
    with pytest.raises(aq.SequenceError, match="'gamma' has 2 values for 1 images"):
        aq.open_sequence(tmp_path / "s", voxel_um=(1, 1, 1))


def test_ambiguous_file_names(tmp_path):
    for name in ("a_1_2.tif", "a_2_3.tif"):
        _ij(tmp_path / name, _stack(), "ZYX")
    with pytest.raises(aq.SequenceError, match="differ in exactly one number"):
        aq.open_sequence(tmp_path)


def test_duplicate_tap_numbers(tmp_path):
    for name in ("tap_1.tif", "tap_01.tif"):
        _ij(tmp_path / name, _stack(), "ZYX")
    with pytest.raises(aq.SequenceError, match=r"same tap number \[1\]"):
        aq.open_sequence(tmp_path)


def test_unknown_format(tmp_path):
    f = tmp_path / "x.png"
    f.write_bytes(b"x")
    with pytest.raises(aq.SequenceError, match="unknown sequence format '.png'"):
        aq.open_sequence(f)


def test_vendor_reader_missing_or_broken(tmp_path):
    f = tmp_path / "broken.czi"
    f.write_bytes(b"no czi here")
    with pytest.raises(aq.SequenceError, match=r"broken\.czi.*(cannot open the CZI|needs the pylibCZIrw)"):
        aq.open_sequence(f)


def test_czi_roundtrip(tmp_path):
    pyczi = pytest.importorskip("pylibCZIrw.czi", reason="the optional vendor extra is not installed")
    f = tmp_path / "t.czi"
    data = _stack((2, 3, 16, 20))
    with pyczi.create_czi(str(f), exist_ok=True) as w:
        for t in range(2):
            for z in range(3):
                w.write(data=data[t, z], plane={"T": t, "Z": z, "C": 0})
        w.write_metadata(scale_x=0.5e-6, scale_y=0.5e-6, scale_z=2e-6)
    seq = aq.open_sequence(f)
    assert len(seq) == 2 and seq.voxel_um == pytest.approx((2.0, 0.5, 0.5))
    for t in range(2):
        np.testing.assert_array_equal(seq[t], data[t])


def test_writer_errors_leave_nothing(tmp_path):
    imgs = [_stack((3, 4, 4)), _stack((3, 4, 5))]
    for fmt, name in [("tiff-folder", "a"), ("zarr", "a.zarr"), ("imagej", "a.tif"), ("ome-tiff", "a.ome.tif")]:
        with pytest.raises(aq.SequenceError, match="image 1 is"):
            aq.write_sequence(tmp_path / name, iter(imgs), taps=[0, 1], voxel_um=(1, 1, 1), format=fmt)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(aq.SequenceError, match="2 images for 3 tap numbers"):
        aq.write_sequence(tmp_path / "b", iter(imgs[:1] * 2), taps=[0, 1, 2], voxel_um=(1, 1, 1))
    with pytest.raises(aq.SequenceError, match="not strictly increasing"):
        aq.write_sequence(tmp_path / "b", imgs, taps=[1, 1], voxel_um=(1, 1, 1))
    with pytest.raises(aq.SequenceError, match="dz is NaN"):
        aq.write_sequence(tmp_path / "b", imgs[:1], taps=[0], voxel_um=(math.nan, 1, 1))
    assert list(tmp_path.iterdir()) == []


def test_existing_output_is_kept_on_failure(tmp_path):
    out = tmp_path / "keep"
    aq.write_sequence(out, [_stack()], taps=[0], voxel_um=(1, 1, 1))
    before = sorted(p.name for p in out.iterdir())

    def boom():
        yield _stack()
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        aq.write_sequence(out, boom(), taps=[0, 1], voxel_um=(1, 1, 1))
    assert sorted(p.name for p in out.iterdir()) == before
    assert [p.name for p in tmp_path.iterdir()] == ["keep"]


def test_one_slice_stack_refused(tmp_path):
    with pytest.raises(aq.SequenceError, match=r"one-slice stack \(1, 4, 4\) is a single section"):
        aq.write_sequence(tmp_path / "one", [np.zeros((1, 4, 4), np.uint8)], taps=[0], voxel_um=(1, 1, 1))
    assert not (tmp_path / "one").exists()


@pytest.mark.parametrize("flavour", ["shaped", "imagej", "plain", "ome"])
def test_no_flipped_bit_of_a_stack_reads_as_another_image(tmp_path, flavour):
    """Every single-bit flip (bits 0 and 7 of each byte) of a small uint16 stack: refused, or read with at
    most the flipped pixel changed; never a shorter, shifted or reordered stack."""
    import warnings

    import tifffile

    a = np.arange(3 * 7 * 5, dtype=np.uint16).reshape(3, 7, 5)
    kw = {"shaped": {}, "imagej": {"imagej": True, "metadata": {"axes": "ZYX"}}, "plain": {"metadata": None},
          "ome": {"ome": True, "metadata": {"axes": "ZYX"}}}[flavour]
    path = tmp_path / "s.tif"
    tifffile.imwrite(path, a, photometric="minisblack", **kw)
    raw = path.read_bytes()
    read = refused = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for i in range(len(raw)):
            for bit in (1, 128):
                b = bytearray(raw)
                b[i] ^= bit
                path.write_bytes(bytes(b))
                try:
                    img = aq.open_sequence(path, voxel_um=(24, 12, 12))[0]
                except aq.SequenceError:
                    refused += 1
                    continue
                read += 1
                assert img.shape == a.shape and np.count_nonzero(img != a) <= 1, (flavour, i, bit)
    assert read > 0 and refused > 0
