"""Round trips: every writer and plain tifffile files read back with exact voxels and metadata."""

from __future__ import annotations

import math
import pickle
import warnings

import numpy as np
import pytest
import tifffile

import tapjump.acquisition as aq
from tapjump.acquisition.convert import convert

FORMATS = ["tiff-folder", "zarr", "imagej", "ome-tiff"]
SUFFIX = {"tiff-folder": "seq", "zarr": "seq.zarr", "imagej": "seq.tif", "ome-tiff": "seq.ome.tif"}
CONTAINER = {"kind": "cylinder", "diameter_um": 6000.0, "axis_yx_um": [150.0, 210.0]}


def _images(shape, dtype, n, seed=0):
    rng = np.random.default_rng(seed)
    if np.dtype(dtype).kind == "f":
        return [rng.normal(100, 20, shape).astype(dtype) for _ in range(n)]
    info = np.iinfo(dtype)
    return [rng.integers(info.min, info.max, shape, dtype=dtype, endpoint=True) for _ in range(n)]


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("shape", [(5, 12, 17), (12, 17)], ids=["stack", "section"])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_writer_roundtrip_exact(tmp_path, fmt, shape, dtype):
    imgs = _images(shape, dtype, 4)
    taps = [0, 1, 2, 5]
    vox = (2.5, 0.75, 0.5) if len(shape) == 3 else (math.nan, 0.75, 0.5)
    out = tmp_path / SUFFIX[fmt]
    with pytest.warns(aq.SequenceGapWarning, match="2 tap numbers have no image"):
        aq.write_sequence(out, (im for im in imgs), taps=taps, voxel_um=vox, origin_um=(10.0, -3.0, 4.5),
                          diameter_um=600.0, container=CONTAINER, gamma=[6.0, 6.2, None, 5.8], format=fmt,
                          provenance={"made_by": "test"})
        seq = aq.open_sequence(out)
    assert len(seq) == 4 and list(seq.taps) == taps and seq.missing_taps == (3, 4)
    assert seq.shape == shape and seq.dtype == np.dtype(dtype)
    for got, want in zip(seq, imgs):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_allclose(seq.voxel_um[1:], vox[1:], rtol=1e-12)
    if len(shape) == 3:
        assert seq.voxel_um[0] == pytest.approx(vox[0], rel=1e-12)
    else:
        assert math.isnan(seq.voxel_um[0])
    assert seq.origin_um == (10.0, -3.0, 4.5)
    assert seq.diameter_um == 600.0
    assert seq.meta.container == aq.Container.from_dict(CONTAINER, None)
    assert seq.meta.gamma[:2] == (6.0, 6.2) and math.isnan(seq.meta.gamma[2]) and seq.meta.gamma[3] == 5.8
    assert seq.meta.provenance["made_by"] == "test"
    assert seq.tap(5).shape == shape and seq.index_of(5) == 3


@pytest.mark.parametrize("fmt", ["zarr", "ome-tiff", "tiff-folder"])
@pytest.mark.parametrize("dtype", [np.int16, np.uint32, np.float64])
def test_writer_roundtrip_other_dtypes(tmp_path, fmt, dtype):
    imgs = _images((3, 8, 9), dtype, 2, seed=3)
    out = tmp_path / SUFFIX[fmt]
    aq.write_sequence(out, imgs, taps=[0, 1], voxel_um=(1.0, 0.5, 0.5), format=fmt)
    seq = aq.open_sequence(out)
    assert seq.dtype == np.dtype(dtype)
    for got, want in zip(seq, imgs):
        np.testing.assert_array_equal(got, want)


def test_imagej_rejects_unsupported_dtype(tmp_path):
    with pytest.raises(aq.SequenceError, match="ImageJ hyperstacks cannot hold int16"):
        aq.write_sequence(tmp_path / "x.tif", _images((2, 4, 4), np.int16, 1), taps=[0], voxel_um=(1, 1, 1),
                          format="imagej")
    assert list(tmp_path.iterdir()) == []  # nothing partial left behind


@pytest.mark.parametrize("axes,shape", [("TZYX", (3, 4, 10, 11)), ("TYX", (3, 10, 11)), ("ZYX", (4, 10, 11))])
def test_plain_tifffile_imagej_hyperstack(tmp_path, axes, shape):
    """A hyperstack from plain ``tifffile.imwrite(..., imagej=True)``, read back with exact voxels and voxel size."""
    dx, dy, dz = 0.4, 0.6, 2.0
    data = np.random.default_rng(1).integers(0, 4000, shape, dtype=np.uint16)
    f = tmp_path / "hyper.tif"
    tifffile.imwrite(f, data, imagej=True, resolution=(1 / dx, 1 / dy),
                     metadata={"axes": axes, "spacing": dz, "unit": "um"})
    seq = aq.open_sequence(f)
    assert seq.meta.source == "imagej"
    n = shape[0] if axes[0] == "T" else 1
    assert len(seq) == n
    for t in range(n):
        want = data[t] if axes[0] == "T" else data
        np.testing.assert_array_equal(seq[t], want)
    assert seq.voxel_um[1:] == pytest.approx((dy, dx), rel=1e-6)
    if "Z" in axes:
        assert seq.voxel_um[0] == pytest.approx(dz)
    # uncompressed hyperstacks are memory-mapped, not read whole
    assert isinstance(seq._source._array(), np.memmap)


