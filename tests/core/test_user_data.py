"""A user's own data through the console command: plain TIFFs, resumes that check, outputs that never destroy.

Every case runs ``tapjump`` as a user types it (``tapjump.cli.main``, in this
process): bad input and bad output paths give one ``error:`` line and exit
code 2, never a traceback; no file the command did not make is touched.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings

import numpy as np
import pandas as pd
import pytest
import tifffile

from tapjump.cli import main
from tapjump.tracking.config import AccuracyWarning
from tapjump.tracking.geometry import Geometry
from tapjump.tracking.refine import model_image

VOX = (24.0, 12.0, 12.0)
R = 300.0
SHAPE = (54, 150, 150)
TRACK = ["--voxel-um", "24,12,12", "--diameter-um", "600", "--psf-um", "24,12", "-q"]


def _centres(n_taps=3):
    rng = np.random.default_rng(3)
    base = np.array([[330 + k * 640, 330 + i * 860, 330 + j * 860] for k in range(2) for i in range(2)
                     for j in range(2)], float)
    traj = [base]
    for t in range(1, n_taps):
        step = traj[-1] + rng.normal(0, 1.8, base.shape)
        if t == 2:
            step[5] += np.array([-60.0, 130.0, 150.0])
        traj.append(step)
    return traj


def _plain_stack(c, seed):
    """A uint16 stack of dark beads in bright fluid, as a microscope exports it."""
    rng = np.random.default_rng(seed)
    f = np.clip(1 - model_image(SHAPE, c, np.full(len(c), R), Geometry(VOX, psf_sigma_um=(24.0, 12.0))), 0, 1)
    img = 1000.0 + 2000.0 * f + rng.normal(0, 1, SHAPE) * np.sqrt(100 + 4000 * f)
    return np.round(img).astype(np.uint16)


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    """A folder of metadata-less per-tap TIFFs (``tifffile.imwrite(path, stack)``), with a lab note beside them."""
    root = tmp_path_factory.mktemp("user")
    seq = root / "seq"
    seq.mkdir()
    for t, c in enumerate(_centres()):
        tifffile.imwrite(seq / f"tap_{t:03d}.tif", _plain_stack(c, t))
    (seq / "notes.txt").write_text("tapped at 3 g, 20 Hz")
    return seq


@pytest.fixture(scope="module")
def tracked(plain):
    out = plain.parent / "trk"
    assert main(["track", str(plain), "--out", str(out)] + TRACK) == 0
    return out


def _snapshot(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def test_plain_tiffs_are_read_as_stacks_with_a_note(plain, tracked):
    run = json.loads((tracked / "run.json").read_text())
    assert run["input"]["shape"] == list(SHAPE) and run["input"]["voxel_um"] == list(VOX)
    assert any("no axis metadata" in n and "(Z, Y, X)" in n for n in run["notes"])
    pos = pd.read_parquet(tracked / "positions.parquet")
    assert pos.groupby("tap").size().tolist() == [8, 8, 8]
    found = pos[pos.tap == 0][["z_um", "y_um", "x_um"]].to_numpy()
    truth = _centres()[0]
    err = np.min(np.linalg.norm(found[:, None] - truth[None], axis=2), axis=1)
    assert err.max() < 6.0                                   # µm: read as Z, Y, X with the given voxel
    assert run["input"]["reading"]["voxel_um"] == list(VOX)
    assert run["diagnoses"] == []


def test_plain_tiff_with_a_note_on_the_terminal(plain, tmp_path, capsys):
    one = tmp_path / "one.tif"
    shutil.copy(plain / "tap_000.tif", one)
    assert main(["track", str(one), "--out", str(tmp_path / "o")] + TRACK) == 0
    err = capsys.readouterr().err
    assert "note:" in err and "54 planes are read as the slices of one stack" in err


def test_a_resume_with_another_voxel_size_is_refused_and_the_output_kept(tracked, tmp_path, capsys):
    out = _copy(tracked, tmp_path / "trk")
    before = _snapshot(out)
    rc = main(["track", str(tracked.parent / "seq"), "--out", str(out), "--voxel-um", "30,15,15",
               "--diameter-um", "600", "--psf-um", "24,12", "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "inputs.voxel_um: [24.0, 12.0, 12.0] -> [30.0, 15.0, 15.0]" in err and "--overwrite" in err
    assert err.count("error:") == 1 and "Traceback" not in err
    assert _snapshot(out) == before


def test_a_resume_with_a_replaced_image_is_refused(plain, tracked, tmp_path, capsys):
    seq = _copy(plain, tmp_path / "seq")
    out = _copy(tracked, tmp_path / "trk")
    shutil.copy(seq / "tap_002.tif", seq / "tap_001.tif")      # tap 1 replaced by another image
    before = _snapshot(out)
    assert main(["track", str(seq), "--out", str(out)] + TRACK) == 2
    assert "inputs.files.tap_001.tif" in capsys.readouterr().err
    assert _snapshot(out) == before


def test_a_resume_with_the_same_inputs_reuses_the_finished_taps(plain, tracked, tmp_path):
    out = _copy(tracked, tmp_path / "trk")
    parts = sorted((out / "parts").glob("tap_*.parquet"))
    stamps = [p.stat().st_mtime_ns for p in parts]
    parts[-1].unlink()
    parts[-1].with_suffix(".json").unlink()
    assert main(["track", str(plain), "--out", str(out)] + TRACK) == 0
    assert [p.stat().st_mtime_ns for p in parts[:-1]] == stamps[:-1]
    a = pd.read_parquet(out / "positions.parquet")
    b = pd.read_parquet(tracked / "positions.parquet")
    np.testing.assert_allclose(a[["x_um", "y_um", "z_um"]], b[["x_um", "y_um", "z_um"]], atol=1e-9)


def test_overwrite_replaces_only_the_commands_own_output(plain, tracked, tmp_path):
    out = _copy(tracked, tmp_path / "trk")
    (out / "parts" / "tap_000.parquet").write_bytes(b"stale")       # would be reused by a resume
    assert main(["track", str(plain), "--out", str(out), "--voxel-um", "30,15,15", "--diameter-um", "600",
                 "--psf-um", "24,12", "-q", "--overwrite"]) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["input"]["voxel_um"] == [30.0, 15.0, 15.0]
    pos = pd.read_parquet(out / "positions.parquet")
    old = pd.read_parquet(tracked / "positions.parquet")
    assert np.abs(pos.x_um.to_numpy() - old.x_um.to_numpy()).max() > 10     # positions in the new voxel size


def test_track_out_that_is_a_file_or_the_input(plain, tmp_path, capsys):
    afile = tmp_path / "results.csv"
    afile.write_text("a,b\n1,2\n")
    assert main(["track", str(plain), "--out", str(afile)] + TRACK) == 2
    assert "is not a folder" in capsys.readouterr().err and afile.read_text() == "a,b\n1,2\n"
    before = _snapshot(plain)
    assert main(["track", str(plain), "--out", str(plain)] + TRACK) == 2
    assert "input" in capsys.readouterr().err and _snapshot(plain) == before


@pytest.mark.parametrize("target", ["file", "raw", "tracked", "above"])
def test_analyze_never_destroys_what_it_did_not_make(plain, tracked, tmp_path, capsys, target):
    trk = _copy(tracked, tmp_path / "trk")
    raw = _copy(plain, tmp_path / "raw")
    afile = tmp_path / "report.md"
    afile.write_text("my report")
    out = {"file": afile, "raw": raw, "tracked": trk, "above": tmp_path}[target]
    before = {p: _snapshot(p) for p in (trk, raw)}
    assert main(["analyze", str(trk), "--out", str(out), "-q", "--no-gallery", "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 1 and "Traceback" not in err
    assert {p: _snapshot(p) for p in (trk, raw)} == before and afile.read_text() == "my report"


def test_analyze_finds_the_images_and_reading_options_track_used(plain, tmp_path, monkeypatch, capsys):
    work = tmp_path / "work"
    _copy(plain, work / "data" / "seq")
    monkeypatch.chdir(work)
    assert main(["track", "data/seq", "--out", "results/trk"] + TRACK) == 0     # relative paths
    monkeypatch.chdir(tmp_path)                                              # analysed from elsewhere
    capsys.readouterr()
    assert main(["analyze", "work/results/trk", "-q"]) == 0
    out = capsys.readouterr().out
    assert "cannot be read" not in out and "not there" not in out and "trajectories only" not in out
    side = json.loads((work / "results" / "trk" / "analysis" / "analysis.json").read_text())
    assert side["input"]["sequence"] == str(work / "data" / "seq")
    gal = pd.read_csv(work / "results" / "trk" / "analysis" / "gallery.csv")
    assert len(gal) >= 1 and sorted((work / "results" / "trk" / "analysis" / "gallery").glob("*.png"))


def test_analyze_again_rebuilds_its_own_output_and_refuses_other_settings(tracked, tmp_path, capsys):
    trk = _copy(tracked, tmp_path / "trk")
    an = tmp_path / "an"
    assert main(["analyze", str(trk), "--out", str(an), "-q", "--no-gallery"]) == 0
    assert main(["analyze", str(trk), "--out", str(an), "-q", "--no-gallery"]) == 0       # same: rebuilt
    assert main(["analyze", str(trk), "--out", str(an), "-q", "--no-gallery", "--set", "layer_D=2"]) == 2
    assert "settings.config.layer_D" in capsys.readouterr().err
    assert main(["analyze", str(trk), "--out", str(an), "-q", "--no-gallery", "--set", "layer_D=2",
                 "--overwrite"]) == 0
    assert json.loads((an / "analysis.json").read_text())["config"]["layer_D"] == 2


def test_jumps_rerun_writes_a_new_folder_and_leaves_the_tracked_one(tracked, tmp_path, capsys):
    trk = _copy(tracked, tmp_path / "trk")
    before = _snapshot(trk)
    assert main(["jumps", str(trk), "--out", str(tmp_path / "j02"), "--threshold", "0.2"]) == 0
    assert _snapshot(trk) == before
    side = json.loads((tmp_path / "j02" / "jumps.json").read_text())
    assert side["thresholds"]["jump_min_D"] == 0.2
    assert len(pd.read_parquet(tmp_path / "j02" / "jumps.parquet")) == side["n_jumps"]
    assert main(["jumps", str(trk), "--out", str(trk), "--threshold", "0.3"]) == 2
    assert _snapshot(trk) == before


def test_written_sidecars_are_readable_by_colleagues(tracked):
    old = os.umask(0o022)
    try:
        for name in ("run.json", "tapjump.json"):
            assert (tracked / name).stat().st_mode & 0o044 == 0o044
    finally:
        os.umask(old)


def test_render_refuses_a_foreign_folder_and_shows_progress(tmp_path, capsys):
    table = pd.DataFrame({"tap": [0, 0, 1, 1], "particle": [0, 1, 0, 1], "x_um": [400.0, 1100, 400, 1100],
                          "y_um": [400.0, 400, 400, 400], "z_um": [300.0, 300, 300, 300]})
    src = tmp_path / "beads.csv"
    table.to_csv(src, index=False)
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "keep.txt").write_text("keep")
    args = ["render", str(src), "--preset", "ideal", "--set", "voxel_um=[48,24,24]"]
    assert main(args + ["--out", str(foreign), "--overwrite"]) == 2
    assert "did not write" in capsys.readouterr().err and (foreign / "keep.txt").read_text() == "keep"
    assert main(args + ["--out", str(tmp_path / "r")]) == 0
    cap = capsys.readouterr()
    assert "render" in cap.err and "2/2" in cap.err                            # the tqdm bar
    assert main(args + ["--out", str(tmp_path / "r")]) == 0                      # its own output: rebuilt
    assert main(args + ["--out", str(tmp_path / "r"), "--seed", "5"]) == 2       # other settings: refused


def test_blank_saturated_and_2d_images_are_diagnosed(tmp_path, capsys):
    blank = tmp_path / "blank.tif"
    tifffile.imwrite(blank, np.zeros(SHAPE, np.uint16))
    assert main(["track", str(blank), "--out", str(tmp_path / "b")] + TRACK) == 0
    out = capsys.readouterr().out
    assert "warning:" in out and "no contrast: every voxel is 0" in out
    run = json.loads((tmp_path / "b" / "run.json").read_text())
    assert any("no contrast" in d for d in run["diagnoses"])
    assert main(["analyze", str(tmp_path / "b"), "-q"]) == 2                  # zero beads: said, no IndexError
    assert "holds no bead" in capsys.readouterr().err
    sat = _plain_stack(_centres()[0], 0)
    sat[:, :40] = 65535
    tifffile.imwrite(tmp_path / "sat.tif", sat)
    with warnings.catch_warnings():   # a seed refined on it adds the fit's own saturation warning; the diagnosis
        warnings.simplefilter("ignore", AccuracyWarning)                       # is what is tested here
        assert main(["track", str(tmp_path / "sat.tif"), "--out", str(tmp_path / "s")] + TRACK) == 0
    assert "saturated: 26.7 % of the voxels" in capsys.readouterr().out
    section = _plain_stack(_centres()[0], 0)[20]
    tifffile.imwrite(tmp_path / "section.tif", section)
    assert main(["track", str(tmp_path / "section.tif"), "--out", str(tmp_path / "sec"), "--voxel-um", "nan,12,12",
                 "--diameter-um", "600", "-q"]) == 0
    assert "tracked as single sections" in capsys.readouterr().out
    assert any("single sections" in d for d in json.loads((tmp_path / "sec" / "run.json").read_text())["diagnoses"])


def test_bad_files_and_values_give_one_line_and_exit_2(plain, tmp_path, capsys):
    good = (plain / "tap_000.tif").read_bytes()
    cut = tmp_path / "cut.tif"
    tifffile.imwrite(cut, _plain_stack(_centres()[0], 0), metadata=None)
    cut.write_bytes(cut.read_bytes()[: len(good) // 2])
    cases = [
        (["track", str(cut), "--out", str(tmp_path / "c"), "--axes", "ZYX"] + TRACK, "truncated"),
        (["track", str(plain), "--out", str(tmp_path / "n"), "--voxel-um", "-24,12,12"], "must be positive"),
    ]
    four = tmp_path / "four.tif"
    tifffile.imwrite(four, np.zeros((2, 4, 16, 16), np.uint16), photometric="minisblack")
    cases.append((["track", str(four), "--out", str(tmp_path / "f")] + TRACK, "--axes TZYX"))
    nan = tmp_path / "nan.tif"
    img = _plain_stack(_centres()[0], 0).astype(np.float32)
    img[3, 4, 5] = np.nan
    tifffile.imwrite(nan, img)
    cases.append((["track", str(nan), "--out", str(tmp_path / "x")] + TRACK, "NaN or infinite"))
    for argv, text in cases:
        with pytest.raises(SystemExit) if "-24,12,12" in argv else _nothing():
            rc = main(argv)
            assert rc == 2
        err = capsys.readouterr().err
        assert text in err and "Traceback" not in err, (argv, err)


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_convert_replaces_only_its_own_output(plain, tmp_path, capsys):
    foreign = _copy(plain, tmp_path / "raw")
    before = _snapshot(foreign)
    conv = ["convert", str(plain), "--voxel-um", "24,12,12", "-q"]
    assert main(conv[:2] + [str(foreign)] + conv[2:] + ["--overwrite"]) == 2
    assert "did not write" in capsys.readouterr().err and _snapshot(foreign) == before
    mine = tmp_path / "taps.zarr"
    assert main(conv[:2] + [str(mine)] + conv[2:]) == 0
    assert main(conv[:2] + [str(mine)] + conv[2:] + ["--overwrite"]) == 0        # its own output
    single = tmp_path / "stack.tif"
    single.write_bytes((plain / "tap_000.tif").read_bytes())                     # somebody's file
    assert main(conv[:2] + [str(single)] + conv[2:] + ["--overwrite"]) == 2
    assert single.read_bytes() == (plain / "tap_000.tif").read_bytes()
    own = tmp_path / "all.tif"
    assert main(conv[:2] + [str(own)] + conv[2:]) == 0
    assert main(conv[:2] + [str(own)] + conv[2:] + ["--overwrite"]) == 0


def test_an_output_inside_the_input_folder_and_a_section_sequence_resume(plain, tmp_path):
    seq = _copy(plain, tmp_path / "seq")
    inner = seq / "tracked"
    assert main(["track", str(seq), "--out", str(inner)] + TRACK) == 0
    stamp = (inner / "parts" / "tap_000000.parquet").stat().st_mtime_ns
    assert main(["track", str(seq), "--out", str(inner)] + TRACK) == 0        # its own files are not input
    assert (inner / "parts" / "tap_000000.parquet").stat().st_mtime_ns == stamp
    section = tmp_path / "sec"
    section.mkdir()
    tifffile.imwrite(section / "tap_0.tif", _plain_stack(_centres()[0], 0)[20])
    tifffile.imwrite(section / "tap_1.tif", _plain_stack(_centres()[1], 1)[20])
    args = ["track", str(section), "--out", str(tmp_path / "s"), "--voxel-um", "nan,12,12", "--diameter-um", "600",
            "-q"]
    assert main(args) == 0
    assert main(args) == 0                                                     # dz = NaN: the same manifest
