"""Find dark bead circles in confocal tap sequences, measure 3D centres and link them across taps.

Stages (one module each): :mod:`~tapjump.tracking.detect` (normalise, container,
seeds), :mod:`~tapjump.tracking.height` (height from apparent radius),
:mod:`~tapjump.tracking.refine` (3D least squares on the blurred-sphere model),
:mod:`~tapjump.tracking.link` (registration, trackpy linking, per-layer drift),
:mod:`~tapjump.tracking.jumps` (jumps against the layer mean, cage test) and
:mod:`~tapjump.tracking.pipeline` (:func:`track`, resumable, parallel over blocks of taps).
"""

from .config import AccuracyWarning, TrackConfig
from .pipeline import POSITION_COLUMNS, TrackResult, rerun_jumps, track

__all__ = ["track", "TrackConfig", "AccuracyWarning", "TrackResult", "rerun_jumps", "POSITION_COLUMNS"]
