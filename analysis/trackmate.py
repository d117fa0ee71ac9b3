"""Tracks for Fiji: a TrackMate XML file of the tracked beads (``tapjump export --trackmate``).

TrackMate (Fiji: Plugins > Tracking > TrackMate; File > Load a TrackMate file) reads a ``Model``
of spots per frame and tracks of edges between them.  Each bead at each image is a spot: its
centre in µm (``POSITION_X, POSITION_Y, POSITION_Z``, image frame, z up), ``FRAME`` the image
index, ``POSITION_T`` the tap number, ``RADIUS`` the fitted radius (µm) and ``QUALITY`` the
inverse of its mean position uncertainty (µm^-1; 0 where unknown).  Each trajectory
(``particle``) with two or more images is a track whose id is the particle id; its edges join
consecutive images.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd

from tapjump.conventions import DIAMETER_UM
from tapjump.errors import SequenceError

__all__ = ["trackmate_tree", "write_trackmate", "GENERATOR"]

#: Written as the ``generator`` attribute of the root: marks files tapjump may replace.
GENERATOR = "tapjump export"

SPOT_FEATURES = [("QUALITY", "Quality", "Q", "QUALITY", "false"), ("POSITION_X", "X", "X", "POSITION", "false"),
                 ("POSITION_Y", "Y", "Y", "POSITION", "false"), ("POSITION_Z", "Z", "Z", "POSITION", "false"),
                 ("POSITION_T", "T", "T", "TIME", "false"), ("FRAME", "Frame", "Frame", "NONE", "true"),
                 ("RADIUS", "Radius", "R", "LENGTH", "false"), ("VISIBILITY", "Visibility", "Visibility", "NONE",
                                                                "true"),
                 ("ESTIMATED_DIAMETER", "Estimated diameter", "Diam.", "LENGTH", "false")]
EDGE_FEATURES = [("SPOT_SOURCE_ID", "Source spot ID", "Source ID", "NONE", "true"),
                 ("SPOT_TARGET_ID", "Target spot ID", "Target ID", "NONE", "true"),
                 ("EDGE_TIME", "Edge time", "T", "TIME", "false"),
                 ("DISPLACEMENT", "Displacement", "Disp.", "LENGTH", "false")]
TRACK_FEATURES = [("TRACK_ID", "Track ID", "ID", "NONE", "true"), ("NUMBER_SPOTS", "Number of spots in track",
                                                                  "N spots", "NONE", "true"),
                  ("TRACK_START", "Track start", "Track start", "TIME", "false"),
                  ("TRACK_STOP", "Track stop", "Track stop", "TIME", "false")]


def _declare(parent, tag, feats):
    el = ET.SubElement(parent, tag)
    for f, name, short, dim, isint in feats:
        ET.SubElement(el, "Feature", feature=f, name=name, shortname=short, dimension=dim, isint=isint)


def _num(v) -> str:
    return repr(float(v))


def trackmate_tree(positions: pd.DataFrame, *, diameter_um: float = DIAMETER_UM, voxel_um=None,
                   shape=None, image_path=None) -> ET.ElementTree:
    """The TrackMate XML tree of a positions table.

    Parameters
    ----------
    positions : pandas.DataFrame
        ``tap, particle, x_um, y_um, z_um`` and, where present, ``r_um``, ``sigma_x_um``,
        ``sigma_y_um``, ``sigma_z_um`` (µm).
    diameter_um : float
        Bead diameter D, µm: the radius of spots without ``r_um``.
    voxel_um : (dz, dy, dx), optional
        Voxel size in µm, for the ``ImageData`` settings.
    shape : (Z, Y, X), optional
        Stack shape, for the ``ImageData`` settings.
    image_path : path-like, optional
        The image sequence, named in ``ImageData``.

    Returns
    -------
    xml.etree.ElementTree.ElementTree
    """
    need = {"tap", "particle", "x_um", "y_um", "z_um"}
    if not need <= set(positions.columns):
        raise SequenceError(None, f"the positions table lacks {sorted(need - set(positions.columns))}",
                            "export the output of tapjump track (positions.parquet)")
    pos = positions.sort_values(["tap", "particle"]).reset_index(drop=True)
    taps = np.unique(pos["tap"].to_numpy(np.int64))
    frame_of = {int(t): i for i, t in enumerate(taps)}
    frame = pos["tap"].map(frame_of).to_numpy(np.int64)
    r = pos["r_um"].to_numpy(float) if "r_um" in pos else np.full(len(pos), 0.5 * diameter_um)
    r = np.where(np.isfinite(r), r, 0.5 * diameter_um)
    sig = [c for c in ("sigma_x_um", "sigma_y_um", "sigma_z_um") if c in pos]
    if sig:
        s = pos[sig].to_numpy(float).mean(axis=1)
        quality = np.where(np.isfinite(s) & (s > 0), 1.0 / np.where(s > 0, s, 1.0), 0.0)
    else:
        quality = np.zeros(len(pos))
    ids = np.arange(len(pos))
    root = ET.Element("TrackMate", version="7.11.1", generator=GENERATOR)
    ET.SubElement(root, "Log").text = "Written by tapjump export from the tracked positions."
    model = ET.SubElement(root, "Model", spatialunits="µm", timeunits="tap")
    decl = ET.SubElement(model, "FeatureDeclarations")
    _declare(decl, "SpotFeatures", SPOT_FEATURES)
    _declare(decl, "EdgeFeatures", EDGE_FEATURES)
    _declare(decl, "TrackFeatures", TRACK_FEATURES)
    spots = ET.SubElement(model, "AllSpots", nspots=str(len(pos)))
    x, y, z = (pos[c].to_numpy(float) for c in ("x_um", "y_um", "z_um"))
    tap = pos["tap"].to_numpy(np.int64)
    for f in range(len(taps)):
        sf = ET.SubElement(spots, "SpotsInFrame", frame=str(f))
        for k in np.flatnonzero(frame == f):
            ET.SubElement(sf, "Spot", ID=str(ids[k]), name=f"ID{ids[k]}", QUALITY=_num(quality[k]),
                          POSITION_X=_num(x[k]), POSITION_Y=_num(y[k]), POSITION_Z=_num(z[k]),
                          POSITION_T=_num(tap[k]), FRAME=str(f), RADIUS=_num(r[k]), VISIBILITY="1",
                          ESTIMATED_DIAMETER=_num(2 * r[k]))
    tracks = ET.SubElement(model, "AllTracks")
    kept = []
    part = pos["particle"].to_numpy(np.int64)
    order = np.lexsort((tap, part))
    starts = np.flatnonzero(np.r_[True, part[order][1:] != part[order][:-1]])
    for a, b in zip(starts, np.r_[starts[1:], len(order)]):
        rows = order[a:b]
        if len(rows) < 2:
            continue
        pid = int(part[rows[0]])
        tr = ET.SubElement(tracks, "Track", name=f"Track_{pid}", TRACK_ID=str(pid), NUMBER_SPOTS=str(len(rows)),
                           TRACK_START=_num(tap[rows[0]]), TRACK_STOP=_num(tap[rows[-1]]))
        for i, j in zip(rows[:-1], rows[1:]):
            d = math.sqrt((x[j] - x[i]) ** 2 + (y[j] - y[i]) ** 2 + (z[j] - z[i]) ** 2)
            ET.SubElement(tr, "Edge", SPOT_SOURCE_ID=str(ids[i]), SPOT_TARGET_ID=str(ids[j]),
                          EDGE_TIME=_num(0.5 * (tap[i] + tap[j])), DISPLACEMENT=_num(d))
        kept.append(pid)
    filt = ET.SubElement(model, "FilteredTracks")
    for pid in kept:
        ET.SubElement(filt, "TrackID", TRACK_ID=str(pid))
    settings = ET.SubElement(root, "Settings")
    dz, dy, dx = voxel_um if voxel_um is not None else (1.0, 1.0, 1.0)
    Z, Y, X = shape if shape is not None else (1, 1, 1)
    p = Path(image_path) if image_path is not None else None
    ET.SubElement(settings, "ImageData", filename=p.name if p else "", folder=str(p.parent) if p else "",
                  width=str(X), height=str(Y), nslices=str(Z), nframes=str(len(taps)), pixelwidth=_num(dx),
                  pixelheight=_num(dy), voxeldepth=_num(0 if not math.isfinite(dz) else dz), timeinterval="1.0")
    ET.SubElement(settings, "InitialSpotFilter", feature="QUALITY", value="0.0", isabove="true")
    ET.SubElement(settings, "SpotFilterCollection")
    ET.SubElement(settings, "TrackFilterCollection")
    ET.indent(root)
    return ET.ElementTree(root)


def write_trackmate(positions: pd.DataFrame, path, **kwargs) -> Path:
    """Write :func:`trackmate_tree` to ``path`` atomically; returns the path."""
    import io

    from tapjump.files import atomic_write_bytes

    buf = io.BytesIO()
    trackmate_tree(positions, **kwargs).write(buf, encoding="UTF-8", xml_declaration=True)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path