def test_plain_tifffile_imagej_units_converted(tmp_path):
    data = np.zeros((2, 3, 6, 6), np.uint8)
    f = tmp_path / "mm.tif"
    tifffile.imwrite(f, data, imagej=True, resolution=(1 / 0.012, 1 / 0.012),
                     metadata={"axes": "TZYX", "spacing": 0.024, "unit": "mm"})
    assert aq.open_sequence(f).voxel_um == pytest.approx((24.0, 12.0, 12.0))


def test_plain_ome_tiff_with_channels(tmp_path):
    data = np.random.default_rng(2).integers(0, 255, (3, 4, 2, 8, 9), dtype=np.uint8)  # T Z C Y X
    f = tmp_path / "multi.ome.tif"
    tifffile.imwrite(f, data, metadata={"axes": "TZCYX", "PhysicalSizeX": 1.5, "PhysicalSizeY": 1.25,
                                        "PhysicalSizeZ": 3.0})
    with pytest.raises(aq.SequenceError, match=r"2 channels and none was chosen.*channel=k"):
        aq.open_sequence(f)
    with pytest.raises(aq.SequenceError, match="channel 2 does not exist"):
        aq.open_sequence(f, channel=2)
    seq = aq.open_sequence(f, channel=1)
    assert seq.voxel_um == pytest.approx((3.0, 1.25, 1.5))
    for t in range(3):
        np.testing.assert_array_equal(seq[t], data[t, :, 1])


def test_compressed_hyperstack_reads_plane_by_plane(tmp_path):
    data = np.random.default_rng(4).integers(0, 1000, (3, 4, 16, 16), dtype=np.uint16)
    f = tmp_path / "z.tif"
    tifffile.imwrite(f, data, imagej=True, compression="zlib", resolution=(1, 1),
                     metadata={"axes": "TZYX", "spacing": 1.0, "unit": "um"})
    seq = aq.open_sequence(f)
    assert not isinstance(seq._source._array(), np.memmap)
    for t in range(3):
        np.testing.assert_array_equal(seq[t], data[t])


def test_folder_natural_order_ignores_other_files(tmp_path):
    imgs = _images((3, 5, 6), np.uint16, 3)
    for tap, im in zip([2, 10, 1], [imgs[1], imgs[2], imgs[0]]):
        tifffile.imwrite(tmp_path / f"run7_tap{tap}.tif", im, imagej=True, resolution=(2.0, 2.0),
                         metadata={"axes": "ZYX", "spacing": 1.0, "unit": "um"})
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "run7_tap3.png").write_bytes(b"\x89PNG")
    with pytest.warns(aq.SequenceGapWarning, match=r"7 tap numbers have no image \(3, 4, 5, 6, 7, 8, 9\)"):
        seq = aq.open_sequence(tmp_path)
    assert list(seq.taps) == [1, 2, 10]
    assert seq.missing_taps == (3, 4, 5, 6, 7, 8, 9)
    for got, want in zip(seq, imgs):
        np.testing.assert_array_equal(got, want)
    assert seq.voxel_um == (1.0, 0.5, 0.5)


def test_precedence_argument_over_sidecar_over_file(tmp_path):
    data = np.zeros((2, 3, 4, 4), np.uint16)
    f = tmp_path / "s.tif"
    tifffile.imwrite(f, data, imagej=True, resolution=(1.0, 1.0), metadata={"axes": "TZYX", "spacing": 1.0, "unit": "um"})
    assert aq.open_sequence(f).voxel_um == (1.0, 1.0, 1.0)
    (tmp_path / "s.sequence.json").write_text('{"voxel_um": [3, 2, 2], "z_scale": 0.9, "diameter_um": 600}')
    seq = aq.open_sequence(f)
    assert seq.voxel_um == pytest.approx((2.7, 2.0, 2.0)) and seq.diameter_um == 600
    seq = aq.open_sequence(f, voxel_um=(5, 4, 4), diameter_um=500, z_scale=1.0)
    assert seq.voxel_um == (5.0, 4.0, 4.0) and seq.diameter_um == 500


