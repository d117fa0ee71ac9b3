"""tapjump: confocal imaging, tracking and simulation of tapped granular packings.

Subpackages, one per job:

* :mod:`tapjump.acquisition` reads and writes tap sequences and accelerometer logs;
* :mod:`tapjump.tracking` finds, refines and links the beads and catalogues their jumps;
* :mod:`tapjump.analysis` turns tracked (or simulated, or true) positions into physics;
* :mod:`tapjump.simulation` holds the tap simulator and the synthetic confocal renderer;
* :mod:`tapjump.validation` scores the tracker against ground truth, benchmarks it and
  reproduces the paper.

The core modules here are shared by all of them: :mod:`tapjump.errors`,
:mod:`tapjump.files` (atomic writes), :mod:`tapjump.conventions` (units, thresholds,
column lists) and :mod:`tapjump.cli` (the ``tapjump`` command).
"""

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

try:
    __version__ = _version("tapjump")
except PackageNotFoundError:  # a source tree that was not installed
    __version__ = "0+unknown"

__all__ = ["__version__"]
