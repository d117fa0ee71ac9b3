"""Output folders: the manifest decides what may be resumed, replaced or must be refused."""

from __future__ import annotations

import json

import pytest

import tapjump.outputs as outputs
from tapjump.outputs import (
    MANIFEST,
    OutputError,
    claim_output,
    claim_workspace,
    differences,
    fingerprint,
    make_manifest,
    prepare_folder,
    read_manifest,
)


def _m(voxel=(24.0, 12.0, 12.0), command="track", ratio=10.0):
    return make_manifest(command, {"voxel_um": list(voxel)}, {"config": {"jump_ratio": ratio}})


def test_new_and_empty_folders_are_taken(tmp_path):
    assert claim_output(tmp_path / "new", _m()) == "new"
    (tmp_path / "empty").mkdir()
    assert claim_output(tmp_path / "empty", _m()) == "new"
    assert prepare_folder(tmp_path / "new", _m()) == "new"
    assert read_manifest(tmp_path / "new")["settings"] == {"config": {"jump_ratio": 10.0}}


def test_same_manifest_resumes_and_keeps_the_files(tmp_path):
    out = tmp_path / "out"
    prepare_folder(out, _m())
    (out / "part.txt").write_text("finished work")
    assert prepare_folder(out, _m()) == "same"
    assert (out / "part.txt").read_text() == "finished work"


def test_other_settings_are_refused_with_the_differences_and_replaced_only_when_asked(tmp_path):
    out = tmp_path / "out"
    prepare_folder(out, _m())
    (out / "part.txt").write_text("finished work")
    with pytest.raises(OutputError, match=r"inputs\.voxel_um: \[24\.0, 12\.0, 12\.0\] -> \[30\.0, 15\.0, 15\.0\]"):
        prepare_folder(out, _m(voxel=(30.0, 15.0, 15.0)))
    assert (out / "part.txt").exists()
    assert prepare_folder(out, _m(voxel=(30.0, 15.0, 15.0)), overwrite=True) == "replace"
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST]       # the old work is gone, the new manifest in
    assert read_manifest(out)["inputs"]["voxel_um"] == [30, 15, 15]


@pytest.mark.parametrize("overwrite", [False, True])
def test_foreign_folders_files_and_other_commands_are_refused_even_with_overwrite(tmp_path, overwrite):
    foreign = tmp_path / "raw"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("lab notes")
    with pytest.raises(OutputError, match="tapjump did not write"):
        prepare_folder(foreign, _m(), overwrite=overwrite)
    assert (foreign / "notes.txt").read_text() == "lab notes" and not (foreign / MANIFEST).exists()
    afile = tmp_path / "afile"
    afile.write_text("data")
    with pytest.raises(OutputError, match="not a folder"):
        prepare_folder(afile, _m(), overwrite=overwrite)
    assert afile.read_text() == "data"
    tracked = tmp_path / "trk"
    prepare_folder(tracked, _m())
    with pytest.raises(OutputError, match="output of `tapjump track`"):
        prepare_folder(tracked, _m(command="analyze"), overwrite=overwrite)


def test_an_input_or_a_folder_above_it_is_never_an_output(tmp_path):
    seq = tmp_path / "data" / "seq"
    seq.mkdir(parents=True)
    for out in (seq, tmp_path / "data", tmp_path):
        with pytest.raises(OutputError, match="a derived output never goes into its input"):
            claim_output(out, _m(), inputs=[seq], overwrite=True)
    assert claim_output(seq / "analysis", _m(), inputs=[seq]) == "new"   # a new folder inside is fine


def test_differences_lists_changed_added_and_removed_keys():
    a = make_manifest("track", {"n": 1, "gone": 2}, {"x": [1, 2]})
    b = make_manifest("track", {"n": 2, "new": 3}, {"x": [1, 2]})
    assert differences(a, b) == ["inputs.gone: 2 -> (none)", "inputs.n: 1 -> 2", "inputs.new: (none) -> 3"]
    assert differences(a, a) == []


def test_fingerprint_sees_a_change_anywhere_in_a_small_file_and_in_the_samples_of_a_large_one(tmp_path, monkeypatch):
    f = tmp_path / "a.bin"
    data = bytearray(range(256)) * 64
    f.write_bytes(bytes(data))
    before = fingerprint(f)
    data[5000] ^= 1
    f.write_bytes(bytes(data))
    assert fingerprint(f) != before and list(before) == ["a.bin"]
    monkeypatch.setattr(outputs, "FULL_HASH_BYTES", 1024)
    big = tmp_path / "big.bin"
    blob = bytearray(3 * 2**20 + 17)
    big.write_bytes(bytes(blob))
    b0 = fingerprint(big)["big.bin"]
    assert b0.startswith("sha256(size,head,middle,tail):")
    blob[len(blob) // 2 + 10] = 7                       # inside the middle sample
    big.write_bytes(bytes(blob))
    assert fingerprint(big)["big.bin"] != b0
    folder = tmp_path / "seq"
    folder.mkdir()
    (folder / "tap_0.tif").write_bytes(b"x")
    (folder / ".hidden").write_bytes(b"y")
    (folder / MANIFEST).write_text("{}")
    assert list(fingerprint(folder)) == ["tap_0.tif"] and fingerprint(tmp_path / "nope") == {}


def test_workspace_of_a_resuming_command(tmp_path):
    out = tmp_path / "demo"
    claim_workspace(out, "demo", {"taps": 5})
    (out / "sim").mkdir()
    claim_workspace(out, "demo", {"taps": 6})   # the command checks its own parts
    assert json.loads((out / MANIFEST).read_text())["command"] == "demo"
    with pytest.raises(OutputError, match="output of `tapjump demo`"):
        claim_workspace(out, "paper")
    foreign = tmp_path / "f"
    foreign.mkdir()
    (foreign / "x").write_text("1")
    with pytest.raises(OutputError, match="did not write"):
        claim_workspace(foreign, "demo")


def test_nan_settings_compare_equal_and_an_output_inside_its_input_is_left_out(tmp_path):
    a = make_manifest("track", {"voxel_um": [float("nan"), 12.0, 12.0]}, {})
    b = make_manifest("track", {"voxel_um": [float("nan"), 12.0, 12.0]}, {})
    assert differences(a, b) == []                      # a section's unknown dz does not block a resume
    seq = tmp_path / "seq"
    (seq / "tracked" / "parts").mkdir(parents=True)
    (seq / "tap_0.tif").write_bytes(b"x")
    (seq / "tracked" / "parts" / "tap_000000.parquet").write_bytes(b"y")
    assert list(fingerprint(seq, exclude=[seq / "tracked"])) == ["tap_0.tif"]
    assert len(fingerprint(seq)) == 2
