"""Exceptions of tapjump.

Every error a user can cause by giving bad input is a :class:`TapjumpError`;
errors about input files and sequences are :class:`SequenceError`.  Messages
always name the file, the problem and the fix.
"""

from __future__ import annotations

import contextlib
import os
import warnings

__all__ = ["TapjumpError", "SequenceError", "ParameterError", "ReadingNote", "note", "notes_to"]

_NOTE_SINKS: list = []


class TapjumpError(ValueError):
    """Base class of the errors tapjump raises for bad input."""


class ReadingNote(UserWarning):
    """How tapjump read data whose metadata left a choice open (e.g. a plain 3D TIFF read as Z, Y, X).

    The console command prints each as one ``note:`` line; the notes are also
    kept in the sequence's metadata and in ``run.json``.
    """


def note(message: str) -> None:
    """Say how an open choice was made: to the console command's terminal, else as a :class:`ReadingNote`."""
    if _NOTE_SINKS:
        _NOTE_SINKS[-1](message)
    else:
        warnings.warn(message, ReadingNote, stacklevel=3)


@contextlib.contextmanager
def notes_to(sink):
    """Send :func:`note` messages to ``sink(message)`` inside the block (the console command prints them)."""
    _NOTE_SINKS.append(sink)
    try:
        yield
    finally:
        _NOTE_SINKS.pop()


class ParameterError(TapjumpError):
    """A parameter value that cannot work (e.g. a negative dilation)."""


class SequenceError(TapjumpError):
    """A confocal sequence, its metadata or an accelerometer log that cannot be read.

    Parameters
    ----------
    path : str or os.PathLike or None
        The file or folder at fault.
    problem : str
        What is wrong, in plain words.
    fix : str
        What the user can do about it.
    """

    def __init__(self, path, problem: str, fix: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        self.fix = fix
        where = f"{self.path}: " if self.path else ""
        super().__init__(f"{where}{problem}. Fix: {fix}")

    def __reduce__(self):  # keep picklable across dask workers
        return (type(self), (self.path, self.problem, self.fix))
