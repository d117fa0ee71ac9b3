"""Read confocal tap sequences and accelerometer logs of tapping experiments.

The main entry point is :func:`open_sequence`, which returns a lazy
:class:`TapSequence` for a folder of per-tap TIFF files, one multi-dimensional
TIFF (ImageJ hyperstack, OME-TIFF) or a zarr / OME-Zarr store;
:func:`write_sequence` writes the same formats, and :mod:`tapjump.acquisition.taplog`
reads the accelerometer trace that gives each tap's intensity Gamma.
"""

from . import taplog
from tapjump.errors import ParameterError, SequenceError, TapjumpError
from .io import open_sequence
from .metadata import Container, SequenceMeta, read_sidecar
from .sequence import SequenceGapWarning, TapSequence
from .writers import FORMATS, write_sequence

__all__ = [
    "open_sequence", "write_sequence", "TapSequence", "SequenceMeta", "Container", "read_sidecar",
    "FORMATS", "SequenceError", "SequenceGapWarning", "TapjumpError", "ParameterError", "taplog",
]
