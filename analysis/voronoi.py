"""Local packing fraction from Voronoi cells, and the neighbour-change (cage-break) rate.

Per tap, the Voronoi tessellation of the bead centres (scipy/Qhull) gives each bead a cell;
the local packing fraction is the bead volume (π D³ / 6, monodisperse) over the cell volume.
Boundary cells are excluded: a cell is interior when it is bounded and all its vertices lie
inside the convex hull of the tap's centres (a cell reaching beyond it borders space the images do
not show, where its true neighbours are missing), and its bead is at least ``edge_D`` inside that
hull (0 by default: the vertex test alone).  The packing fraction of a set of cells is their bead volume over their
total cell volume (``phi``); ``phi_mean`` is the plain mean of the local values.

Neighbours are the Delaunay edges shorter than ``neighbour_cut_D``.  A bead's cage breaks at
tap t when it loses plus gains at least ``cage_min_change`` neighbours between images t-1 and t,
counting only neighbours seen in both images and only beads with an interior cell in both.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from tapjump.conventions import LAYER_D

__all__ = ["voronoi_cells", "phi_summary", "neighbour_changes"]


def _hull(pts: np.ndarray):
    from scipy.spatial import ConvexHull, QhullError

    try:
        return ConvexHull(pts).equations        # n·x + c <= 0 inside, n unit
    except (QhullError, ValueError):
        return None


def _hull_distance(pts: np.ndarray, eq=None) -> np.ndarray:
    eq = _hull(pts) if eq is None else eq
    if eq is None:
        return np.zeros(len(pts))
    return np.maximum(-(pts @ eq[:, :3].T + eq[:, 3]).max(axis=1), 0.0)


def _interior_cells(pts: np.ndarray, edge_um: float):
    """(interior mask, cell volumes (NaN where not interior), hull distances) of one tap.

    Interior: a bounded Voronoi cell whose vertices all lie inside the convex hull of the centres
    (1e-6 relative tolerance), of a bead at least ``edge_um`` inside that hull.
    """
    from scipy.spatial import ConvexHull, QhullError, Voronoi

    n = len(pts)
    vol = np.full(n, np.nan)
    eq = _hull(pts) if n >= 5 else None
    if eq is None:
        return np.zeros(n, bool), vol, np.zeros(n)
    hd = _hull_distance(pts, eq)
    try:
        vor = Voronoi(pts)
    except (QhullError, ValueError):
        return np.zeros(n, bool), vol, hd
    tol = 1e-6 * float(np.ptp(pts, axis=0).max())
    inside = np.zeros(n, bool)
    for i in np.flatnonzero(hd >= edge_um):
        reg = vor.regions[vor.point_region[i]]
        if not reg or -1 in reg:
            continue
        v = vor.vertices[reg]
        if ((v @ eq[:, :3].T + eq[:, 3]) > tol).any():
            continue
        try:
            vol[i] = ConvexHull(v).volume
        except (QhullError, ValueError):
            continue
        inside[i] = True
    return inside, vol, hd


def voronoi_cells(positions: pd.DataFrame, *, diameter_um: float, edge_D: float = 0.0, layer_D: float = LAYER_D,
                  z0_um: float | None = None, progress: bool = False) -> pd.DataFrame:
    """Voronoi cell volume and local packing fraction of every interior bead at every tap.

    Parameters
    ----------
    positions : pandas.DataFrame
        ``tap, particle, x_um, y_um, z_um`` (µm).
    diameter_um : float
        Bead diameter D, µm.
    edge_D : float
        Beads closer than this to the convex hull of their tap's centres are excluded too, D.
    layer_D : float
        Layer thickness for the ``layer`` column, D.
    z0_um : float, optional
        Bottom of layer 0, µm (default the lowest centre of the table).
    progress : bool
        Show a progress bar over taps.

    Returns
    -------
    pandas.DataFrame
        ``tap, particle, x_um, y_um, z_um, layer, hull_distance_D, volume_um3, phi_local`` for the
        interior beads with a bounded cell.
    """
    from tqdm.auto import tqdm

    z0 = float(positions["z_um"].min()) if z0_um is None else float(z0_um)
    vb = np.pi * diameter_um ** 3 / 6.0
    out = []
    groups = positions.groupby("tap", sort=True)
    for tap, g in tqdm(groups, total=groups.ngroups, desc="voronoi", unit="tap", disable=not progress):
        pts = g[["x_um", "y_um", "z_um"]].to_numpy(float)
        ok, vol, hd = _interior_cells(pts, edge_D * diameter_um)
        hd = hd / diameter_um
        if not ok.any():
            continue
        s = g.loc[ok, ["tap", "particle", "x_um", "y_um", "z_um"]].copy()
        s["layer"] = np.floor((s["z_um"] - z0) / (layer_D * diameter_um)).astype(np.int64)
        s["hull_distance_D"] = hd[ok]
        s["volume_um3"] = vol[ok]
        s["phi_local"] = vb / vol[ok]
        out.append(s)
    cols = ["tap", "particle", "x_um", "y_um", "z_um", "layer", "hull_distance_D", "volume_um3", "phi_local"]
    if not out:
        return pd.DataFrame({c: pd.Series(dtype=float) for c in cols})
    return pd.concat(out, ignore_index=True)[cols]


def phi_summary(cells: pd.DataFrame, *, diameter_um: float, by=("tap",)) -> pd.DataFrame:
    """Packing fraction of groups of Voronoi cells.

    Parameters
    ----------
    cells : pandas.DataFrame
        Output of :func:`voronoi_cells`.
    diameter_um : float
        Bead diameter D, µm.
    by : sequence of str
        Grouping columns (``("tap",)``, ``("layer",)``, ``("tap", "layer")``).

    Returns
    -------
    pandas.DataFrame
        The grouping columns, ``n_cells, phi`` (bead volume over cell volume), ``phi_mean``,
        ``phi_std`` (of the local values) and ``phi_err`` (standard error of ``phi_mean``).
    """
    vb = np.pi * diameter_um ** 3 / 6.0
    g = cells.groupby(list(by))
    out = pd.DataFrame({"n_cells": g.size(), "phi": g.size() * vb / g["volume_um3"].sum(),
                        "phi_mean": g["phi_local"].mean(), "phi_std": g["phi_local"].std(ddof=1)})
    out["phi_err"] = out["phi_std"] / np.sqrt(out["n_cells"])
    return out.reset_index()


def _neighbours(pts: np.ndarray, ids: np.ndarray, cut_um: float) -> dict:
    from scipy.spatial import Delaunay, QhullError

    nb = {int(i): set() for i in ids}
    if len(pts) < 5:
        return nb
    try:
        tri = Delaunay(pts)
    except (QhullError, ValueError):
        return nb
    s = tri.simplices
    e = np.concatenate([s[:, [a, b]] for a in range(4) for b in range(a + 1, 4)])
    e = np.unique(np.sort(e, axis=1), axis=0)
    ln = np.linalg.norm(pts[e[:, 0]] - pts[e[:, 1]], axis=1)
    for a, b in e[ln < cut_um]:
        nb[int(ids[a])].add(int(ids[b]))
        nb[int(ids[b])].add(int(ids[a]))
    return nb


def neighbour_changes(positions: pd.DataFrame, *, diameter_um: float, edge_D: float = 0.0,
                      neighbour_cut_D: float = 1.5, cage_min_change: int = 2,
                      progress: bool = False) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Neighbours lost and gained by each interior bead between consecutive images.

    Parameters
    ----------
    positions : pandas.DataFrame
        ``tap, particle, x_um, y_um, z_um`` (µm).
    diameter_um : float
        Bead diameter D, µm.
    edge_D : float
        Only beads with an interior Voronoi cell (see the module notes; ``edge_D`` as in
        :func:`voronoi_cells`) at both images are compared, D.
    neighbour_cut_D : float
        Longest Delaunay edge that makes two beads neighbours, D.
    cage_min_change : int
        Lost plus gained neighbours that break a cage.
    progress : bool
        Show a progress bar over taps.

    Returns
    -------
    (pandas.DataFrame, pandas.DataFrame)
        Per bead: ``tap, particle, x_um, y_um, z_um, lost, gained, broken``; per tap: ``tap,
        n_beads, n_broken, rate, rate_err`` (binomial standard error).
    """
    from tqdm.auto import tqdm

    taps = np.unique(positions["tap"].to_numpy(np.int64))
    by_tap = {int(t): g for t, g in positions.groupby("tap", sort=True)}
    prev = None
    rows, per = [], []
    for t in tqdm(taps, desc="neighbours", unit="tap", disable=not progress):
        g = by_tap[int(t)]
        pts = g[["x_um", "y_um", "z_um"]].to_numpy(float)
        ids = g["particle"].to_numpy(np.int64)
        inside = set(ids[_interior_cells(pts, edge_D * diameter_um)[0]].tolist())
        nb = _neighbours(pts, ids, neighbour_cut_D * diameter_um)
        cur = (int(t), nb, inside, set(ids.tolist()), g.set_index("particle"))
        if prev is not None and prev[0] == int(t) - 1:
            _, nb0, in0, all0, _ = prev
            common = all0 & cur[3]
            n_b = n_k = 0
            for p in sorted(in0 & inside):
                a, b = nb0[p] & common, nb[p] & common
                lost, gained = len(a - b), len(b - a)
                broken = lost + gained >= cage_min_change
                r = cur[4].loc[p]
                rows.append((int(t), p, float(r["x_um"]), float(r["y_um"]), float(r["z_um"]), lost, gained, broken))
                n_b += 1
                n_k += int(broken)
            rate = n_k / n_b if n_b else np.nan
            per.append((int(t), n_b, n_k, rate, np.sqrt(rate * (1 - rate) / n_b) if n_b else np.nan))
        prev = cur
    beads = pd.DataFrame(rows, columns=["tap", "particle", "x_um", "y_um", "z_um", "lost", "gained", "broken"])
    return beads, pd.DataFrame(per, columns=["tap", "n_beads", "n_broken", "rate", "rate_err"])
