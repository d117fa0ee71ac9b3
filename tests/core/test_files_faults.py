"""tapjump.files under injected faults: a rename, fsync or clean-up that fails half-way leaves the old
output whole, no temporary behind and the first error for the caller; written files get 0666 less the
umask; outputs may go into folders that do not exist yet."""

from __future__ import annotations

import os
import re

import pytest

from tapjump.files import _remove, _umask, atomic_path, atomic_write_bytes, atomic_write_text


class Boom(RuntimeError):
    pass


def _names(folder):
    return sorted(p.name for p in folder.iterdir())


@pytest.fixture
def umask():
    """Set the process umask for one test; the old one comes back afterwards."""
    old = os.umask(0o022)
    os.umask(old)
    yield os.umask
    os.umask(old)


def _fail_replace_call(monkeypatch, n, exc=OSError("rename failed")):
    """os.replace fails on its n-th call (1-based); the others rename."""
    real = os.replace
    calls = []

    def replace(src, dst):
        calls.append((os.fspath(src), os.fspath(dst)))
        if len(calls) == n:
            raise exc
        return real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    return calls


# ---- _remove ---------------------------------------------------------------------------------------

def test_remove_takes_files_trees_and_missing_paths(tmp_path):
    f = tmp_path / "f.txt"
    f.write_text("x")
    _remove(f)
    tree = tmp_path / "tree"
    (tree / "a" / "b").mkdir(parents=True)
    (tree / "a" / "b" / "c.bin").write_bytes(b"c")
    _remove(tree)
    _remove(tmp_path / "never-was")
    assert _names(tmp_path) == []


def test_remove_unlinks_a_link_to_a_folder_and_keeps_the_folder(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "tap_0.tif").write_bytes(b"precious")
    link = tmp_path / "link"
    link.symlink_to(data, target_is_directory=True)
    _remove(link)
    assert _names(tmp_path) == ["data"] and (data / "tap_0.tif").read_bytes() == b"precious"


