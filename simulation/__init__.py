"""Simulated packings and their images.

* :mod:`tapjump.simulation.simulator`: the numba tap simulator of the compaction model
  (dilation + nonsequential steric redeposition, jump inhibition) and the random-walk model;
* :mod:`tapjump.simulation.render`: the synthetic confocal renderer that turns positions into
  stacks with exact ground truth.
"""

# Exports are lazy so that ``import tapjump.simulation`` (and the CLI) stays light: numba,
# numpy and zarr load only when one of these names is first used.
__all__ = ["SimConfig", "simulate", "load_run", "Run", "random_walk", "random_walk_from_run",
           "run_sweep", "redeposit"]

_WHERE = {"SimConfig": "simulator.tap", "redeposit": "simulator.tap", "simulate": "simulator.run",
          "load_run": "simulator.run", "Run": "simulator.run", "random_walk": "simulator.randomwalk",
          "random_walk_from_run": "simulator.randomwalk", "run_sweep": "simulator.sweep"}


def __getattr__(name):
    if name in _WHERE:
        import importlib
        return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
