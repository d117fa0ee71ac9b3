"""Which taps to render: the shortest tap range (and container axis) holding the jumps asked for."""

from __future__ import annotations

import numpy as np

from tapjump.errors import ParameterError

from .params import RenderParams
from .sources import PositionSource
from .window import Window, default_window

__all__ = ["choose_around_jumps"]


def _jump_z_ok(j, params: RenderParams, window: Window) -> np.ndarray:
    """Jumps whose bead, after the jump, is imaged in z: inside the stack, or cut by the section plane."""
    r = params.radius_um
    z = j["z_um"].to_numpy()
    if params.section_z_um is not None:
        return np.abs(z - params.section_z_um) < r
    return (z - r >= window.z_um[0]) & (z + r <= window.z_um[1])


def choose_around_jumps(source: PositionSource, k: int, params: RenderParams, window: Window | None = None,
                        max_taps: int | None = None, allowed_taps=None, min_taps: int | None = None):
    """Pick a container axis and a tap range holding at least ``k`` recorded jumps.

    Jumps (``d_D >= params.jump_threshold_D``) count when the bead after the
    jump lies in the scored volume: wholly inside the container (or the
    window) and inside the window's height range (for sections: cut by the
    section plane).  The shortest run of taps holding ``k`` of them wins.

    Parameters
    ----------
    source : PositionSource
        Must carry ``jumps`` (a simulation run with ``jumps.parquet``).
    k : int
        Jumps wanted.
    params : RenderParams
        Window size comes from ``window`` or the container diameter.
    window : Window, optional
        Window whose size (not position) is kept; default from the container.
    max_taps : int, optional
        Refuse ranges longer than this.
    allowed_taps : sequence of int, optional
        Search only among these taps (e.g. ``--taps 0:500``).
    min_taps : int, optional
        Widen the chosen range (alternately later and earlier, among the
        stored and allowed taps) to at least this many images, for sequences
        long enough to measure cage motion between the jumps.

    Returns
    -------
    (axis_yx_um, taps, window, n_jumps) : tuple
        Container axis (y, x) um, the contiguous taps to image (starting one
        before the first jump, unless ``min_taps`` widened the range), the
        window moved to the axis, and the number of jumps it holds.
    """
    if source.jumps is None:
        raise ParameterError("--around-jumps needs the simulator's jumps.parquet in the run directory; "
                             "render explicit --taps instead")
    j = source.jumps[source.jumps["d_D"] >= params.jump_threshold_D]
    stored = set(int(t) for t in source.taps)
    if allowed_taps is not None:
        stored &= set(int(t) for t in allowed_taps)
        j = j[j["tap"].isin(stored) & (j["tap"] - 1).isin(stored)]
    if len(j) < k:
        raise ParameterError(f"the run records {len(j)} jumps of at least {params.jump_threshold_D} D, fewer than "
                             f"the {k} asked for; ask for fewer or simulate more taps")
    if window is None:
        window = default_window(source, source.taps[:1], params)
    hx = 0.5 * (window.x_um[1] - window.x_um[0])
    hy = 0.5 * (window.y_um[1] - window.y_um[0])
    r = params.radius_um
    xy = j[["x_um", "y_um"]].to_numpy()
    if source.box_xy_um is not None:
        xy = np.mod(xy, np.array(source.box_xy_um))
    z_ok = _jump_z_ok(j, params, window)
    taps = j["tap"].to_numpy()
    cands = xy[z_ok]
    best = None
    for cx, cy in cands:
        d = xy - np.array([cx, cy])
        if source.box_xy_um is not None:
            d -= np.array(source.box_xy_um) * np.round(d / np.array(source.box_xy_um))
        if params.container_diameter_um is not None:
            inside = np.hypot(d[:, 0], d[:, 1]) + r <= 0.5 * params.container_diameter_um
        else:
            inside = (np.abs(d[:, 0]) + r <= hx) & (np.abs(d[:, 1]) + r <= hy)
        t = np.sort(taps[inside & z_ok])
        if len(t) < k:
            continue
        spans = t[k - 1:] - t[: len(t) - k + 1]
        i = int(np.argmin(spans))
        cand = (int(spans[i]), int(t[i]), int(t[i + k - 1]), (float(cy), float(cx)))
        if best is None or cand[0] < best[0]:
            best = cand
    if best is None:
        raise ParameterError(f"no placement of the field of view holds {k} jumps at once; ask for fewer jumps "
                             "or use a larger window / container")
    _, t0, t1, axis = best
    tap_list = [t for t in range(max(t0 - 1, int(source.taps[0])), t1 + 1) if t in stored]
    if not tap_list:
        raise ParameterError(f"the chosen jumps (taps {t0}..{t1}) fall on taps whose positions are not stored; "
                             "simulate with --save-every 1 or pick --taps among the stored ones")
    if min_taps is not None and len(tap_list) < min_taps:
        avail = sorted(stored)
        lo_i, hi_i = avail.index(tap_list[0]), avail.index(tap_list[-1])
        while hi_i - lo_i + 1 < min_taps and (lo_i > 0 or hi_i < len(avail) - 1):
            if hi_i < len(avail) - 1:
                hi_i += 1
            if hi_i - lo_i + 1 < min_taps and lo_i > 0:
                lo_i -= 1
        tap_list = avail[lo_i:hi_i + 1]
        if len(tap_list) < min_taps:
            raise ParameterError(f"only {len(tap_list)} taps are stored (and allowed) around the chosen jumps, fewer "
                                 f"than the {min_taps} asked for; ask for fewer taps")
    if max_taps is not None and len(tap_list) > max_taps:
        raise ParameterError(f"{k} jumps need {len(tap_list)} taps ({tap_list[0]}..{tap_list[-1]}), more than the "
                             f"{max_taps} allowed; ask for fewer jumps")
    cy, cx = axis
    win = Window((cx - hx, cx + hx), (cy - hy, cy + hy), window.z_um)
    return axis, tap_list, win, _count_jumps(j, axis, tap_list, params, win, source)


def _count_jumps(j, axis, tap_list, params, win, source) -> int:
    """Number of jumps in the scored volume for the chosen axis and taps."""
    xy = j[["x_um", "y_um"]].to_numpy()
    d = xy - np.array([axis[1], axis[0]])
    if source.box_xy_um is not None:
        d -= np.array(source.box_xy_um) * np.round(d / np.array(source.box_xy_um))
    r = params.radius_um
    if params.container_diameter_um is not None:
        inside = np.hypot(d[:, 0], d[:, 1]) + r <= 0.5 * params.container_diameter_um
    else:
        hx = 0.5 * (win.x_um[1] - win.x_um[0])
        hy = 0.5 * (win.y_um[1] - win.y_um[0])
        inside = (np.abs(d[:, 0]) + r <= hx) & (np.abs(d[:, 1]) + r <= hy)
    z_ok = _jump_z_ok(j, params, win)
    in_taps = np.isin(j["tap"].to_numpy(), tap_list[1:])
    return int((inside & z_ok & in_taps).sum())
