"""The shared vocabulary of tapjump: default bead size, jump thresholds, layers, table columns.

Every stage reads its defaults from here, so a threshold or a column list has
one definition.  The file contracts these columns belong to are described in
``docs/contracts.md``.

This module imports only the standard library (the command line reads it).

Frame and units: one frame for every table, the image frame, z up; positions
in micrometres (``x_um, y_um, z_um``); image ``t`` is the packing after tap
``t`` and image 0 the packing before the first tap; displacements "at tap t"
compare images ``t - 1`` and ``t``.  The simulator works in units of the bead
radius R internally and says so in its ``run.json``.
"""

from __future__ import annotations

__all__ = [
    "DIAMETER_UM", "JUMP_D", "AMBIGUOUS_D", "SIM_JUMP_THRESHOLDS_D", "LAYER_D",
    "XYZ_UM", "POSITION_COLUMNS", "JUMP_COLUMNS", "CATALOGUE_CORE_COLUMNS", "TRUTH_COLUMNS",
    "SECTION_TRUTH_COLUMNS", "PHI_COLUMNS", "SIM_JUMP_COLUMNS", "layer_index",
]

#: Default bead diameter D, µm (the paper's glass beads).  Used when neither the
#: command line, nor a sidecar, nor the file's metadata gives one.
DIAMETER_UM = 600.0

#: A jump wherever truth is written or scored: a net displacement between
#: consecutive images of at least this many diameters D.
JUMP_D = 0.25

#: Truth displacements in [AMBIGUOUS_D, JUMP_D) D are ambiguous: scoring counts
#: them neither as missed nor as false when reported.
AMBIGUOUS_D = 0.15

#: The thresholds (D) of the simulator's per-tap jump counts ``jumps_020``,
#: ``jumps_025``, ``jumps_035`` in ``phi.csv`` (net displacement with dz < 0).
SIM_JUMP_THRESHOLDS_D = (0.20, JUMP_D, 0.35)

#: Default thickness of a horizontal layer, D (per-layer mean steps and drift).
LAYER_D = 1.0

#: The position columns every per-bead table carries, µm.
XYZ_UM = ["x_um", "y_um", "z_um"]

#: ``positions.parquet`` written by ``tapjump track`` (one row per bead per tap).
POSITION_COLUMNS = ["tap", "particle", "x_um", "y_um", "z_um", "r_um", "sigma_x_um", "sigma_y_um", "sigma_z_um",
                    "sigma_r_um", "n_slices", "edge", "visible", "chi", "frame", "x", "y", "z"]

#: ``jumps.parquet`` written by ``tapjump track`` (the tracker's jump catalogue).
JUMP_COLUMNS = ["tap", "particle", "x_um", "y_um", "z_um", "x_before_um", "y_before_um", "z_before_um",
                "dx_um", "dy_um", "dz_um", "d_um", "d_D", "layer", "layer_mean_d_um", "ratio", "neighbours_lost",
                "neighbours_gained", "downward", "score"]

#: The part of :data:`JUMP_COLUMNS` that any jump table has, whoever found the jumps
#: (the analysis writes its threshold jumps with these).
CATALOGUE_CORE_COLUMNS = ["tap", "particle", "x_um", "y_um", "z_um", "x_before_um", "y_before_um", "z_before_um",
                          "dx_um", "dy_um", "dz_um", "d_um", "d_D", "downward"]

#: ``truth.parquet`` of a rendered sequence (``copy``: periodic image index of the bead).
TRUTH_COLUMNS = ["tap", "particle", "x_um", "y_um", "z_um", "r_um", "visible", "d_D", "jumped", "copy"]

#: Extra truth columns of a single-section sequence.
SECTION_TRUTH_COLUMNS = ["r_apparent_um", "above"]

#: ``jumps.parquet`` of a simulation run (one row per sphere and tap with a net displacement of at
#: least the smallest of :data:`SIM_JUMP_THRESHOLDS_D`; positions in R, displacements in D).
SIM_JUMP_COLUMNS = ["tap", "sphere", "x_before", "y_before", "z_before", "x_after", "y_after",
                    "z_after", "d_D", "dz_D"]

#: ``phi.csv`` of a simulation run: the contract's columns, in this order (more may follow).
PHI_COLUMNS = ("tap", "phi_bulk", "mean_disp_D", "jumps_020", "jumps_025", "jumps_035", "sweeps",
               "capped", "min_gap_R")


def layer_index(z, z0, thickness):
    """Index of the horizontal layer each height falls in.

    Layer k holds heights in ``[z0 + k * thickness, z0 + (k + 1) * thickness)``.

    Parameters
    ----------
    z : array_like
        Heights (any length unit: µm for tables, R in the simulator).
    z0 : float
        Bottom of layer 0, same unit.
    thickness : float
        Layer thickness, same unit (e.g. ``LAYER_D * diameter_um``).

    Returns
    -------
    numpy.ndarray of int64
        ``floor((z - z0) / thickness)``; heights below ``z0`` get negative indices.
    """
    import numpy as np  # here, so that the command line's modules can read the constants without numpy

    return np.floor((np.asarray(z, dtype=float) - z0) / thickness).astype(np.int64)
