"""Read confocal tap sequences and accelerometer logs of tapping experiments.

The main entry point is :func:`open_sequence`, which returns a lazy
:class:`TapSequence` for a folder of per-tap TIFF files, one multi-dimensional
TIFF (ImageJ hyperstack, OME-TIFF) or a zarr / OME-Zarr store;
:func:`write_sequence` writes the same formats, and :mod:`tapjump.acquisition.taplog`
reads the accelerometer trace that gives each tap's intensity Gamma.
"""

from tapjump._lazy import lazy_exports
from tapjump.errors import ParameterError, SequenceError, TapjumpError

_WHERE = {
    "open_sequence": "io", "write_sequence": "writers", "FORMATS": "writers", "TapSequence": "sequence",
    "SequenceGapWarning": "sequence", "SequenceMeta": "metadata", "Container": "metadata",
    "read_sidecar": "metadata", "taplog": "taplog",
}
__all__ = sorted(_WHERE) + ["SequenceError", "TapjumpError", "ParameterError"]
__getattr__, __dir__ = lazy_exports(__name__, _WHERE)
