"""Numba tap simulator of the compaction model and a synthetic confocal renderer."""

# Exports are lazy so that ``import simulation`` (and the CLI) stays light: numba,
# numpy and zarr load only when one of these names is first used.
__all__ = ["SimConfig", "simulate", "load_run", "random_walk", "random_walk_from_run",
           "run_sweep", "redeposit"]

_WHERE = {"SimConfig": "tap", "redeposit": "tap", "simulate": "run", "load_run": "run",
          "random_walk": "randomwalk", "random_walk_from_run": "randomwalk", "run_sweep": "sweep"}


def __getattr__(name):
    if name in _WHERE:
        import importlib
        return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
