"""Exceptions of tapjump.

Every error a user can cause by giving bad input is a :class:`TapjumpError`;
errors about input files and sequences are :class:`SequenceError`.  Messages
always name the file, the problem and the fix.
"""

from __future__ import annotations

import os

__all__ = ["TapjumpError", "SequenceError", "ParameterError"]


class TapjumpError(ValueError):
    """Base class of the errors tapjump raises for bad input."""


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
