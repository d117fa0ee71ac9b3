"""tapjump.files: an output appears complete or not at all, whatever fails half-way."""

from __future__ import annotations

import os

import pytest

from tapjump.files import atomic_path, atomic_write_bytes, atomic_write_text


class Boom(RuntimeError):
    pass


def _names(folder):
    return sorted(p.name for p in folder.iterdir())


def test_a_write_that_fails_half_way_leaves_the_old_file_and_no_temporary(tmp_path):
    final = tmp_path / "positions.parquet"
    final.write_text("old")
    with pytest.raises(Boom):
        with atomic_path(final) as tmp:
            tmp.write_text("half of the new")
            assert not final.read_text().startswith("half")   # written beside it, not in place
            raise Boom
    assert final.read_text() == "old" and _names(tmp_path) == ["positions.parquet"]


def test_a_folder_that_fails_half_way_never_appears(tmp_path):
    final = tmp_path / "seq"
    with pytest.raises(Boom):
        with atomic_path(final) as tmp:
            tmp.mkdir()
            (tmp / "tap_0000.tif").write_bytes(b"x")
            raise Boom
    assert _names(tmp_path) == []


def test_a_finished_write_replaces_the_old_one_whole(tmp_path):
    final = tmp_path / "seq"
    final.mkdir()
    (final / "old.tif").write_bytes(b"o")
    with atomic_path(final) as tmp:
        tmp.mkdir()
        (tmp / "new.tif").write_bytes(b"n")
    assert _names(final) == ["new.tif"] and _names(tmp_path) == ["seq"]
    with pytest.raises(FileExistsError, match="exists"):
        with atomic_path(final, overwrite=False):
            pass


def test_bytes_that_fail_to_reach_the_disk_leave_the_old_file(tmp_path, monkeypatch):
    final = tmp_path / "run.json"
    atomic_write_text(final, "old")

    def failing_fsync(fd):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", failing_fsync)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_bytes(final, b"new and longer")
    assert final.read_text() == "old" and _names(tmp_path) == ["run.json"]
    monkeypatch.undo()
    atomic_write_bytes(final, b"new")
    assert final.read_bytes() == b"new" and _names(tmp_path) == ["run.json"]
