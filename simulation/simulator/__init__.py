"""The tap simulator of the compaction model, its run directories and the random-walk model.

:mod:`~tapjump.simulation.simulator.tap` (one tap: dilation and redeposition, numba kernels in
:mod:`~tapjump.simulation.simulator._kernels`), :mod:`~tapjump.simulation.simulator.run`
(resumable runs and their reader, :func:`load_run`), :mod:`~tapjump.simulation.simulator.sweep`
(parameter sweeps on dask), :mod:`~tapjump.simulation.simulator.packing` (packing fraction and
the bulk slab) and :mod:`~tapjump.simulation.simulator.randomwalk`.
"""
