"""Read confocal tap sequences and accelerometer logs of tapping experiments.

The main entry point is :func:`open_sequence`, which returns a lazy
:class:`TapSequence` for a folder of per-tap TIFF files, one multi-dimensional
TIFF (ImageJ hyperstack, OME-TIFF) or a zarr / OME-Zarr store.
"""

from .errors import ParameterError, SequenceError, TapjumpError

__all__ = ["SequenceError", "TapjumpError", "ParameterError"]
