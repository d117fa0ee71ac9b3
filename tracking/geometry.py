"""The geometry of one image as one object: voxel grid, bead size, PSF, container and floor.

Every stage of the tracker takes a :class:`Geometry` instead of a voxel size,
an origin, a radius, PSF widths and a wall passed one by one.  The tracker
learns some of it from the first tap (the container wall, the PSF, the floor)
and hands on a geometry that holds them (:meth:`Geometry.replace`).  A fit on
block means works on :meth:`Geometry.binned`, the geometry of the block grid.

Lengths are micrometres in the image frame (z up); voxel (k, j, i) is centred
at ``origin_um + (k dz, j dy, i dx)``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Geometry", "Container"]


@dataclass(frozen=True)
class Container:
    """A cylinder wall found in the image: axis (y, x) and inner diameter in micrometres."""

    axis_yx_um: tuple[float, float]
    diameter_um: float

    def inside(self, shape_yx, origin_yx, voxel_yx, margin_um: float = 0.0) -> np.ndarray:
        """Mask (Y, X) of the pixels whose centres lie inside the wall, ``margin_um`` in from it."""
        y = origin_yx[0] + voxel_yx[0] * np.arange(shape_yx[0])
        x = origin_yx[1] + voxel_yx[1] * np.arange(shape_yx[1])
        r2 = (y[:, None] - self.axis_yx_um[0]) ** 2 + (x[None, :] - self.axis_yx_um[1]) ** 2
        return r2 < (0.5 * self.diameter_um - margin_um) ** 2

    def to_dict(self) -> dict:
        return {"kind": "cylinder", "diameter_um": self.diameter_um, "axis_yx_um": list(self.axis_yx_um)}


def _floats(v, n: int, name: str) -> tuple:
    t = tuple(float(x) for x in v)
    if len(t) != n or not all(math.isfinite(x) for x in t):
        raise ValueError(f"{name}={v!r}: give {n} finite numbers")
    return t


@dataclass(frozen=True)
class Geometry:
    """Where an image's voxels lie and what the image shows.

    Parameters
    ----------
    voxel_um : (dz, dy, dx)
        Voxel size, µm (for single sections dz may be NaN: it is not used).
    origin_um : (z, y, x)
        Centre of voxel (0, 0, 0), µm.
    radius_um : float or None
        Nominal bead radius R = D / 2, µm.
    psf_sigma_um : (sigma_z, sigma_xy)
        Widths of the Gaussian PSF, µm; (0, 0) where not known yet.
    container : Container or None
        The container wall (its glass is dark and part of the image model).
    z_floor_um : float or None
        Height of the container floor, µm.
    """

    voxel_um: tuple
    origin_um: tuple = (0.0, 0.0, 0.0)
    radius_um: float | None = None
    psf_sigma_um: tuple = (0.0, 0.0)
    container: Container | None = None
    z_floor_um: float | None = None

    def __post_init__(self):
        vox = tuple(float(x) for x in self.voxel_um)
        if len(vox) != 3 or not all(x > 0 for x in vox[1:]) or not (vox[0] > 0 or math.isnan(vox[0])):
            raise ValueError(f"voxel_um={self.voxel_um!r}: give three voxel sizes > 0 (dz, dy, dx) in µm")
        object.__setattr__(self, "voxel_um", vox)
        object.__setattr__(self, "origin_um", _floats(self.origin_um, 3, "origin_um"))
        object.__setattr__(self, "psf_sigma_um", _floats(self.psf_sigma_um, 2, "psf_sigma_um"))
        if self.radius_um is not None:
            object.__setattr__(self, "radius_um", float(self.radius_um))

    @property
    def wall(self):
        """``(axis_yx_um, diameter_um)`` of the container, as the image model takes it, or None."""
        return None if self.container is None else (self.container.axis_yx_um, self.container.diameter_um)

    def bounds(self, shape) -> tuple[np.ndarray, np.ndarray]:
        """Low and high corners (z, y, x) of the imaged box of an image of ``shape`` voxels, µm."""
        lo = np.asarray(self.origin_um, float) - 0.5 * np.asarray(self.voxel_um, float)
        hi = lo + np.asarray(shape, float) * np.asarray(self.voxel_um, float)
        return lo, hi

    def inside(self, shape_yx, margin_um: float = 0.0):
        """Mask (Y, X) of the container's interior for an image of ``shape_yx`` pixels, or None without a wall."""
        if self.container is None:
            return None
        return self.container.inside(shape_yx, self.origin_um[1:], self.voxel_um[1:], margin_um=margin_um)

    def binned(self, factors) -> "Geometry":
        """The geometry of block means of ``factors`` (z, y, x) voxels: larger voxels, shifted origin."""
        f = np.asarray(factors, int)
        vox = np.asarray(self.voxel_um, float)
        org = np.asarray(self.origin_um, float)
        return self.replace(voxel_um=tuple(vox * f), origin_um=tuple(org + 0.5 * (f - 1) * vox))

    def replace(self, **changes) -> "Geometry":
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)
