"""Stage 5: tell jumps from cage motion.

The paper's notion: a jump is a displacement during which a grain moves far
more than the mean displacement of the grains of its layer, and in doing so
leaves its cage.  Per tap, each bead's displacement (after removing its
layer's median drift) is compared with its layer's typical displacement (the
mean over the layer, the largest displacements excluded so a jumper does not
raise its own reference); a candidate must exceed ``jump_ratio`` times that
mean and the absolute floor ``jump_min_D``, or have moved at least the shared
jump threshold (:data:`tapjump.conventions.JUMP_D`, 0.25 D) whatever its layer did: near the free
surface in early taps whole layers flow by 0.05-0.15 D per tap, and a bead that
drops 0.3-0.45 D there is only 2-4 times its layer's mean.  The cage test
compares the bead's Delaunay neighbours before and after the tap.  A candidate
is a jump if its cage broke or it moved at least the shared threshold.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from tapjump.conventions import AMBIGUOUS_D, JUMP_COLUMNS, JUMP_D, LAYER_D, layer_index

from .link import _steps

__all__ = ["JUMP_COLUMNS", "catalogue_jumps", "delaunay_neighbours"]



def delaunay_neighbours(points: np.ndarray, ids: np.ndarray) -> dict[int, set[int]]:
    """Neighbour sets (by id) from the Delaunay triangulation of 3D points."""
    from scipy.spatial import Delaunay

    out: dict[int, set[int]] = {int(i): set() for i in ids}
    if len(points) < 5:
        return out
    tri = Delaunay(points)
    indptr, indices = tri.vertex_neighbor_vertices
    for k in range(len(points)):
        out[int(ids[k])] = {int(ids[j]) for j in indices[indptr[k]:indptr[k + 1]]}
    return out


def catalogue_jumps(traj: pd.DataFrame, *, diameter_um: float, jump_ratio: float = 10.0,
                    jump_min_D: float = AMBIGUOUS_D, layer_D: float = LAYER_D, cage_min_change: int = 2,
                    trim: float = 5.0) -> tuple[pd.DataFrame, str]:
    """Jump catalogue of a linked positions table.

    Parameters
    ----------
    traj : DataFrame
        Linked positions (``tap, frame, particle, x_um, y_um, z_um``).
    diameter_um : float
        Bead diameter D.
    jump_ratio, jump_min_D : float
        Relative and absolute (in D) displacement thresholds of a candidate.
    layer_D : float
        Layer thickness in D.
    cage_min_change : int
        Delaunay neighbours lost plus gained that count as a broken cage.
    trim : float
        Displacements above ``trim`` times the layer median are left out of the layer mean.

    Returns
    -------
    jumps : DataFrame
        Columns :data:`JUMP_COLUMNS`, ranked by score (highest first).
    reason : str
        Why the catalogue is empty ("" when it is not).
    """
    n_taps = traj["tap"].nunique() if len(traj) else 0
    if len(traj) == 0:
        return pd.DataFrame(columns=JUMP_COLUMNS), "no beads found"
    if n_taps < 2:
        return pd.DataFrame(columns=JUMP_COLUMNS), "only one tap: a jump compares two consecutive images"
    st = _steps(traj)
    if st.empty:
        return pd.DataFrame(columns=JUMP_COLUMNS), "no bead was linked across two consecutive taps"
    st["layer"] = layer_index(st["z_before_um"], float(traj["z_um"].min()), layer_D * diameter_um)
    g = st.groupby(["tap", "layer"])
    for ax in "xyz":
        st[f"r{ax}"] = st[f"d{ax}_um"] - g[f"d{ax}_um"].transform("median")
    st["d_res"] = np.sqrt(st["rx"] ** 2 + st["ry"] ** 2 + st["rz"] ** 2)
    med = g["d_res"].transform("median")
    typical = st["d_res"].where(st["d_res"] <= trim * med)
    st["layer_mean_d_um"] = typical.groupby([st["tap"], st["layer"]]).transform("mean")
    st["ratio"] = st["d_res"] / st["layer_mean_d_um"]
    st["d_um"] = np.sqrt(st["dx_um"] ** 2 + st["dy_um"] ** 2 + st["dz_um"] ** 2)
    st["d_D"] = st["d_um"] / diameter_um
    relative = (st["ratio"] > jump_ratio) & (st["d_res"] > jump_min_D * diameter_um)
    cand = st[relative | (st["d_D"] >= JUMP_D)].copy()
    if cand.empty:
        return pd.DataFrame(columns=JUMP_COLUMNS), (f"no displacement above {jump_ratio:g} x its layer mean and "
                                                    f"{jump_min_D:g} D, nor of {JUMP_D:g} D or more")
    lost, gained = [], []
    frames = {t: f for t, f in traj.groupby("tap")}
    taps = np.sort(traj["tap"].unique())
    cache: dict = {}

    def neighbours(tap):
        if tap not in cache:
            f = frames[tap]
            cache[tap] = delaunay_neighbours(f[["z_um", "y_um", "x_um"]].to_numpy(float), f["particle"].to_numpy())
        return cache[tap]

    for row in cand.itertuples():
        prev_tap = taps[np.searchsorted(taps, row.tap) - 1]
        before = neighbours(prev_tap).get(int(row.particle), set())
        after = neighbours(row.tap).get(int(row.particle), set())
        lost.append(len(before - after))
        gained.append(len(after - before))
    cand["neighbours_lost"] = lost
    cand["neighbours_gained"] = gained
    broken = (cand["neighbours_lost"] + cand["neighbours_gained"]) >= cage_min_change
    jumps = cand[broken | (cand["d_D"] >= JUMP_D)].copy()
    if jumps.empty:
        return pd.DataFrame(columns=JUMP_COLUMNS), "displacement candidates found, but none broke its cage"
    jumps["downward"] = jumps["dz_um"] < 0
    jumps["score"] = jumps["ratio"] * (1.0 + 0.1 * (jumps["neighbours_lost"] + jumps["neighbours_gained"]))
    jumps = jumps.sort_values("score", ascending=False)
    out = jumps[JUMP_COLUMNS].reset_index(drop=True)
    out["layer"] = out["layer"].astype(np.int64)
    return out, ""
