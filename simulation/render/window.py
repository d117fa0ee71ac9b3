"""Where the image sits: the imaged box, the container axis, and the beads (with periodic copies) it holds."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tapjump.errors import ParameterError

from .params import RenderParams
from .sources import PositionSource

__all__ = ["Window", "window_centre_yx", "default_window"]


@dataclass(frozen=True)
class Window:
    """The imaged box in the image frame (micrometres), half-open ranges.

    Parameters
    ----------
    x_um, y_um, z_um : tuple of 2 float
        (low, high) edges of the imaged volume.  The voxel count along an axis
        is ``round((high - low) / voxel)``; the first voxel centre is
        ``low + voxel / 2``.  For sections ``z_um`` is ignored.
    """

    x_um: tuple
    y_um: tuple
    z_um: tuple

    def grid(self, voxel_um) -> tuple[tuple[int, int, int], tuple[float, float, float]]:
        """Shape (Z, Y, X) and origin (z, y, x) of the first voxel centre at ``voxel_um``."""
        shape, origin = [], []
        for (lo, hi), d, axis in zip((self.z_um, self.y_um, self.x_um), voxel_um, "zyx"):
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ParameterError(f"window {axis}_um = ({lo}, {hi}): give finite edges in um")
            n = int(round((hi - lo) / d))
            if n < 1:
                raise ParameterError(f"window {axis}_um = ({lo}, {hi}) at voxel {d} um gives an empty image; "
                                     f"widen the {axis} range or use a smaller voxel")
            shape.append(n)
            origin.append(lo + 0.5 * d)
        return tuple(shape), tuple(origin)

    def to_dict(self) -> dict:
        return {"x_um": list(self.x_um), "y_um": list(self.y_um), "z_um": list(self.z_um)}


def window_centre_yx(window: Window) -> tuple[float, float]:
    """(y, x) centre of a window, micrometres."""
    return (0.5 * (window.y_um[0] + window.y_um[1]), 0.5 * (window.x_um[0] + window.x_um[1]))


def _wrap_near(xy, box, ref):
    """Periodic copy of xy nearest to ref."""
    return xy - box * np.round((xy - ref) / box)


def _placed(source: PositionSource, tap, params: RenderParams, window: Window, axis_yx):
    """Beads of one tap as rendered: ids, copy index, centres (z, y, x) um, radii."""
    ids, xyz, r = source.frame(tap)
    if not (np.isfinite(xyz).all() and np.isfinite(r).all()):
        bad = int(np.nonzero(~(np.isfinite(xyz).all(axis=1) & np.isfinite(r)))[0][0])
        raise ParameterError(f"tap {tap}: particle {int(ids[bad])} has a NaN or infinite position or radius; "
                             "fix the positions before rendering")
    copies = [(0, 0)]
    if source.box_xy_um is not None:
        box = np.array(source.box_xy_um)
        ref = np.array([axis_yx[1], axis_yx[0]])
        xyz = xyz.copy()
        xyz[:, :2] = _wrap_near(xyz[:, :2], box, ref)
        copies += [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1) if (a, b) != (0, 0)]
    all_ids, all_copy, all_c, all_r = [], [], [], []
    lo = np.array([window.x_um[0], window.y_um[0]])
    hi = np.array([window.x_um[1], window.y_um[1]])
    for ci, (a, b) in enumerate(copies):
        c = xyz.copy()
        if ci:
            c[:, 0] += a * source.box_xy_um[0]
            c[:, 1] += b * source.box_xy_um[1]
        keep = np.all((c[:, :2] + r[:, None] > lo) & (c[:, :2] - r[:, None] < hi), axis=1)
        if params.container_diameter_um is not None:
            rho = np.hypot(c[:, 1] - axis_yx[0], c[:, 0] - axis_yx[1])
            keep &= rho + r <= 0.5 * params.container_diameter_um
        all_ids.append(ids[keep])
        all_copy.append(np.full(int(keep.sum()), ci, np.int64))
        all_c.append(c[keep][:, ::-1])
        all_r.append(r[keep])
    return (np.concatenate(all_ids), np.concatenate(all_copy), np.concatenate(all_c), np.concatenate(all_r))


def default_window(source: PositionSource, taps, params: RenderParams) -> Window:
    """Window covering the container (or the periodic box, or the beads), floor to top of the pile."""
    dz, dy, dx = params.voxel_um
    zmax, lo_xy, hi_xy = 0.0, None, None
    for t in (taps[0], taps[-1]) if len(taps) > 1 else taps:
        _, xyz, r = source.frame(t)
        zmax = max(zmax, float(np.max(xyz[:, 2] + r)))
        lo = (xyz[:, :2] - r[:, None]).min(axis=0)
        hi = (xyz[:, :2] + r[:, None]).max(axis=0)
        lo_xy = lo if lo_xy is None else np.minimum(lo_xy, lo)
        hi_xy = hi if hi_xy is None else np.maximum(hi_xy, hi)
    zlo = params.floor_z_um
    nz = max(1, int(math.ceil((zmax - zlo) / dz)))
    if params.container_diameter_um is not None:
        cy, cx = _axis(source, params, None)
        half_y = (math.ceil(0.5 * params.container_diameter_um / dy) + 2) * dy
        half_x = (math.ceil(0.5 * params.container_diameter_um / dx) + 2) * dx
        return Window((cx - half_x, cx + half_x), (cy - half_y, cy + half_y), (zlo, zlo + nz * dz))
    if source.box_xy_um is not None:
        return Window((0.0, source.box_xy_um[0]), (0.0, source.box_xy_um[1]), (zlo, zlo + nz * dz))
    return Window((float(lo_xy[0]), float(hi_xy[0])), (float(lo_xy[1]), float(hi_xy[1])), (zlo, zlo + nz * dz))


def _axis(source: PositionSource, params: RenderParams, window: Window | None):
    if params.container_axis_yx_um is not None:
        return tuple(params.container_axis_yx_um)
    if source.box_xy_um is not None:
        return (0.5 * source.box_xy_um[1], 0.5 * source.box_xy_um[0])
    if window is not None:
        return window_centre_yx(window)
    raise ParameterError("container_axis_yx_um is needed for a container around a positions table without a box; "
                         "give it (y, x) in um or a window")
