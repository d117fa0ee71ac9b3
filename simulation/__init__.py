"""Simulated packings and their images.

* :mod:`tapjump.simulation.simulator`: the numba tap simulator of the compaction model
  (dilation + nonsequential steric redeposition, jump inhibition) and the random-walk model;
* :mod:`tapjump.simulation.render`: the synthetic confocal renderer that turns positions into
  stacks with exact ground truth.
"""

from tapjump._lazy import lazy_exports

_WHERE = {"SimConfig": "simulator.tap", "redeposit": "simulator.tap", "simulate": "simulator.run",
          "load_run": "simulator.run", "Run": "simulator.run", "random_walk": "simulator.randomwalk",
          "random_walk_from_run": "simulator.randomwalk", "run_sweep": "simulator.sweep",
          "RenderParams": "render.params", "render_sequence": "render.writer", "load_positions": "render.sources"}
__all__ = sorted(_WHERE)
__getattr__, __dir__ = lazy_exports(__name__, _WHERE)
