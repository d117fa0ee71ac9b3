"""Physics of a tracked tap sequence: MSD, van Hove, jump statistics, Voronoi packing, jump gallery.

``tapjump analyze DIR`` (:func:`analyze`) reads the output folder of ``tapjump track``
(or a simulation run, or a rendered sequence's truth) and writes tables (parquet + CSV),
figures (PNG) and one report (``report.md``) into ``DIR/analysis/``.  Modules:
:mod:`~tapjump.analysis.msd`, :mod:`~tapjump.analysis.vanhove`,
:mod:`~tapjump.analysis.jumpstats`, :mod:`~tapjump.analysis.voronoi`,
:mod:`~tapjump.analysis.gallery`, :mod:`~tapjump.analysis.report`,
:mod:`~tapjump.analysis.view` (napari layers), :mod:`~tapjump.analysis.napari_plugin` (the plugin and
``tapjump view``), :mod:`~tapjump.analysis.trackmate` (``tapjump export``).
"""

from tapjump._lazy import lazy_exports

_WHERE = {"AnalysisConfig": "config", "analyze": "report", "load_experiment": "io", "trajectories": "io",
          "layer_data": "view", "view": "napari_plugin", "write_trackmate": "trackmate"}
__all__ = sorted(_WHERE)
__getattr__, __dir__ = lazy_exports(__name__, _WHERE)
