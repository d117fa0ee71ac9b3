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

__all__ = ["NAPARI_MISSING", "layer_data", "section_points"]

NAPARI_MISSING = ("`tapjump view` needs napari, which is not installed. Fix: pip install -e '.[view]' "
                  "(from the tapjump source tree) or pip install 'napari[all]'")


def layer_data(positions: pd.DataFrame, *, seq=None, catalogue: pd.DataFrame | None = None,
               diameter_um: float = DIAMETER_UM, truth: pd.DataFrame | None = None) -> list:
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
        Bead diameter D, µm (point size where ``r_um`` is absent).
    truth : pandas.DataFrame, optional
        The renderer's ``truth.parquet``: drawn as a points layer "truth" beside the beads found.

    Returns
    -------
    list of (data, dict, str)
        ``image`` (lazy dask array (T, Z, Y, X), only with ``seq``), ``points`` "beads" (N, 4)
        rows (t, z, y, x) µm, the bead centres, with ``features`` particle, tap and ``r_um`` (from
        which :func:`section_points` draws each bead's section of the shown slice), ``tracks``
        "tracks" (N, 5) rows (track id, t, z, y, x) sorted by track then time, ``points`` "truth"
        (the true centres, cyan rings round the yellow centres found) with ``truth``, and where a catalogue is given ``vectors`` "jumps" (N, 2, 4): the position
        before each jump and the step to the position after, at the jump's image, with the
        catalogue rows in ``metadata["catalogue"]``.  Beads at taps without an image are left out.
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
    r = p["r_um"].to_numpy(float) if "r_um" in p else np.full(len(p), 0.5 * float(diameter_um))
    r = np.where(np.isfinite(r) & (r > 0), r, 0.5 * float(diameter_um))
    feats = pd.DataFrame({"particle": p["particle"].to_numpy(np.int64), "tap": p["tap"].to_numpy(np.int64),
                          "r_um": r})
    layers.append((pts, {"name": "beads", "features": feats, "size": 0.08 * float(diameter_um),
                         "face_color": "yellow", "border_width": 0}, "points"))
    order = np.lexsort((t_index, p["particle"].to_numpy()))
    tracks = np.column_stack([p["particle"].to_numpy(np.int64)[order], pts[order]])
    layers.append((tracks, {"name": "tracks", "tail_length": 10}, "tracks"))
    if truth is not None and len(truth):
        tr = truth[truth["tap"].isin(list(tap_to_t))]
        tt = tr["tap"].map(tap_to_t).to_numpy(np.int64)
        tzyx = tr[["z_um", "y_um", "x_um"]].to_numpy(float)
        tp = np.column_stack([tt, tzyx]) if pts.shape[1] == 4 else np.column_stack([tt, tzyx[:, 1:]])
        layers.append((tp, {"name": "truth", "size": 0.08 * float(diameter_um), "face_color": "transparent",
                            "border_color": "cyan", "border_width": 0.25,
                            "features": pd.DataFrame({"particle": tr["particle"].to_numpy(np.int64)})}, "points"))
    if catalogue is not None and len(catalogue):
        c = catalogue[catalogue["tap"].isin(list(tap_to_t))]
        ct = c["tap"].map(tap_to_t).to_numpy(np.int64)
        before = c[["z_before_um", "y_before_um", "x_before_um"]].to_numpy(float)
        step = c[["z_um", "y_um", "x_um"]].to_numpy(float) - before
        if pts.shape[1] == 3:
            before, step = before[:, 1:], step[:, 1:]
        start = np.column_stack([ct, before])
        direction = np.column_stack([np.zeros(len(c)), step])
        vec = np.stack([start, direction], axis=1)
        rows = c.assign(frame=ct).to_dict("records")
        layers.append((vec, {"name": "jumps", "edge_color": "red", "edge_width": 0.1 * diameter_um,
                             "vector_style": "arrow", "out_of_slice_display": True,
                             "features": pd.DataFrame({"particle": c["particle"].to_numpy(np.int64),
                                                       "tap": c["tap"].to_numpy(np.int64)}),
                             "metadata": {"catalogue": rows}}, "vectors"))
    return layers


def section_points(centres: np.ndarray, radii: np.ndarray, t: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """The beads' sections in the slice at height ``z`` of image ``t``: circle centres and diameters.

    A horizontal section at distance h from a bead's centre is a disc of radius sqrt(R^2 - h^2).

    Parameters
    ----------
    centres : numpy.ndarray
        (N, 4) rows (t, z, y, x), µm (the "beads" layer).
    radii : numpy.ndarray
        (N,) bead radii R, µm.
    t : float
        Image index shown.
    z : float
        Height of the slice shown, µm.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        (M, 4) rows (t, z, y, x) of the beads the slice cuts, and their section diameters 2 sqrt(R^2 - h^2), µm.
    """
    centres = np.asarray(centres, float)
    radii = np.asarray(radii, float)
    if centres.ndim != 2 or centres.shape[1] != 4:
        return np.zeros((0, 4)), np.zeros(0)
    h = centres[:, 1] - z
    keep = (np.rint(centres[:, 0]) == np.rint(t)) & (np.abs(h) < radii)
    pts = centres[keep].copy()
    pts[:, 1] = z
    return pts, 2.0 * np.sqrt(radii[keep] ** 2 - h[keep] ** 2)
