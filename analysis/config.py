"""Analysis configuration: one dataclass, saved beside the outputs as ``analysis.json``."""

from __future__ import annotations

import math
from dataclasses import dataclass

from tapjump.config import Config
from tapjump.conventions import AMBIGUOUS_D, JUMP_D, LAYER_D
from tapjump.errors import ParameterError

__all__ = ["AnalysisConfig"]


@dataclass(frozen=True)
class AnalysisConfig(Config):
    """Parameters of :func:`tapjump.analysis.analyze` (lengths in D = bead diameter unless named ``_um``).

    Attributes
    ----------
    diameter_um : float or None
        Bead diameter D, µm; None takes it from the input's ``run.json`` (600 µm if absent).
    layer_D : float
        Thickness of the horizontal layers used for the per-layer drift, in D.
    msd_origin : {"start", "all"}
        ``"start"``: <(r(t) - r(t0))²> from the first image, as in the paper; ``"all"``:
        averaged over every time origin (``trackpy.emsd``).
    fit_ranges : tuple of (int, int)
        Lag ranges [lo, hi] in taps over which the MSD exponent is fitted (clipped to the data;
        a range with fewer than 3 lags is skipped and said so).
    window_taps : int or None
        Taps in each of the early and late windows of the van Hove distributions; None: a third
        of the displacement taps (at least 1).
    bins : int
        Histogram bins of the van Hove distributions.
    bootstrap : int
        Resamples of beads for the sampling errors of alpha_2 and of the rates.
    jump_D : float
        A jump is a net displacement of at least ``jump_D`` between consecutive images (:data:`tapjump.conventions.JUMP_D`).
    ambiguous_D : float
        Displacements between ``ambiguous_D`` and ``jump_D`` are ambiguous (reported, not counted).
    early_taps : int
        The "first taps" of the jump statistics (the paper: most jumps happen in the first 250 taps).
    lift_off_gamma : float
        Taps with Gamma at or under this threshold are excluded from the jump-rate curve.
    gamma_bins : int
        Bins of Gamma for the jump rate.
    edge_D : float
        Besides the cells that reach beyond the convex hull of the tap's centres (always excluded as
        boundary cells), exclude the beads closer than this to that hull, D.
    voronoi_every : int
        Tessellate every this many taps (the Voronoi cells of a 4096-bead packing take about 0.3 s
        per tap); the cage test always compares consecutive taps.
    neighbour_cut_D : float
        Delaunay edges longer than this are not neighbours (cage test).
    cage_min_change : int
        Neighbours lost plus gained between consecutive taps that break a cage.
    gallery_taps : int
        Taps before and after each jump drawn in its trajectory panel.
    gallery_max : int or None
        Largest number of jumps drawn (highest score or largest displacement first); None: all.
    seed : int
        Seed of the bootstrap.
    """

    _what = "analysis parameters"
    _tuple_fields = ("fit_ranges",)


    diameter_um: float | None = None
    layer_D: float = LAYER_D
    msd_origin: str = "start"
    fit_ranges: tuple = ((1, 10), (10, 100), (100, 1000), (1000, 10000))
    window_taps: int | None = None
    bins: int = 41
    bootstrap: int = 200
    jump_D: float = JUMP_D
    ambiguous_D: float = AMBIGUOUS_D
    early_taps: int = 250
    lift_off_gamma: float = 1.0
    gamma_bins: int = 8
    edge_D: float = 0.0
    voronoi_every: int = 1
    neighbour_cut_D: float = 1.5
    cage_min_change: int = 2
    gallery_taps: int = 10
    gallery_max: int | None = None
    seed: int = 0

    def __post_init__(self):
        def positive(name, allow_none=False):
            v = getattr(self, name)
            if v is None and allow_none:
                return
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"{name}={v!r} must be a positive number")

        positive("diameter_um", allow_none=True)
        for name in ("layer_D", "jump_D", "neighbour_cut_D", "lift_off_gamma"):
            positive(name)
        for name in ("bins", "gamma_bins", "early_taps", "voronoi_every"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ParameterError(f"{name}={v!r} must be an integer >= 1")
        for name in ("bootstrap", "cage_min_change", "gallery_taps", "seed"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise ParameterError(f"{name}={v!r} must be an integer >= 0")
        for name in ("window_taps", "gallery_max"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int) and v >= 1):
                raise ParameterError(f"{name}={v!r} must be None or an integer >= 1")
        if not (0 <= self.ambiguous_D <= self.jump_D):
            raise ParameterError(f"ambiguous_D={self.ambiguous_D!r} must lie in [0, jump_D={self.jump_D}]")
        if not (self.edge_D >= 0):
            raise ParameterError(f"edge_D={self.edge_D!r} must be >= 0")
        if self.msd_origin not in ("start", "all"):
            raise ParameterError(f"msd_origin={self.msd_origin!r}: use 'start' (paper) or 'all' (trackpy.emsd)")
        try:
            ranges = tuple((int(a), int(b)) for a, b in self.fit_ranges)
        except (TypeError, ValueError):
            raise ParameterError(f"fit_ranges={self.fit_ranges!r}: give pairs of taps, e.g. ((1, 10), (10, 100))") from None
        if any(not (1 <= a < b) for a, b in ranges):
            raise ParameterError(f"fit_ranges={self.fit_ranges!r}: each range needs 1 <= lo < hi taps")
        object.__setattr__(self, "fit_ranges", ranges)

