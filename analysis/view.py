"""``tapjump view``: the stacks with the tracked beads and their tracks in napari (optional extra).

:func:`layer_data` builds every layer as plain arrays and keyword dictionaries (napari's
"layer data tuples"), so it is tested without a window and without napari; :func:`view` only hands
them to a viewer.  Coordinates are micrometres (z, y, x) with time as the image index; the image
layer carries ``scale = (1, dz, dy, dx)`` and ``translate = (0, oz, oy, ox)`` so the beads sit on
their dark circles.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from tapjump.conventions import DIAMETER_UM
from tapjump.errors import ParameterError

from .io import load_experiment, open_images

__all__ = ["layer_data", "view", "NAPARI_MISSING"]

NAPARI_MISSING = ("`tapjump view` needs napari, which is not installed. Fix: pip install -e '.[view]' "
                  "(from the tapjump source tree) or pip install 'napari[all]'")


def layer_data(positions: pd.DataFrame, *, seq=None, catalogue: pd.DataFrame | None = None,
               diameter_um: float = DIAMETER_UM) -> list:
    """The viewer's layers as (data, kwargs, layer type) tuples.

    Parameters
    ----------
    positions : pandas.DataFrame
        ``tap, particle, x_um, y_um, z_um`` (µm).
    seq : tapjump.acquisition.TapSequence, optional
        The images; their image index is the time axis (else the rank of each tap).
    catalogue : pandas.DataFrame, optional
        Jumps (``tap, particle, x_um, y_um, z_um``): drawn as a separate points layer.
    diameter_um : float
        Bead diameter D, µm (point size).

    Returns
    -------
    list of (data, dict, str)
        ``image`` (lazy dask array (T, Z, Y, X), only with ``seq``), ``points`` "beads" (N, 4)
        rows (t, z, y, x) µm with ``features`` particle and tap, ``tracks`` "tracks" (N, 5) rows
        (track id, t, z, y, x) sorted by track then time, and ``points`` "jumps" where a catalogue
        is given.  Beads at taps without an image are left out.
    """
    if seq is not None:
        tap_to_t = {int(t): i for i, t in enumerate(seq.taps)}
    else:
        tap_to_t = {int(t): i for i, t in enumerate(np.unique(positions["tap"].to_numpy(np.int64)))}
    p = positions[positions["tap"].isin(list(tap_to_t))]
    t_index = p["tap"].map(tap_to_t).to_numpy(np.int64)
    zyx = p[["z_um", "y_um", "x_um"]].to_numpy(float)
    layers = []
    if seq is not None:
        dz, dy, dx = seq.voxel_um
        oz, oy, ox = seq.origin_um
        if seq.is_section:
            scale, translate = (1.0, dy, dx), (0.0, oy, ox)
        else:
            scale, translate = (1.0, dz, dy, dx), (0.0, oz, oy, ox)
        layers.append((seq.to_dask(), {"name": "images", "scale": scale, "translate": translate,
                                       "colormap": "gray"}, "image"))
    pts = np.column_stack([t_index, zyx]) if not (seq is not None and seq.is_section) else \
        np.column_stack([t_index, zyx[:, 1:]])
    feats = pd.DataFrame({"particle": p["particle"].to_numpy(np.int64), "tap": p["tap"].to_numpy(np.int64)})
    layers.append((pts, {"name": "beads", "features": feats, "size": 0.25 * diameter_um, "face_color": "yellow"},
                   "points"))
    order = np.lexsort((t_index, p["particle"].to_numpy()))
    tracks = np.column_stack([p["particle"].to_numpy(np.int64)[order], pts[order]])
    layers.append((tracks, {"name": "tracks", "tail_length": 10}, "tracks"))
    if catalogue is not None and len(catalogue):
        c = catalogue[catalogue["tap"].isin(list(tap_to_t))]
        ct = c["tap"].map(tap_to_t).to_numpy(np.int64)
        czyx = c[["z_um", "y_um", "x_um"]].to_numpy(float)
        jp = np.column_stack([ct, czyx]) if pts.shape[1] == 4 else np.column_stack([ct, czyx[:, 1:]])
        layers.append((jp, {"name": "jumps", "size": 0.6 * diameter_um, "face_color": "red", "symbol": "ring",
                            "features": pd.DataFrame({"particle": c["particle"].to_numpy(np.int64),
                                                      "tap": c["tap"].to_numpy(np.int64)})}, "points"))
    return layers


def view(path, *, sequence=None) -> None:
    """Open a tracked folder's images, beads, tracks and jumps in a napari window.

    Parameters
    ----------
    path : path-like
        Output folder of ``tapjump track`` (or what :func:`tapjump.analysis.load_experiment` reads).
    sequence : path-like, optional
        The images, when not where the tracker's ``run.json`` says.

    Raises
    ------
    ParameterError
        When napari is not installed (the message says how to install it).
    """
    try:
        import napari
    except ImportError:
        raise ParameterError(NAPARI_MISSING) from None

    exp = load_experiment(path, sequence=sequence)
    seq = open_images(exp.sequence_path, exp.reading) if exp.sequence_path is not None else None
    viewer = napari.Viewer(title=f"tapjump: {exp.path}")
    for data, kw, kind in layer_data(exp.positions, seq=seq, catalogue=exp.catalogue, diameter_um=exp.diameter_um):
        getattr(viewer, f"add_{kind}")(data, **kw)
    napari.run()
