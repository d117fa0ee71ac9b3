"""Find dark bead circles in confocal tap sequences, measure 3D centres and link them across taps.

Stages (one module each): :mod:`~tapjump.tracking.detect` (normalise, container,
seeds), :mod:`~tapjump.tracking.height` (height from apparent radius),
:mod:`~tapjump.tracking.refine` (3D least squares on the blurred-sphere model),
:mod:`~tapjump.tracking.link` (registration, trackpy linking, per-layer drift),
:mod:`~tapjump.tracking.jumps` (jumps against the layer mean, cage test) and
:mod:`~tapjump.tracking.pipeline` (:func:`track`, resumable, parallel over blocks of taps).
"""

from tapjump._lazy import lazy_exports
from tapjump.conventions import POSITION_COLUMNS

_WHERE = {"track": "pipeline", "TrackResult": "pipeline", "rerun_jumps": "pipeline", "TrackConfig": "config",
          "AccuracyWarning": "config"}
__all__ = sorted(_WHERE) + ["POSITION_COLUMNS"]
__getattr__, __dir__ = lazy_exports(__name__, _WHERE)