def test_z_direction_down_is_flipped(tmp_path):
    data = np.arange(2 * 3 * 2 * 2, dtype=np.uint16).reshape(2, 3, 2, 2)
    f = tmp_path / "d.tif"
    tifffile.imwrite(f, data, imagej=True, resolution=(1.0, 1.0), metadata={"axes": "TZYX", "spacing": 1.0, "unit": "um"})
    (tmp_path / "d.sequence.json").write_text('{"z_direction": "down"}')
    np.testing.assert_array_equal(aq.open_sequence(f)[1], data[1, ::-1])


def test_convert_folder_to_zarr_and_back_preserves_everything(tmp_path):
    imgs = _images((4, 9, 10), np.uint16, 3)
    src = tmp_path / "taps"
    aq.write_sequence(src, imgs, taps=[0, 1, 2], voxel_um=(24, 12, 12), origin_um=(5, 6, 7), diameter_um=600,
                      container=CONTAINER, gamma=[6, 6, 6], z_floor_um=-12.0, provenance={"instrument": "confocal"})
    convert(src, tmp_path / "s.zarr", progress=False)
    convert(tmp_path / "s.zarr", tmp_path / "back", progress=False)
    a, b = aq.open_sequence(src), aq.open_sequence(tmp_path / "back")
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    for attr in ("voxel_um", "origin_um", "diameter_um", "gamma", "container", "z_floor_um"):
        assert getattr(a.meta, attr) == getattr(b.meta, attr), attr
    assert b.meta.provenance["instrument"] == "confocal"
    assert b.meta.provenance["converted_from"]["format"] == "ome-zarr"


def test_zarr_chunks_never_span_taps(tmp_path):
    import zarr

    out = tmp_path / "c.zarr"
    aq.write_sequence(out, _images((8, 64, 64), np.uint16, 2), taps=[0, 1], voxel_um=(1, 1, 1), format="zarr",
                      chunk_mb=0.02)
    arr = zarr.open_group(str(out), mode="r")["0"]
    assert arr.chunks[0] == 1 and arr.chunks[1] * 64 * 64 * 2 <= 0.02 * 2**20


def test_plain_zarr_array_with_dimension_names(tmp_path):
    import zarr

    data = np.random.default_rng(5).normal(size=(3, 7, 8)).astype(np.float32)
    arr = zarr.create_array(str(tmp_path / "p.zarr"), shape=data.shape, dtype=data.dtype, chunks=(1, 7, 8),
                            dimension_names=("t", "y", "x"))
    arr[:] = data
    with pytest.raises(aq.SequenceError, match="voxel size is not in the file"):
        aq.open_sequence(tmp_path / "p.zarr")
    seq = aq.open_sequence(tmp_path / "p.zarr", voxel_um=(math.nan, 2, 2))
    assert seq.is_section and len(seq) == 3
    np.testing.assert_array_equal(seq[2], data[2])


def test_sequence_slicing_pickling_and_dask(tmp_path):
    imgs = _images((2, 5, 5), np.uint8, 5)
    aq.write_sequence(tmp_path / "s.zarr", imgs, taps=range(5), voxel_um=(1, 1, 1), format="zarr", gamma=[1, 2, 3, 4, 5])
    seq = aq.open_sequence(tmp_path / "s.zarr")
    sub = seq[1:4]
    assert list(sub.taps) == [1, 2, 3] and sub.meta.gamma == (2.0, 3.0, 4.0)
    np.testing.assert_array_equal(sub[0], imgs[1])
    clone = pickle.loads(pickle.dumps(seq))
    np.testing.assert_array_equal(clone[4], imgs[4])
    np.testing.assert_array_equal(seq.to_dask().compute(scheduler="synchronous"), np.stack(imgs))
    with pytest.raises(IndexError):
        seq[5]
    with pytest.raises(KeyError, match="tap 9 is not in this sequence"):
        seq.tap(9)


def test_real_peri_stack_opens(peri_stack):
    with pytest.raises(aq.SequenceError, match=r"voxel_um=\(dz, dy, dx\).*--voxel-um"):
        aq.open_sequence(peri_stack)
    seq = aq.open_sequence(peri_stack, voxel_um=(1, 1, 1), diameter_um=10)
    assert len(seq) == 1 and seq.shape == (48, 64, 64) and seq.dtype == np.uint8
    img = seq[0]
    # brightness rises with z, as the data's README describes (about 90 at the bottom, 195 at the top)
    assert img[:3].mean() < 100 < 190 < img[-3:].mean()


def test_no_warning_on_clean_roundtrip(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        aq.write_sequence(tmp_path / "w", _images((4, 4), np.uint8, 2), taps=[0, 1], voxel_um=(math.nan, 1, 1))
        seq = aq.open_sequence(tmp_path / "w")
        assert len(seq) == 2
