"""Atomic writes: build the output under a temporary name beside it, then rename.

A crash or an exception never leaves a partial file (or zarr store) under the
final name.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import uuid
from pathlib import Path

__all__ = ["atomic_path", "atomic_write_text", "atomic_write_bytes"]


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


@contextlib.contextmanager
def atomic_path(final: str | os.PathLike, *, overwrite: bool = True):
    """Yield a temporary path beside ``final``; rename it to ``final`` on success.

    Works for files and for directories (zarr stores, per-tap folders).  On an
    exception the temporary path is removed and ``final`` is left untouched.

    Parameters
    ----------
    final : path-like
        Where the output must appear.
    overwrite : bool
        Replace an existing ``final``; if False an existing one raises
        :class:`FileExistsError` before anything is written.
    """
    final = Path(final)
    if final.exists() and not overwrite:
        raise FileExistsError(f"{final} exists; choose another output or remove it")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        yield tmp
    except BaseException:
        _remove(tmp)
        raise
    _commit(tmp, final)


def _commit(tmp: Path, final: Path) -> None:
    """Rename ``tmp`` to ``final``; on any failure ``final`` is as before and ``tmp`` is gone.

    An existing ``final`` is moved aside under a hidden ``.old-`` name first and removed only once
    the new one is in place.  Nothing happens when ``tmp`` was never made.
    """
    if not tmp.exists():
        return
    try:
        if final.exists():
            old = final.with_name(f".{final.name}.old-{uuid.uuid4().hex[:8]}")
            os.replace(final, old)
            try:
                os.replace(tmp, final)
            except BaseException:
                os.replace(old, final)
                raise
            _remove(old)
        else:
            os.replace(tmp, final)
    except BaseException:
        _remove(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (same directory temp file + rename).

    The file gets the permissions of any new file (``0666`` less the umask),
    so colleagues who may read the folder may read it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:        # closes fd whatever happens next
            os.chmod(tmp, 0o666 & ~_umask())   # mkstemp makes 0600; a written file gets the usual permissions
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))
