"""The tapjump console command: help, version, errors, and convert end to end."""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pytest

import tapjump.acquisition as aq
from tapjump.cli import main


def _tapjump():
    exe = shutil.which("tapjump")
    return [exe] if exe else [sys.executable, "-m", "tapjump"]


def test_help_and_version_from_the_installed_command():
    out = subprocess.run(_tapjump() + ["--help"], capture_output=True, text=True, check=True).stdout
    assert "usage: tapjump" in out and "convert" in out and "bench" in out
    ver = subprocess.run(_tapjump() + ["--version"], capture_output=True, text=True, check=True).stdout
    assert ver.startswith("tapjump ") and ver.split()[1][0].isdigit()


def test_convert_roundtrip_via_cli(tmp_path, capsys):
    imgs = [np.random.default_rng(k).integers(0, 999, (3, 6, 7), dtype=np.uint16) for k in range(3)]
    aq.write_sequence(tmp_path / "taps", imgs, taps=[0, 1, 2], voxel_um=(24, 12, 12), diameter_um=600)
    assert main(["convert", str(tmp_path / "taps"), str(tmp_path / "s.zarr"), "-q"]) == 0
    assert main(["convert", str(tmp_path / "s.zarr"), str(tmp_path / "back"), "-q"]) == 0
    assert "wrote" in capsys.readouterr().out
    seq = aq.open_sequence(tmp_path / "back")
    assert seq.voxel_um == (24.0, 12.0, 12.0) and seq.diameter_um == 600.0
    for got, want in zip(seq, imgs):
        np.testing.assert_array_equal(got, want)
    # refusing to overwrite without --overwrite, with a clear message and exit code 2
    assert main(["convert", str(tmp_path / "s.zarr"), str(tmp_path / "back"), "-q"]) == 2
    assert "the output exists" in capsys.readouterr().err


def test_cli_errors_are_one_line_with_the_fix(tmp_path, capsys):
    assert main(["convert", str(tmp_path / "missing"), str(tmp_path / "out.zarr")]) == 2
    err = capsys.readouterr().err
    assert "no such file or folder" in err and "Fix:" in err and "Traceback" not in err


def test_voxel_option_is_parsed(tmp_path, capsys):
    import tifffile

    tifffile.imwrite(tmp_path / "raw.tif", np.zeros((2, 3, 4, 5), np.uint8), metadata={"axes": "TZYX"},
                     photometric="minisblack")
    assert main(["convert", str(tmp_path / "raw.tif"), str(tmp_path / "o.zarr"), "-q"]) == 2
    assert "--voxel-um dz,dy,dx" in capsys.readouterr().err
    assert main(["convert", str(tmp_path / "raw.tif"), str(tmp_path / "o.zarr"), "-q", "--voxel-um", "2,1,1"]) == 0
    assert aq.open_sequence(tmp_path / "o.zarr").voxel_um == (2.0, 1.0, 1.0)
    with pytest.raises(SystemExit):
        main(["convert", "a", "b", "--voxel-um", "1,2"])
    assert "three numbers" in capsys.readouterr().err


def test_render_takes_the_voxel_size_as_track_and_convert_do(capsys):
    with pytest.raises(SystemExit):
        main(["render", "run", "--out", "seq", "--voxel-um", "24", "12", "12"])
    assert "--voxel-um" in capsys.readouterr().err
    from tapjump.cli import build_parser

    args = build_parser().parse_args(["render", "run", "--out", "seq", "--voxel-um", "24,12,12"])
    assert tuple(args.voxel_um) == (24.0, 12.0, 12.0)
