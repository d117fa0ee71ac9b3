"""Output folders that never destroy a user's files: a manifest in each, checked before any write.

Every folder a tapjump command writes carries ``tapjump.json``, its
*manifest*: the command, the version, the identity of its inputs (paths,
sizes and content fingerprints) and the full settings.  Before writing,

* a path that does not exist, or an empty folder, is taken;
* a folder holding the manifest of the same command with the same inputs
  and settings is the command's own output: it is resumed (``track``,
  ``simulate``) or rebuilt in place of itself (``analyze``, ``render``);
* a folder holding the same command's manifest with other inputs or settings
  is refused, with the differences, unless ``overwrite`` is given;
* anything else (a file, a folder with files tapjump did not write, another
  command's output, the input itself or a folder above it) is refused, with
  or without ``overwrite``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

from .errors import SequenceError
from .files import atomic_write_text

__all__ = ["MANIFEST", "OutputError", "fingerprint", "make_manifest", "read_manifest", "claim_output",
           "prepare_folder", "claim_workspace", "refuse_input_as_output", "write_manifest"]

#: Name of the manifest file in every output folder.
MANIFEST = "tapjump.json"

#: Files up to this size are hashed whole; larger ones by their size and three 1 MiB samples.
FULL_HASH_BYTES = 16 * 2**20


class OutputError(SequenceError):
    """An output path that tapjump refuses to write (it would destroy or mix up other files)."""


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("tapjump")
    except PackageNotFoundError:
        return "0+unknown"


def _file_fingerprint(f: Path) -> str:
    h = hashlib.sha256()
    size = f.stat().st_size
    with open(f, "rb") as fh:
        if size <= FULL_HASH_BYTES:
            for block in iter(lambda: fh.read(2**20), b""):
                h.update(block)
            return f"sha256:{h.hexdigest()}"
        h.update(str(size).encode())
        for at in (0, size // 2, size - 2**20):
            fh.seek(at)
            h.update(fh.read(2**20))
    return f"sha256(size,head,middle,tail):{h.hexdigest()}"


def fingerprint(path, *, exclude=()) -> dict:
    """Content fingerprint of a file, or of every file under a folder (zarr store, per-tap folder).

    Parameters
    ----------
    path : path-like
        File or folder.  Hidden files (names starting with ``.``) and
        tapjump's own manifests are left out.
    exclude : sequence of path-like
        Folders inside ``path`` to leave out (an output written inside its input folder).

    Returns
    -------
    dict
        ``{relative path: "sha256:<hex>"}``; files above 16 MiB are hashed by
        their size and their first, middle and last MiB.  A path that does not
        exist gives ``{}``.
    """
    path = Path(path)
    if path.is_file():
        return {path.name: _file_fingerprint(path)}
    if not path.is_dir():
        return {}
    skip = [Path(e).resolve() for e in exclude]
    out = {}
    for f in sorted(path.rglob("*")):
        rel = f.relative_to(path)
        if f.is_file() and not any(p.startswith(".") for p in rel.parts) and f.name != MANIFEST \
                and not any(_inside(f.resolve(), e) for e in skip):
            out[rel.as_posix()] = _file_fingerprint(f)
    return out


def make_manifest(command: str, inputs: dict, settings: dict) -> dict:
    """The manifest of one output: command, version, inputs and settings (JSON-ready).

    Parameters
    ----------
    command : str
        The tapjump command (``"track"``, ``"analyze"``, ...).
    inputs : dict
        What identifies the inputs: paths, shapes, voxel sizes, :func:`fingerprint` s.
    settings : dict
        Every setting that changes the output.
    """
    return json.loads(json.dumps({"tool": "tapjump", "command": command, "version": _version(),
                                  "inputs": inputs, "settings": settings}, default=_jsonable))


def _jsonable(x):
    if hasattr(x, "tolist"):
        return x.tolist()
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def read_manifest(folder) -> dict | None:
    """The manifest of ``folder``, or None where it has none (or an unreadable one)."""
    p = Path(folder) / MANIFEST
    try:
        m = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return m if isinstance(m, dict) and m.get("tool") == "tapjump" else None


def write_manifest(folder, manifest: dict) -> None:
    """Write ``folder/tapjump.json`` atomically."""
    atomic_write_text(Path(folder) / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def _flat(d, prefix=""):
    if isinstance(d, dict):
        out = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def differences(old: dict, new: dict, limit: int = 6) -> list[str]:
    """The entries that differ between two manifests, as ``"key: old -> new"`` lines."""
    a, b = _flat({k: old.get(k) for k in ("command", "version", "inputs", "settings")}), \
        _flat({k: new.get(k) for k in ("command", "version", "inputs", "settings")})
    lines = []
    for k in sorted(set(a) | set(b)):
        # compared as JSON text: NaN (a section's unknown dz) equals NaN
        if json.dumps(a.get(k, "(none)")) != json.dumps(b.get(k, "(none)")):
            lines.append(f"{k}: {_short(a.get(k, '(none)'))} -> {_short(b.get(k, '(none)'))}")
    if len(lines) > limit:
        lines = lines[:limit] + [f"... and {len(lines) - limit} more"]
    return lines


def _short(v, n=60):
    s = json.dumps(v) if not isinstance(v, str) else v
    return s if len(s) <= n else s[: n - 3] + "..."


def _inside(a: Path, b: Path) -> bool:
    """True where ``a`` is ``b`` or lies inside it."""
    try:
        a.relative_to(b)
        return True
    except ValueError:
        return False


def refuse_input_as_output(out, inputs, *, option: str = "--out", command: str = "") -> None:
    """Raise :class:`OutputError` where ``out`` is one of ``inputs`` or a folder above one."""
    out = Path(out)
    where = out.resolve()
    for inp in inputs:
        if inp is None:
            continue
        ip = Path(inp).resolve()
        if _inside(ip, where):
            raise OutputError(out, f"{option} is the input {inp}" + ("" if ip == where else " or a folder above it")
                              + "; a derived output never goes into its input's files",
                              f"choose a new {option} path, e.g. {Path(inp).name}_{command or 'out'}")


def claim_output(out, manifest: dict, *, overwrite: bool = False, inputs=(), option: str = "--out") -> str:
    """Check that ``out`` may be written by the command of ``manifest``; say how.

    Parameters
    ----------
    out : path-like
        The output folder.
    manifest : dict
        From :func:`make_manifest`.
    overwrite : bool
        Allow replacing the same command's output made with other inputs or settings.
    inputs : sequence of path-like
        The command's input paths: ``out`` may be neither one of them nor a folder above one.
    option : str
        How the user named ``out`` (for the messages).

    Returns
    -------
    str
        ``"new"`` (nothing there, or an empty folder), ``"same"`` (this
        command's output with the same manifest: resume or rebuild it) or
        ``"replace"`` (its output with another manifest, and ``overwrite``).

    Raises
    ------
    OutputError
        Where writing ``out`` could destroy anything tapjump did not make for
        this command.
    """
    out = Path(out)
    refuse_input_as_output(out, inputs, option=option, command=manifest["command"])
    if not out.exists() and not out.is_symlink():
        return "new"
    if not out.is_dir():
        raise OutputError(out, f"{option} exists and is not a folder", f"give {option} a folder path that does not "
                          "exist yet (tapjump writes several files there)")
    try:
        empty = next(out.iterdir(), None) is None
    except PermissionError:
        raise OutputError(out, f"{option} cannot be read", "give a folder you may read and write") from None
    if empty:
        return "new"
    old = read_manifest(out)
    if old is None:
        raise OutputError(out, f"{option} holds files tapjump did not write (no {MANIFEST} manifest)",
                          f"choose a new {option} folder; tapjump never replaces files it did not make")
    if old.get("command") != manifest["command"]:
        raise OutputError(out, f"{option} holds the output of `tapjump {old.get('command')}`",
                          f"choose a new {option} folder for `tapjump {manifest['command']}`")
    diff = differences(old, manifest)
    if not diff:
        return "same"
    if overwrite:
        return "replace"
    raise OutputError(out, f"{option} holds `tapjump {manifest['command']}` output made from other inputs or "
                      "settings (" + "; ".join(diff) + ")",
                      f"pass --overwrite to replace it, or choose a new {option} folder")


def prepare_folder(out, manifest: dict, *, overwrite: bool = False, inputs=(), option: str = "--out") -> str:
    """:func:`claim_output`, then make ``out`` ready to write: created, or emptied if replaced; manifest written.

    Only a folder that carries this command's manifest is ever emptied.
    Returns the state :func:`claim_output` gave.
    """
    out = Path(out)
    state = claim_output(out, manifest, overwrite=overwrite, inputs=inputs, option=option)
    if state == "replace":
        for child in out.iterdir():
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
    out.mkdir(parents=True, exist_ok=True)
    if state != "same":
        write_manifest(out, manifest)
    return state


def claim_workspace(out, command: str, settings: dict | None = None, *, option: str = "--out") -> None:
    """Take ``out`` as the working folder of a command that manages its own resume (``demo``, ``paper``).

    The folder must be new, empty, or carry the manifest of the same
    command; the command then checks its own finished parts.  The manifest
    is written if missing.

    Raises
    ------
    OutputError
        ``out`` is a file, another command's output or a folder of files
        tapjump did not write.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(out, f"{option} exists and is not a folder",
                          f"give {option} a folder path that does not exist yet")
    if out.is_dir() and next(out.iterdir(), None) is not None:
        old = read_manifest(out)
        if old is None:
            raise OutputError(out, f"{option} holds files tapjump did not write (no {MANIFEST} manifest)",
                              f"choose a new {option} folder; tapjump never replaces files it did not make")
        if old.get("command") != command:
            raise OutputError(out, f"{option} holds the output of `tapjump {old.get('command')}`",
                              f"choose a new {option} folder for `tapjump {command}`")
        return
    out.mkdir(parents=True, exist_ok=True)
    write_manifest(out, make_manifest(command, {}, settings or {}))
