"""Find dark bead circles in confocal tap sequences, measure 3D centres and link them across taps.

Stages (one module each): :mod:`~tracking.detect` (normalise, container,
seeds), :mod:`~tracking.height` (height from apparent radius),
:mod:`~tracking.refine` (3D least squares on the blurred-sphere model),
:mod:`~tracking.link` (registration, trackpy linking, per-layer drift),
:mod:`~tracking.jumps` (jumps against the layer mean, cage test) and
:mod:`~tracking.pipeline` (:func:`track`, resumable, parallel over blocks of taps).
"""

from .config import AccuracyWarning, TrackConfig
from .pipeline import POSITION_COLUMNS, TrackResult, rerun_jumps, track

__all__ = ["track", "TrackConfig", "AccuracyWarning", "TrackResult", "rerun_jumps", "POSITION_COLUMNS"]