def test_replacing_an_output_that_is_a_link_never_deletes_what_it_pointed_to(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    (data / "tap_0.tif").write_bytes(b"precious")
    out = tmp_path / "out"
    out.symlink_to(data, target_is_directory=True)
    with atomic_path(out) as tmp:
        tmp.mkdir()
        (tmp / "new.tif").write_bytes(b"n")
    assert not out.is_symlink() and _names(out) == ["new.tif"]
    assert _names(tmp_path) == ["data", "out"] and (data / "tap_0.tif").read_bytes() == b"precious"


# ---- atomic_path -----------------------------------------------------------------------------------

def test_the_temporary_is_a_fresh_hidden_name_beside_the_output(tmp_path):
    final = tmp_path / "positions.parquet"
    seen = []
    for _ in range(2):
        with atomic_path(final) as tmp:
            assert tmp.parent == final.parent and not tmp.exists()
            assert re.fullmatch(r"\.positions\.parquet\.tmp-[0-9a-f]{8}", tmp.name), tmp.name
            seen.append(tmp.name)
            tmp.write_text(f"v{len(seen)}")
    assert seen[0] != seen[1] and final.read_text() == "v2" and _names(tmp_path) == ["positions.parquet"]


def test_an_output_may_go_into_folders_that_do_not_exist_yet(tmp_path):
    final = tmp_path / "a" / "b" / "c" / "run.json"
    with atomic_path(final, overwrite=False) as tmp:
        tmp.write_text("{}")
    assert final.read_text() == "{}" and _names(final.parent) == ["run.json"]
    final2 = tmp_path / "a" / "b" / "c" / "other.json"            # the folder exists now
    with atomic_path(final2) as tmp:
        tmp.write_text("[]")
    assert final2.read_text() == "[]"


def test_overwrite_false_refuses_before_anything_is_written(tmp_path):
    final = tmp_path / "seq"
    final.mkdir()
    (final / "old.tif").write_bytes(b"o")
    entered = []
    with pytest.raises(FileExistsError, match=re.escape(str(final)) + " exists"):
        with atomic_path(final, overwrite=False):
            entered.append(True)
    assert entered == [] and _names(final) == ["old.tif"] and _names(tmp_path) == ["seq"]


def test_a_block_that_writes_nothing_leaves_the_output_as_it_was(tmp_path):
    final = tmp_path / "run.json"
    final.write_text("old")
    with atomic_path(final):
        pass
    assert final.read_text() == "old" and _names(tmp_path) == ["run.json"]
    with atomic_path(tmp_path / "new.json"):
        pass
    assert _names(tmp_path) == ["run.json"]


def test_an_interrupt_inside_the_block_removes_the_temporary_and_goes_on(tmp_path):
    final = tmp_path / "run.json"
    final.write_text("old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(final) as tmp:
            tmp.write_text("new")
            raise KeyboardInterrupt
    assert final.read_text() == "old" and _names(tmp_path) == ["run.json"]


@pytest.mark.parametrize("as_folder", [False, True], ids=["file", "folder"])
def test_a_rename_that_fails_puts_the_old_output_back_and_leaves_nothing_else(tmp_path, monkeypatch, as_folder):
    final = tmp_path / "out"
    if as_folder:
        final.mkdir()
        (final / "old.tif").write_bytes(b"o")
    else:
        final.write_text("old")
    calls = _fail_replace_call(monkeypatch, 2)                    # 1: old out of the way, 2: new in place
    with pytest.raises(OSError, match="rename failed"):
        with atomic_path(final) as tmp:
            if as_folder:
                tmp.mkdir()
                (tmp / "new.tif").write_bytes(b"n")
            else:
                tmp.write_text("new")
    monkeypatch.undo()
    assert len(calls) == 3 and calls[0][0] == calls[2][1] == str(final) and calls[0][1] == calls[2][0]
    assert re.fullmatch(r"\.out\.old-[0-9a-f]{8}", os.path.basename(calls[0][1])), calls[0][1]
    assert _names(tmp_path) == ["out"]
    assert (_names(final) == ["old.tif"]) if as_folder else (final.read_text() == "old")


def test_a_first_rename_that_fails_leaves_the_old_output_and_no_temporary(tmp_path, monkeypatch):
    final = tmp_path / "out.json"
    final.write_text("old")
    _fail_replace_call(monkeypatch, 1)
    with pytest.raises(OSError, match="rename failed"):
        with atomic_path(final) as tmp:
            tmp.write_text("new")
    assert final.read_text() == "old"
    assert _names(tmp_path) == ["out.json"]


def test_a_clean_up_that_fails_never_hides_the_first_error(tmp_path, monkeypatch):
    final = tmp_path / "seq"
    real_rmdir = os.rmdir

    def rmdir(*a, **k):
        raise PermissionError("cannot remove")

    with pytest.raises(Boom):
        with atomic_path(final) as tmp:
            tmp.mkdir()
            (tmp / "tap_0.tif").write_bytes(b"x")
            monkeypatch.setattr(os, "rmdir", rmdir)
            raise Boom
    monkeypatch.setattr(os, "rmdir", real_rmdir)
    assert not final.exists()


# ---- atomic_write_bytes / atomic_write_text --------------------------------------------------------

@pytest.mark.parametrize("mask", [0o022, 0o027, 0o077, 0o002, 0o000])
def test_a_written_file_gets_0666_less_the_umask_and_the_umask_stays(tmp_path, umask, mask):
    umask(mask)
    atomic_write_bytes(tmp_path / "a.bin", b"a")
    atomic_write_text(tmp_path / "b.txt", "b")
    assert _umask() == mask and umask(mask) == mask
    for name in ("a.bin", "b.txt"):
        assert (tmp_path / name).stat().st_mode & 0o7777 == 0o666 & ~mask, oct((tmp_path / name).stat().st_mode)


def test_bytes_are_written_beside_the_file_under_a_hidden_name_then_renamed(tmp_path, monkeypatch):
    path = tmp_path / "run.json"
    real_fsync = os.fsync
    during = []

    def fsync(fd):
        during.append(_names(tmp_path))
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    atomic_write_bytes(path, b"\x00new\xff")
    assert len(during) == 1 and len(during[0]) == 1
    assert re.fullmatch(r"\.run\.json\..+\.tmp", during[0][0]), during
    assert path.read_bytes() == b"\x00new\xff" and _names(tmp_path) == ["run.json"]


def test_bytes_may_go_into_folders_that_do_not_exist_yet(tmp_path):
    path = tmp_path / "new" / "deep" / "x.bin"
    atomic_write_bytes(path, b"x" * 70000)
    assert path.read_bytes() == b"x" * 70000 and _names(path.parent) == ["x.bin"]
    atomic_write_bytes(path.parent / "y.bin", b"")                   # the folder exists now; empty data
    assert (path.parent / "y.bin").read_bytes() == b""


def test_text_is_written_as_utf8(tmp_path):
    path = tmp_path / "note.txt"
    atomic_write_text(str(path), "µm ✓ Zoë\n")
    assert path.read_bytes() == "µm ✓ Zoë\n".encode("utf-8")


def test_a_rename_that_fails_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "run.json"
    atomic_write_text(path, "old")
    _fail_replace_call(monkeypatch, 1)
    with pytest.raises(OSError, match="rename failed"):
        atomic_write_text(path, "new")
    assert path.read_text() == "old" and _names(tmp_path) == ["run.json"]


def test_a_write_that_fails_half_way_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "run.json"
    atomic_write_text(path, "old")
    real_fdopen = os.fdopen

    class HalfWriter:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def write(self, data):
            self.fh.write(data[: len(data) // 2])
            raise OSError("no space left")

    monkeypatch.setattr(os, "fdopen", lambda fd, mode: HalfWriter(real_fdopen(fd, mode)))
    with pytest.raises(OSError, match="no space left"):
        atomic_write_bytes(path, b"new and longer")
    assert path.read_text() == "old" and _names(tmp_path) == ["run.json"]


def test_an_interrupt_right_after_the_rename_reaches_the_caller_and_the_new_file_stays(tmp_path, monkeypatch):
    path = tmp_path / "run.json"
    atomic_write_text(path, "old")
    real = os.replace

    def replace_then_interrupt(src, dst):
        real(src, dst)
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", replace_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_text(path, "new")
    assert path.read_text() == "new" and _names(tmp_path) == ["run.json"]

