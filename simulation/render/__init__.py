"""Synthetic confocal stacks and sections of sphere packings, with exact ground truth.

The image model follows peri's (Bierbaum et al., PRX 7, 041007, 2017)::

    M = H * (I (1 - (1 - C) P)) + B

``P`` is the exact fraction of each voxel covered by the beads (and by the
dark glass outside the container), ``I`` the illumination (Beer-Lambert
attenuation with height, bleaching from image to image, a slow lateral
modulation), ``C`` the bead level (0: black beads), ``H`` a separable
anisotropic Gaussian PSF and ``B`` a uniform background.  The detector turns
``photons * M`` into Poisson photo-electrons, adds Gaussian read noise, applies
gain and offset, rounds, and saturates.

Public entry points: :class:`RenderParams` (presets ``ideal``, ``realistic``,
``lowsnr``, ``section``), :class:`Window`, :func:`render_image`,
:func:`load_positions` and :func:`render_sequence`; ``tapjump render`` on the
command line and ``tapjump bench render`` for the speed figures.

Where the time goes (numba kernels in :mod:`tapjump.simulation.render._kernels`):
the geometry visits only each bead's bounding box, sets voxels wholly inside
a bead without any integral and integrates only the voxels its surface
crosses (see :func:`render_coverage` for the error bound); shading and the
x-y blur run on each slice while it is in cache, the z blur and the detector
on each (Z, X) plane.  Noise comes from counter-based splitmix64 streams, one
per image row, so a seed gives the same bytes whatever the thread count.
Shot noise is exact Poisson (tabulated inversion every 1/16 photon plus a
Poisson remainder; PTRS rejection above the tables), read noise a ziggurat
normal.
"""

from __future__ import annotations

import functools
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd

from tapjump.conventions import DIAMETER_UM, JUMP_D
from tapjump.config import Config
from tapjump.errors import ParameterError, SequenceError

__all__ = [
    "RenderParams",
    "Window",
    "PositionSource",
    "PRESETS",
    "render_image",
    "render_coverage",
    "load_positions",
    "render_sequence",
    "choose_around_jumps",
    "sphere_box_fraction",
    "psf_sigmas_from_optics",
    "gaussian_kernel",
]

_PRESET_DIR = Path(__file__).with_name("presets")
#: Names of the saved presets (``simulation/render/presets/NAME.json``).
PRESETS = ("ideal", "realistic", "lowsnr", "section")
_DTYPES = {"uint8": np.uint8, "uint16": np.uint16, "float32": np.float32}
#: log(k!) for k < 4096, for the Poisson sampler.
_LOGFACT = np.concatenate([[0.0], np.cumsum(np.log(np.arange(1, 4096, dtype=np.float64)))])
_GUIDE = 128


def _poisson_tables(lam_max: float):
    """Poisson CDF tables for means up to ``lam_max`` (see ``poisson_split``): (cdf, off, length, guide, scale).

    The means are tabulated every 1/scale photons, scale <= 16 chosen so the
    tables stay under ~2 MB; larger means use the PTRS sampler.
    """
    lam_max = max(float(lam_max), 1.0)
    for scale in (16, 8, 4, 2, 1):
        est = scale * lam_max * (0.5 * lam_max + 6.0 * math.sqrt(lam_max) + 13.0)
        if est <= 2 ** 18:
            break
    n = int(min(scale * lam_max + 1, 512 if scale == 1 else 1e9))
    return _poisson_tables_cached(n, scale)


@functools.lru_cache(maxsize=1)
def _ziggurat():
    from tapjump.simulation.render._kernels import ziggurat_tables

    return ziggurat_tables()


@functools.lru_cache(maxsize=8)
def _poisson_tables_cached(m_max: int, scale: int):
    from scipy.special import gammaln

    cdfs, off, length = [], np.zeros(m_max, np.int64), np.zeros(m_max, np.int64)
    guide = np.zeros(m_max * _GUIDE, np.int32)
    pos = 0
    for m in range(m_max):
        mu = m / scale
        kmax = int(math.ceil(mu + 12.0 * math.sqrt(mu))) + 12
        k = np.arange(kmax + 1, dtype=np.float64)
        logp = -mu + k * math.log(mu) - gammaln(k + 1) if m > 0 else np.where(k == 0, 0.0, -np.inf)
        c = np.cumsum(np.exp(logp))
        c[-1] = max(c[-1], 1.0)
        cdfs.append(c)
        off[m], length[m] = pos, len(c)
        guide[m * _GUIDE:(m + 1) * _GUIDE] = np.searchsorted(c, np.arange(_GUIDE) / _GUIDE, side="left")
        pos += len(c)
    return np.concatenate(cdfs), off, length, guide, float(scale)


# ============================================================================ parameters
@dataclass
class RenderParams(Config):
    """Every parameter of the renderer, in physical units (saved with the data).

    Parameters
    ----------
    name : str
        Preset name or a label of the parameter set.
    diameter_um : float
        Bead diameter D, micrometres, converting simulator units (R = 1) to um.
    voxel_um : tuple of 3 float
        (dz, dy, dx) voxel size, micrometres.  For sections only dy, dx count.
    quadrature : int
        Gauss-Legendre nodes per smooth piece of the z-integral of the exact
        disc-rectangle area (see :func:`render_coverage` for the error bound).
    overlap_tolerance_D : float
        Largest overlap of two beads accepted, in D (r_i + r_j - d).
    max_voxels : int
        Largest image accepted, voxels per tap.
    psf_sigma_xy_um, psf_sigma_z_um : float
        Gaussian PSF standard deviations, micrometres (0: no blur on that axis).
    psf_truncate : float
        PSF support, in standard deviations.
    psf_na : float or None
        When set, the PSF widths come from the optics instead
        (:func:`psf_sigmas_from_optics` with ``psf_wavelength_um``,
        ``psf_pinhole_au`` and ``psf_n_medium``).
    psf_wavelength_um, psf_pinhole_au, psf_n_medium : float
        Emission wavelength (um), pinhole (Airy units), medium index.
    bead_level : float
        Fluorescence inside beads and in the wall glass, in fluid units (C).
    background : float
        Uniform background added after the blur, fluid units (B).
    attenuation_length_um : float or None
        Beer-Lambert 1/e length of the illumination above ``floor_z_um``
        (light enters through the floor); None: no attenuation.
    floor_z_um : float
        Height where the illumination enters (the container floor), um.
    bleach_per_image : float
        Fraction of the dye bleached by each exposure (image i is dimmed by
        ``(1 - bleach) ** i``).
    lateral_amplitude : float
        Relative amplitude of the slow lateral illumination modulation
        ``1 + A cos(2 pi y / L + phi_y) cos(2 pi x / L + phi_x)``.
    lateral_period_um : float
        Period L of that modulation, micrometres.
    lateral_phase : tuple of 2 float
        Phases (phi_y, phi_x), radians.
    cue_level : float
        Lower-layer appearance cue: a bead whose centre is below the section
        (slice mid-plane) shows ``cue_level`` of the local fluid level inside
        ``cue_radius_fraction`` of its apparent radius; beads above stay dark.
    cue_radius_fraction : float
        Inner disc radius over the apparent radius.
    container_diameter_um : float or None
        Inner diameter of the cylindrical container (glass outside is dark;
        beads outside it or cut by it are neither rendered nor in the truth).
    container_axis_yx_um : tuple of 2 float or None
        (y, x) of the cylinder axis in the image frame; None: centre of the
        simulation box (or of the window when no box is known).
    section_z_um : float or None
        Render single horizontal sections at this height (um) instead of stacks.
    section_step_um : float
        Sub-slice thickness used to integrate the axial PSF of a section, um.
    noise : bool
        Draw shot noise and read noise (False: the expected value).
    photons : float
        Mean photo-electrons from one unattenuated fluid voxel.
    gain : float
        ADU per photo-electron.
    read_noise_e : float
        Gaussian read noise, electrons rms.
    offset_adu : float
        Detector offset, ADU.
    dtype : {"uint8", "uint16", "float32"}
        Output pixel type (float32 is not rounded).
    saturation_adu : float or None
        Saturation level, ADU (None: the largest value of ``dtype``).
    seed : int
        Noise seed; image of tap t uses the stream (seed, t).
    jump_threshold_D : float
        Displacement between consecutive images counted as a jump in the truth, D.
    """

    _what = "render parameters"
    _schema = "tapjump.render/1"
    _tuple_fields = ("voxel_um", "lateral_phase", "container_axis_yx_um")

    name: str = "custom"
    diameter_um: float = DIAMETER_UM
    voxel_um: tuple = (24.0, 12.0, 12.0)
    quadrature: int = 3
    overlap_tolerance_D: float = 0.02
    max_voxels: int = 1_000_000_000
    psf_sigma_xy_um: float = 0.0
    psf_sigma_z_um: float = 0.0
    psf_truncate: float = 4.0
    psf_na: float | None = None
    psf_wavelength_um: float = 0.55
    psf_pinhole_au: float = 1.0
    psf_n_medium: float = 1.52
    bead_level: float = 0.0
    background: float = 0.0
    attenuation_length_um: float | None = None
    floor_z_um: float = 0.0
    bleach_per_image: float = 0.0
    lateral_amplitude: float = 0.0
    lateral_period_um: float = 8000.0
    lateral_phase: tuple = (0.4, 1.3)
    cue_level: float = 0.0
    cue_radius_fraction: float = 0.6
    container_diameter_um: float | None = None
    container_axis_yx_um: tuple | None = None
    section_z_um: float | None = None
    section_step_um: float = 2.0
    noise: bool = False
    photons: float = 1.0
    gain: float = 1.0
    read_noise_e: float = 0.0
    offset_adu: float = 0.0
    dtype: str = "float32"
    saturation_adu: float | None = None
    seed: int = 0
    jump_threshold_D: float = JUMP_D

    # ------------------------------------------------------------------ construction
    @classmethod
    def preset(cls, name: str, **overrides) -> "RenderParams":
        """Load a saved preset (``ideal``, ``realistic``, ``lowsnr``, ``section``).

        Parameters
        ----------
        name : str
            Preset name, or the path of a JSON parameter file.
        **overrides
            Fields to change after loading.
        """
        path = _PRESET_DIR / f"{name}.json"
        if not path.is_file():
            if Path(name).is_file():
                path = Path(name)
            else:
                raise ParameterError(f"preset {name!r} is unknown: use one of {', '.join(PRESETS)} "
                                     "or the path of a saved parameter JSON file")
        return cls.load(path).replace(**overrides)

    @classmethod
    def _coerce(cls, kw: dict) -> dict:
        for key in cls._tuple_fields:
            if kw.get(key) is not None:
                kw[key] = tuple(float(v) for v in kw[key])
        return kw

    # ------------------------------------------------------------------ checks
    def validate(self) -> None:
        """Raise :class:`ParameterError` for a value that cannot work."""
        def pos(name, allow_zero=False):
            v = getattr(self, name)
            ok = v is not None and math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
            if not ok:
                raise ParameterError(f"{name} = {v!r}: must be a finite number {'>= 0' if allow_zero else '> 0'}")

        pos("diameter_um")
        if len(self.voxel_um) != 3 or not all(math.isfinite(v) and v > 0 for v in self.voxel_um):
            raise ParameterError(f"voxel_um = {self.voxel_um!r}: give three positive sizes (dz, dy, dx) in um")
        if not (isinstance(self.quadrature, int) and 2 <= self.quadrature <= 64):
            raise ParameterError(f"quadrature = {self.quadrature!r}: give an integer in [2, 64] (4 is the default)")
        for name in ("overlap_tolerance_D", "psf_sigma_xy_um", "psf_sigma_z_um", "bead_level", "background",
                     "bleach_per_image", "lateral_amplitude", "cue_level", "read_noise_e", "offset_adu"):
            pos(name, allow_zero=True)
        for name in ("psf_truncate", "lateral_period_um", "photons", "gain", "section_step_um",
                     "jump_threshold_D"):
            pos(name)
        if self.bleach_per_image >= 1:
            raise ParameterError(f"bleach_per_image = {self.bleach_per_image}: must be below 1 (e.g. 0.02)")
        if self.lateral_amplitude >= 1:
            raise ParameterError(f"lateral_amplitude = {self.lateral_amplitude}: must be below 1 (e.g. 0.1)")
        if self.cue_level > 1 or not (0 < self.cue_radius_fraction < 1):
            raise ParameterError("cue_level must be in [0, 1] and cue_radius_fraction in (0, 1); "
                                 "the section preset uses 0.4 and 0.6")
        if self.attenuation_length_um is not None:
            pos("attenuation_length_um")
        if self.psf_na is not None:
            self.psf_sigmas_um  # validates the optics
        if self.container_diameter_um is not None:
            pos("container_diameter_um")
        if self.dtype not in _DTYPES:
            raise ParameterError(f"dtype = {self.dtype!r}: use one of {sorted(_DTYPES)}")
        if self.saturation_adu is not None:
            pos("saturation_adu")
        if self.max_voxels < 1:
            raise ParameterError(f"max_voxels = {self.max_voxels}: must be >= 1")

    # ------------------------------------------------------------------ derived
    @property
    def radius_um(self) -> float:
        """Bead radius D/2, micrometres."""
        return 0.5 * self.diameter_um

    @property
    def psf_sigmas_um(self) -> tuple[float, float]:
        """(sigma_xy, sigma_z) of the PSF in micrometres (from the optics when ``psf_na`` is set)."""
        if self.psf_na is not None:
            return psf_sigmas_from_optics(self.psf_na, self.psf_wavelength_um, pinhole_au=self.psf_pinhole_au,
                                          n_medium=self.psf_n_medium)
        return self.psf_sigma_xy_um, self.psf_sigma_z_um

    @property
    def vmax(self) -> float:
        """Saturation level in ADU."""
        if self.saturation_adu is not None:
            return float(self.saturation_adu)
        if self.dtype == "float32":
            return float(np.finfo(np.float32).max)
        return float(np.iinfo(_DTYPES[self.dtype]).max)


def psf_sigmas_from_optics(na: float, wavelength_um: float, *, pinhole_au: float = 1.0,
                           n_medium: float = 1.52) -> tuple[float, float]:
    """Gaussian approximation of a confocal PSF.

    Parameters
    ----------
    na : float
        Numerical aperture of the objective.
    wavelength_um : float
        Emission wavelength, micrometres.
    pinhole_au : float
        Pinhole diameter in Airy units (<= 0.25: ideal confocal, >= 4: wide-field-like).
    n_medium : float
        Refractive index of the immersion / index-matching medium.

    Returns
    -------
    (sigma_xy_um, sigma_z_um) : tuple of float
        Lateral and axial standard deviations, micrometres.

    Notes
    -----
    Paraxial Gaussian fits of Zhang, Zerubia & Olivo-Marin (Appl. Opt. 46,
    1819, 2007): wide-field sigma_xy = 0.21 lambda / NA and
    sigma_z = 0.66 lambda n / NA^2; a small pinhole narrows both by sqrt(2).
    Between 0.25 and 4 AU the factor is interpolated in log(pinhole).
    """
    if not (0 < na < n_medium) or not (wavelength_um > 0) or not (pinhole_au > 0):
        raise ParameterError("psf_sigmas_from_optics: need 0 < na < n_medium, wavelength_um > 0 and pinhole_au > 0")
    t = min(1.0, max(0.0, (math.log(pinhole_au) - math.log(0.25)) / (math.log(4.0) - math.log(0.25))))
    f = (1.0 / math.sqrt(2.0)) * (1 - t) + 1.0 * t
    return 0.21 * wavelength_um / na * f, 0.66 * wavelength_um * n_medium / na ** 2 * f


def gaussian_kernel(sigma_vox: float, truncate: float = 4.0) -> np.ndarray:
    """Gaussian of standard deviation ``sigma_vox`` voxels sampled at the voxel centres, summing to one.

    The voxel coverage is already integrated over each voxel (the detector's
    pixel), so the optical PSF is sampled, not integrated again: the image is
    then the continuous blur of the voxel-integrated object (its discrete
    variance is sigma^2; sampling a Gaussian of sigma >= 1 voxel aliases below
    1e-8).

    Parameters
    ----------
    sigma_vox : float
        Standard deviation in voxels (0 gives the identity kernel ``[1]``).
    truncate : float
        Half-width of the support in standard deviations.

    Returns
    -------
    numpy.ndarray of float32, odd length
    """
    if sigma_vox <= 0:
        return np.ones(1, np.float32)
    r = max(1, int(math.ceil(truncate * sigma_vox)))
    x = np.arange(-r, r + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / sigma_vox) ** 2)
    return (w / w.sum()).astype(np.float32)


# ============================================================================ field of view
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


# ============================================================================ geometry helpers
def _disc_rect_area_np(a0, a1, b0, b1, r):
    """Vectorised numpy twin of :func:`tapjump.simulation.render._kernels.disc_rect_area`."""
    a0, a1, b0, b1, r = np.broadcast_arrays(*(np.asarray(v, float) for v in (a0, a1, b0, b1, r)))

    def corner(x, y):
        s = np.sign(x) * np.sign(y)
        x = np.minimum(np.abs(x), r)
        y = np.minimum(np.abs(y), r)
        r2 = r * r
        inside = x * x + y * y <= r2
        t = np.sqrt(np.maximum(r2 - y * y, 0.0))
        w = np.sqrt(np.maximum(r2 - x * x, 0.0))
        ang = np.arctan2(x * y - w * t, w * y + x * t)
        return s * np.where(inside, x * y, 0.5 * (t * y + x * w + r2 * ang))

    out = corner(a1, b1) - corner(a0, b1) - corner(a1, b0) + corner(a0, b0)
    return np.where(r > 0, out, 0.0)


def sphere_box_fraction(centres_zyx, radii, lo_zyx, hi_zyx, nodes: int = 48) -> np.ndarray:
    """Fraction of each sphere's volume inside an axis-aligned box.

    Parameters
    ----------
    centres_zyx : array (N, 3)
        Centres (z, y, x), micrometres.
    radii : array (N,)
        Radii, micrometres.
    lo_zyx, hi_zyx : sequence of 3 float
        Box corners, micrometres.
    nodes : int
        Gauss-Legendre nodes along z (the cross-section is exact in x, y).

    Returns
    -------
    numpy.ndarray (N,)
        Fraction in [0, 1]; exactly 1 for spheres wholly inside, 0 outside.
    """
    c = np.asarray(centres_zyx, float).reshape(-1, 3)
    r = np.asarray(radii, float).reshape(-1)
    lo = np.asarray(lo_zyx, float)
    hi = np.asarray(hi_zyx, float)
    inside = np.all((c - r[:, None] >= lo) & (c + r[:, None] <= hi), axis=1)
    out = np.where(inside, 1.0, 0.0)
    todo = ~inside & np.all((c + r[:, None] > lo) & (c - r[:, None] < hi), axis=1)
    if todo.any():
        cc, rr = c[todo], r[todo]
        za = np.maximum(lo[0], cc[:, 0] - rr)
        zb = np.minimum(hi[0], cc[:, 0] + rr)
        x, w = np.polynomial.legendre.leggauss(nodes)
        zq = 0.5 * (za + zb)[:, None] + 0.5 * (zb - za)[:, None] * x[None, :]
        rq = np.sqrt(np.maximum(rr[:, None] ** 2 - (zq - cc[:, :1]) ** 2, 0.0))
        area = _disc_rect_area_np((lo[2] - cc[:, 2])[:, None], (hi[2] - cc[:, 2])[:, None],
                                  (lo[1] - cc[:, 1])[:, None], (hi[1] - cc[:, 1])[:, None], rq)
        vol = 0.5 * (zb - za) * (area * w[None, :]).sum(axis=1)
        out[todo] = np.clip(vol / (4.0 / 3.0 * math.pi * rr ** 3), 0.0, 1.0)
    return out


def _check_beads(centres, radii, params: RenderParams, where: str, ids=None) -> None:
    if centres.size and not (np.isfinite(centres).all() and np.isfinite(radii).all()):
        bad = np.nonzero(~(np.isfinite(centres).all(axis=1) & np.isfinite(radii)))[0]
        raise ParameterError(f"{where}: {bad.size} bead(s) have NaN or infinite positions or radii "
                             f"(first at row {int(bad[0])}); drop or fix them before rendering")
    if radii.size and (radii <= 0).any():
        raise ParameterError(f"{where}: bead radii must be > 0 um; fix the r_um column")
    if len(centres) < 2:
        return
    from scipy.spatial import cKDTree

    tol = params.overlap_tolerance_D * params.diameter_um
    tree = cKDTree(centres)
    pairs = tree.query_pairs(2.0 * float(radii.max()) - tol, output_type="ndarray")
    if len(pairs):
        d = np.linalg.norm(centres[pairs[:, 0]] - centres[pairs[:, 1]], axis=1)
        ov = radii[pairs[:, 0]] + radii[pairs[:, 1]] - d
        worst = int(np.argmax(ov))
        if ov[worst] > tol:
            a, b = pairs[worst]
            if ids is not None:
                a, b = ids[a], ids[b]
            raise ParameterError(
                f"{where}: beads {int(a)} and {int(b)} overlap by {ov[worst] / params.diameter_um:.4f} D, more "
                f"than overlap_tolerance_D = {params.overlap_tolerance_D}; fix the packing or raise the tolerance")


def _slab_lists(centres, radii, nz, oz, dz):
    """CSR list of the beads touching each slice."""
    k_lo = np.ceil((centres[:, 0] - radii - oz) / dz - 0.5).astype(np.int64)
    k_hi = np.floor((centres[:, 0] + radii - oz) / dz + 0.5).astype(np.int64)
    k_lo = np.clip(k_lo, 0, nz)
    k_hi = np.clip(k_hi, -1, nz - 1)
    cnt = np.maximum(k_hi - k_lo + 1, 0)
    beads = np.repeat(np.arange(len(radii), dtype=np.int64), cnt)
    ks = np.repeat(k_lo, cnt) + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt))
    order = np.argsort(ks, kind="stable")
    start = np.searchsorted(ks[order], np.arange(nz + 1)).astype(np.int64)
    return start, beads[order]


def _gl(n):
    x, w = np.polynomial.legendre.leggauss(n)
    return x.astype(np.float64), w.astype(np.float64)


def render_coverage(centres_zyx, radii_um, shape, origin_um, voxel_um, *, quadrature: int = 4,
                    cue_level: float = 0.0, cue_radius_fraction: float = 0.6) -> np.ndarray:
    """Exact fraction of each voxel covered by spheres (the platonic field P).

    Parameters
    ----------
    centres_zyx : array (N, 3)
        Sphere centres (z, y, x), micrometres, image frame.
    radii_um : array (N,)
        Radii, micrometres.
    shape : tuple of 3 int
        (Z, Y, X).
    origin_um, voxel_um : tuple of 3 float
        Centre of voxel (0, 0, 0) and voxel size (dz, dy, dx), micrometres.
    quadrature : int
        Gauss-Legendre nodes along z per slab.
    cue_level, cue_radius_fraction : float
        Lower-layer cue (see :class:`RenderParams`); 0 switches it off.

    Returns
    -------
    numpy.ndarray float32 (Z, Y, X)
        Coverage in [0, 1].

    Notes
    -----
    Error bound.  The area of a disc inside a rectangle is closed-form, so
    each horizontal cross-section is exact to rounding.  Along z, the area of
    a pixel's cross-section A(z) is smooth except where the circle touches an
    edge of the pixel or passes one of its corners; the slab (clipped to the
    sphere) is split at those heights and each piece is integrated with a
    ``quadrature``-node Gauss-Legendre rule, along z on the flanks of a
    sphere and along x or y near its poles (the axis most parallel to the
    surface, which needs the fewest pieces).  Largest per-voxel error in the
    covered fraction, against 10 nodes, 25 spheres at random sub-voxel
    offsets (R = 300 um, pixel 12 um x 12 um):

    ======  ===========  ===========  ===========  ===========
    q       dz = 1 um    dz = 12 um   dz = 24 um   dz = 48 um
    ======  ===========  ===========  ===========  ===========
    2       7.1e-4       6.3e-5       4.4e-4       2.0e-3
    3       1.0e-4       5.6e-6       3.0e-5       4.4e-5
    4       2.9e-5       1.1e-6       5.4e-6       1.1e-5
    ======  ===========  ===========  ===========  ===========

    Summed over a slice or a whole sphere the errors cancel: the dark volume
    matches the analytic slab volume to ~1e-7 relative (float32 storage
    limits the image itself to ~1e-7; tests/render asserts 1e-3 and 1e-5).  Presets: ideal 4,
    section 3, realistic and lowsnr 2 (4.4e-4 of a voxel is under 0.1 ADU
    there, far below the shot noise of ~20 ADU).
    """
    from tapjump.simulation.render import _kernels as K

    centres = np.ascontiguousarray(np.asarray(centres_zyx, np.float64).reshape(-1, 3))
    radii = np.ascontiguousarray(np.asarray(radii_um, np.float64).reshape(-1))
    P = np.zeros(tuple(int(s) for s in shape), np.float32)
    start, beads = _slab_lists(centres, radii, P.shape[0], float(origin_um[0]), float(voxel_um[0]))
    x, w = _gl(quadrature)
    K.bead_coverage(P, centres, radii, start, beads, np.asarray(origin_um, np.float64),
                    np.asarray(voxel_um, np.float64), x, w, float(cue_level), float(cue_radius_fraction))
    return P


def _stream_key(seed: int, tap: int) -> np.uint64:
    """splitmix64 key of the noise stream of one image."""
    def mix(z):
        z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9 & 0xFFFFFFFFFFFFFFFF
        z = (z ^ (z >> 27)) * 0x94D049BB133111EB & 0xFFFFFFFFFFFFFFFF
        return z ^ (z >> 31)

    return np.uint64(mix((mix(int(seed) & 0xFFFFFFFFFFFFFFFF) + 0x9E3779B97F4A7C15 * (int(tap) + 1))
                         & 0xFFFFFFFFFFFFFFFF))


# ============================================================================ one image
def render_image(centres_zyx, radii_um, params: RenderParams, window: Window, *, image_index: int = 0,
                 tap: int = 0, container_axis_yx_um=None, check: bool = True,
                 timings: dict | None = None, _fused: bool = True) -> np.ndarray:
    """Render one stack (Z, Y, X) or, with ``params.section_z_um``, one section (Y, X).

    Parameters
    ----------
    centres_zyx : array (N, 3)
        Bead centres (z, y, x), micrometres, image frame.  Beads must already be
        filtered for the container (see :func:`render_sequence`).
    radii_um : array (N,)
        Bead radii, micrometres.
    params : RenderParams
        Image model and detector.
    window : Window
        Imaged volume; with the voxel size it fixes shape and origin.
    image_index : int
        Number of exposures before this one (bleaching).
    tap : int
        Tap number (selects the noise stream).
    container_axis_yx_um : tuple of 2 float, optional
        Container axis when ``params.container_diameter_um`` is set and
        ``params.container_axis_yx_um`` is None; default the window centre.
    check : bool
        Refuse NaN positions and overlapping beads (done once per tap by
        :func:`render_sequence`).
    timings : dict, optional
        Filled with the seconds spent in each stage (prepare; geometry with
        shading and the x-y blur; z blur with the detector).

    Returns
    -------
    numpy.ndarray of ``params.dtype``
        (Z, Y, X) for stacks, (Y, X) for sections; values in ADU.
    """
    import time

    from tapjump.simulation.render import _kernels as K

    clock = time.perf_counter
    t0 = clock()
    centres = np.ascontiguousarray(np.asarray(centres_zyx, np.float64).reshape(-1, 3))
    radii = np.ascontiguousarray(np.asarray(radii_um, np.float64).reshape(-1))
    if len(radii) != len(centres):
        raise ParameterError(f"{len(centres)} centres but {len(radii)} radii; give one radius per bead")
    if check:
        _check_beads(centres, radii, params, f"tap {tap}")
    shape_out, origin_out, spacing = _image_grid(params, window)
    sxy, sz = params.psf_sigmas_um
    kx = gaussian_kernel(sxy / spacing[2], params.psf_truncate)
    ky = gaussian_kernel(sxy / spacing[1], params.psf_truncate)
    kz = gaussian_kernel(sz / spacing[0], params.psf_truncate) if shape_out[0] > 1 else np.ones(1, np.float32)
    # render a margin of the PSF's support around the field of view and crop it after the blur, so that border
    # voxels see the beads just outside the field, as a microscope does (sections: the sub-stack is that margin)
    mz = 0 if params.section_z_um is not None else len(kz) // 2
    my, mx = len(ky) // 2, len(kx) // 2
    shape = (shape_out[0] + 2 * mz, shape_out[1] + 2 * my, shape_out[2] + 2 * mx)
    origin = (origin_out[0] - mz * spacing[0], origin_out[1] - my * spacing[1], origin_out[2] - mx * spacing[2])
    nz, ny, nx = shape
    # keep the beads that touch the rendered grid
    lo = np.array(origin) - 0.5 * np.array(spacing)
    hi = lo + np.array(shape) * np.array(spacing)
    keep = np.all((centres + radii[:, None] > lo) & (centres - radii[:, None] < hi), axis=1)
    centres, radii = centres[keep], radii[keep]
    G = np.zeros((ny, nx), np.float32)
    if params.container_diameter_um is not None:
        axis = params.container_axis_yx_um or container_axis_yx_um or window_centre_yx(window)
        K.wall_coverage(G, np.array(origin[1:], np.float64), np.array(spacing[1:], np.float64),
                        np.array(axis, np.float64), 0.5 * params.container_diameter_um)
    zc = origin[0] + spacing[0] * np.arange(nz)
    illum_z = np.full(nz, (1.0 - params.bleach_per_image) ** image_index)
    if params.attenuation_length_um is not None:
        illum_z *= np.exp(-(zc - params.floor_z_um) / params.attenuation_length_um)
    illum_z = illum_z.astype(np.float32)
    per = 2 * math.pi / params.lateral_period_um
    lat_y = np.cos(per * (origin[1] + spacing[1] * np.arange(ny)) + params.lateral_phase[0]).astype(np.float32)
    lat_x = np.cos(per * (origin[2] + spacing[2] * np.arange(nx)) + params.lateral_phase[1]).astype(np.float32)
    amp, level = np.float32(params.lateral_amplitude), np.float32(params.bead_level)
    k_lo = nz // 2 if params.section_z_um is not None else mz
    out = np.empty((1 if params.section_z_um is not None else shape_out[0], shape_out[1], shape_out[2]),
                   _DTYPES[params.dtype])
    # brightest possible signal (blur kernels are normalised): sizes the Poisson tables
    m_max = float(illum_z.max()) * (1.0 + params.lateral_amplitude) * max(1.0, params.bead_level)
    tables = _poisson_tables(params.photons * (m_max + params.background) if params.noise else 1.0)
    det = (_stream_key(params.seed, tap), float(params.photons), float(params.background), float(params.gain),
           float(params.read_noise_e), float(params.offset_adu), params.vmax, bool(params.noise),
           params.dtype != "float32", _LOGFACT, *tables, _GUIDE, *_ziggurat())
    start, beads = _slab_lists(centres, radii, nz, float(origin[0]), float(spacing[0]))
    gx, gw = _gl(params.quadrature)
    P = np.zeros(shape, np.float32)
    t1 = clock()
    if _fused:
        K.coverage_shade_blur_xy(P, G, centres, radii, start, beads, np.asarray(origin, np.float64),
                                 np.asarray(spacing, np.float64), gx, gw, float(params.cue_level),
                                 float(params.cue_radius_fraction), illum_z, lat_y, lat_x, amp, level, kx, ky)
        t2 = clock()
        K.blur_z_detect(P, out, k_lo, my, mx, kz, *det)
    else:  # the same model stage by stage (kept as the reference of the fused kernels)
        K.bead_coverage(P, centres, radii, start, beads, np.asarray(origin, np.float64),
                        np.asarray(spacing, np.float64), gx, gw, float(params.cue_level),
                        float(params.cue_radius_fraction))
        K.shade_and_blur_x(P, G, illum_z, lat_y, lat_x, amp, level, kx)
        if len(ky) > 1:
            K.blur_y(P, ky)
        t2 = clock()
        if len(kz) > 1:
            K.blur_z(P, kz)
        K.detect(np.ascontiguousarray(P[k_lo:k_lo + out.shape[0], my:my + out.shape[1], mx:mx + out.shape[2]]),
                 out, *det)
    if timings is not None:
        timings.update(prepare=t1 - t0, geometry_psf_xy=t2 - t1, psf_z_detector=clock() - t2)
    return out[0] if params.section_z_um is not None else out


def window_centre_yx(window: Window) -> tuple[float, float]:
    """(y, x) centre of a window, micrometres."""
    return (0.5 * (window.y_um[0] + window.y_um[1]), 0.5 * (window.x_um[0] + window.x_um[1]))


def _image_grid(params: RenderParams, window: Window):
    """Shape, origin and spacing of the rendered grid (sections: a thin sub-stack)."""
    dz, dy, dx = params.voxel_um
    if params.section_z_um is None:
        shape, origin = window.grid((dz, dy, dx))
        spacing = (dz, dy, dx)
    else:
        (_, ny, nx), (_, oy, ox) = Window(window.x_um, window.y_um, (0.0, 1.0)).grid((1.0, dy, dx))
        step = params.section_step_um
        sz = params.psf_sigmas_um[1]
        half = int(math.ceil(params.psf_truncate * sz / step)) if sz > 0 else 0
        shape = (2 * half + 1, ny, nx)
        origin = (params.section_z_um - half * step, oy, ox)
        spacing = (step, dy, dx)
    n = int(np.prod(shape, dtype=np.int64))
    if n > params.max_voxels:
        raise ParameterError(f"the image would have {shape} = {n:,} voxels per tap, more than max_voxels = "
                             f"{params.max_voxels:,}; shrink the window, use larger voxels or raise max_voxels")
    return shape, origin, spacing


# ============================================================================ positions
@dataclass
class PositionSource:
    """Bead positions per tap, in micrometres, from a simulation run or a table.

    Attributes
    ----------
    taps : numpy.ndarray of int
        Taps with stored positions.
    box_xy_um : tuple of 2 float or None
        Periodic box side (Lx, Ly), micrometres, or None for a non-periodic table.
    jumps : pandas.DataFrame or None
        Recorded jumps (``tap, particle, x_um, y_um, z_um, d_D``, position
        after the jump), micrometres.
    meta : dict
        ``run.json`` of a simulation run (empty for tables).
    """

    taps: np.ndarray
    box_xy_um: tuple | None
    jumps: pd.DataFrame | None
    meta: dict
    _frame: object = field(repr=False, default=None)

    def frame(self, tap: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(particle ids, unwrapped centres (x, y, z) um (N, 3), radii um) at ``tap``."""
        return self._frame(int(tap))


def _find_key(d, names):
    if isinstance(d, dict):
        for n in names:
            if n in d and isinstance(d[n], (int, float)):
                return d[n]
        for v in d.values():
            r = _find_key(v, names)
            if r is not None:
                return r
    return None


def load_positions(source, *, diameter_um: float = DIAMETER_UM) -> PositionSource:
    """Open bead positions: a simulation run directory, a parquet/CSV table or a DataFrame.

    Parameters
    ----------
    source : path-like or pandas.DataFrame
        A run directory (``run.json``, ``positions.zarr`` with ``positions``
        (F, N, 3) in R, ``images`` (F, N, 2) and ``taps`` (F,), optional
        ``jumps.parquet``; a ``radii`` list in ``run.json`` gives
        polydisperse radii in R), or a table with columns
        ``tap, particle, x_um, y_um, z_um[, r_um]`` (``r_um`` per bead gives
        polydispersity).
    diameter_um : float
        Bead diameter converting R units to micrometres (R = D/2) and the
        radius of table rows without ``r_um``.

    Returns
    -------
    PositionSource
    """
    if isinstance(source, pd.DataFrame):
        return _table_source(source, diameter_um, None)
    path = Path(source)
    if path.is_dir() and (path / "positions.zarr").exists():
        return _run_source(path, diameter_um)
    if path.is_file() and path.suffix in (".parquet", ".csv"):
        try:
            df = pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path)
        except Exception as exc:  # noqa: BLE001 - any reader failure is a bad input file
            raise SequenceError(path, f"cannot read the positions table ({exc})",
                                "give a parquet or CSV file with tap, particle, x_um, y_um, z_um columns") from None
        return _table_source(df, diameter_um, path)
    raise SequenceError(path, "not a simulation run directory (no positions.zarr) nor a positions table",
                        "give a run directory from `tapjump simulate` or a .parquet/.csv positions table")


def _table_source(df: pd.DataFrame, diameter_um, path) -> PositionSource:
    need = ["tap", "particle", "x_um", "y_um", "z_um"]
    missing = [c for c in need if c not in df.columns]
    if missing:
        raise SequenceError(path, f"the positions table lacks columns {missing}",
                            "give columns tap, particle, x_um, y_um, z_um (and optionally r_um)")
    df = df.sort_values(["tap", "particle"])
    groups = {int(t): g for t, g in df.groupby("tap", sort=True)}

    def frame(tap):
        if tap not in groups:
            raise ParameterError(f"tap {tap} is not in the positions table; available taps "
                                 f"{min(groups)}..{max(groups)}")
        g = groups[tap]
        r = g["r_um"].to_numpy(float) if "r_um" in g.columns else np.full(len(g), 0.5 * diameter_um)
        return g["particle"].to_numpy(np.int64), g[["x_um", "y_um", "z_um"]].to_numpy(float), r

    return PositionSource(np.array(sorted(groups), np.int64), None, None, {}, frame)


def _run_source(path: Path, diameter_um) -> PositionSource:
    import zarr

    try:
        meta = json.loads((path / "run.json").read_text())
    except (OSError, ValueError) as exc:
        raise SequenceError(path / "run.json", f"cannot read the run parameters ({exc})",
                            "give a complete run directory written by `tapjump simulate`") from None
    L = _find_key(meta, ("L", "box", "box_R"))
    if L is None:
        raise SequenceError(path / "run.json", "the box side (L or box, in R) is missing",
                            "give a run directory written by `tapjump simulate`")
    radius_R = _find_key(meta, ("radius", "radius_R")) or 1.0
    um_per_R = 0.5 * diameter_um / float(radius_R)
    try:
        grp = zarr.open_group(str(path / "positions.zarr"), mode="r")
        pos, img, taps = grp["positions"], grp["images"], np.asarray(grp["taps"][:], np.int64)
    except Exception as exc:  # noqa: BLE001
        raise SequenceError(path / "positions.zarr", f"cannot open the positions store ({exc})",
                            "the store needs arrays positions (F, N, 3), images (F, N, 2) and taps (F,)") from None
    index = {int(t): f for f, t in enumerate(taps)}
    Lum = float(L) * um_per_R
    radii_R = None  # polydisperse runs may list one radius per sphere (units of R)
    if isinstance(meta.get("radii"), list) and len(meta["radii"]) == pos.shape[1]:
        radii_R = np.asarray(meta["radii"], float)

    def frame(tap):
        if tap not in index:
            raise ParameterError(f"tap {tap} is not stored in {path / 'positions.zarr'} (stored taps "
                                 f"{taps[0]}..{taps[-1]}, {len(taps)} frames); choose stored taps")
        f = index[tap]
        p = np.asarray(pos[f], float).copy()
        p[:, :2] += float(L) * np.asarray(img[f], float)
        p *= um_per_R
        n = len(p)
        r = radii_R * um_per_R if radii_R is not None else np.full(n, float(radius_R) * um_per_R)
        return np.arange(n, dtype=np.int64), p, r

    jumps = None
    jp = path / "jumps.parquet"
    if jp.exists():
        j = pd.read_parquet(jp)
        jumps = pd.DataFrame({
            "tap": j["tap"].to_numpy(np.int64),
            "particle": j["sphere"].to_numpy(np.int64),
            "x_um": j["x_after"].to_numpy(float) * um_per_R,
            "y_um": j["y_after"].to_numpy(float) * um_per_R,
            "z_um": j["z_after"].to_numpy(float) * um_per_R,
            "d_D": j["d_D"].to_numpy(float),
        })
    return PositionSource(taps, (Lum, Lum), jumps, meta, frame)


# ============================================================================ sequences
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


def _truth_rows(tap, ids, copy, c, r, params: RenderParams, window: Window, disp: pd.Series | None):
    """Truth of one image; ``disp`` maps particle -> displacement since the previous image, in D."""
    D = params.diameter_um
    if params.section_z_um is None:
        (nz, ny, nx), origin = window.grid(params.voxel_um)
        lo = tuple(o - 0.5 * d for o, d in zip(origin, params.voxel_um))
        hi = tuple(a + n * d for a, n, d in zip(lo, (nz, ny, nx), params.voxel_um))
        vis = sphere_box_fraction(c, r, lo, hi)
    else:
        h = params.section_z_um - c[:, 0]
        rap = np.sqrt(np.maximum(r ** 2 - h ** 2, 0.0))
        (_, ny, nx), (_, oy, ox) = Window(window.x_um, window.y_um, (0.0, 1.0)).grid((1.0,) + tuple(params.voxel_um[1:]))
        y0, x0 = oy - 0.5 * params.voxel_um[1], ox - 0.5 * params.voxel_um[2]
        y1, x1 = y0 + ny * params.voxel_um[1], x0 + nx * params.voxel_um[2]
        area = _disc_rect_area_np(x0 - c[:, 2], x1 - c[:, 2], y0 - c[:, 1], y1 - c[:, 1], rap)
        vis = np.where(rap > 0, area / np.maximum(np.pi * rap ** 2, 1e-300), 0.0)
    keep = vis > 0
    ids, copy, c, r, vis = ids[keep], copy[keep], c[keep], r[keep], vis[keep]
    d = np.full(len(ids), np.nan) if disp is None else disp.reindex(ids).to_numpy(float)
    df = pd.DataFrame({
        "tap": np.full(len(ids), int(tap), np.int64), "particle": ids.astype(np.int64),
        "x_um": c[:, 2], "y_um": c[:, 1], "z_um": c[:, 0], "r_um": r, "visible": vis, "d_D": d,
        "jumped": np.nan_to_num(d, nan=0.0) >= params.jump_threshold_D, "copy": copy,
    })
    if params.section_z_um is not None:
        df["r_apparent_um"] = np.sqrt(np.maximum(r ** 2 - (params.section_z_um - c[:, 0]) ** 2, 0.0))
        df["above"] = c[:, 0] > params.section_z_um
    return df


def parse_taps(spec: str, available) -> list[int]:
    """Taps from ``"a:b"`` (half-open), ``"a:b:s"`` or ``"3,5,9"`` among the ``available`` ones."""
    avail = [int(t) for t in available]
    try:
        if ":" in spec:
            parts = [p.strip() for p in spec.split(":")]
            a = int(parts[0]) if parts[0] else avail[0]
            b = int(parts[1]) if len(parts) > 1 and parts[1] else avail[-1] + 1
            s = int(parts[2]) if len(parts) > 2 and parts[2] else 1
            want = list(range(a, b, s))
        else:
            want = [int(p) for p in spec.split(",") if p.strip()]
    except ValueError:
        raise ParameterError(f"--taps {spec!r}: write a range a:b (half-open), a:b:step or a list 3,5,9") from None
    aset = set(avail)
    missing = [t for t in want if t not in aset]
    if missing:
        raise ParameterError(f"--taps {spec!r}: taps {missing[:5]} are not stored (stored {avail[0]}..{avail[-1]})")
    if not want:
        raise ParameterError(f"--taps {spec!r} selects no taps")
    return want


def render_sequence(source, out, *, params: RenderParams, window: Window | None = None, taps=None,
                    around_jumps: int | None = None, min_taps: int | None = None, format: str = "tiff-folder",
                    compression: str | None = None, overwrite: bool = True, progress=None) -> Path:
    """Render a tap sequence and its ground truth into one directory, atomically.

    Parameters
    ----------
    source : path-like, pandas.DataFrame or PositionSource
        Simulation run directory or positions table (see :func:`load_positions`).
    out : path-like
        Output sequence directory (per-tap TIFFs, ``sequence.json``,
        ``truth.parquet``, ``render.json`` with every parameter).
    params : RenderParams
        Image model.
    window : Window, optional
        Imaged volume; default :func:`default_window`.
    taps : sequence of int or str, optional
        Taps to image (``"0:50"`` style strings accepted); default all stored.
    around_jumps : int, optional
        Place the container and choose the taps so that at least this many
        recorded jumps fall in the scored volume (searching within ``taps``
        when both are given).
    min_taps : int, optional
        With ``around_jumps``: image at least this many taps around the
        chosen jumps (see :func:`choose_around_jumps`).
    format, compression, overwrite
        Passed to :func:`tapjump.acquisition.writers.write_sequence` (``compression``
        defaults to None: uncompressed TIFFs, memory-mappable and fast).
    progress : callable, optional
        Called with (i, n) after each image.

    Returns
    -------
    pathlib.Path
        ``out``.

    Notes
    -----
    ``truth.parquet`` has one row per rendered bead image and tap: ``tap,
    particle, x_um, y_um, z_um, r_um`` (image frame), ``visible`` (fraction of
    the bead's volume inside the imaged box; for sections, of its apparent
    disc inside the field), ``d_D`` (displacement since the previous image of
    the sequence, from unwrapped positions; NaN on the first image),
    ``jumped`` (``d_D >= params.jump_threshold_D``), ``copy`` (0, or the
    index of the periodic image when the field of view shows a bead twice
    across the box's periodic edge), and for sections ``r_apparent_um`` and
    ``above`` (centre above the plane).  Beads outside the container or cut by
    its wall are neither rendered nor listed.
    """
    from tapjump.files import atomic_path
    from tapjump.acquisition.writers import write_sequence

    source_label = os.fspath(source) if isinstance(source, (str, os.PathLike)) else type(source).__name__
    if not isinstance(source, PositionSource):
        source = load_positions(source, diameter_um=params.diameter_um)
    if isinstance(taps, str):
        taps = parse_taps(taps, source.taps)
    jumps_info = None
    if around_jumps is not None:
        axis, taps, window, njumps = choose_around_jumps(source, int(around_jumps), params, window,
                                                         allowed_taps=taps, min_taps=min_taps)
        jumps_info = {"asked": int(around_jumps), "in_scored_volume": njumps}
        if params.container_diameter_um is not None and params.container_axis_yx_um is None:
            params = params.replace(container_axis_yx_um=axis)
    if taps is None:
        taps = [int(t) for t in source.taps]
    taps = [int(t) for t in taps]
    if window is None:
        window = default_window(source, taps, params)
    axis = None
    if params.container_diameter_um is not None:
        axis = _axis(source, params, window)
        params = params.replace(container_axis_yx_um=tuple(float(a) for a in axis))
    else:
        axis = window_centre_yx(window)
    shape, origin, spacing = _image_grid(params, window)  # fails early on empty / absurd images
    if params.section_z_um is not None:
        voxel = (math.nan, spacing[1], spacing[2])
        origin_out = (params.section_z_um, origin[1], origin[2])
    else:
        voxel, origin_out = spacing, origin
    # place and check every tap before rendering anything
    placed = []
    for t in taps:
        ids, copy, c, r = _placed(source, t, params, window, axis)
        _check_beads(c, r, params, f"tap {t}", ids=ids)
        placed.append((ids, copy, c, r))
    truth = []
    prev = None
    for t, (ids, copy, c, r) in zip(taps, placed):
        # displacements from the unwrapped positions: the same for every periodic copy
        pid, xyz, _ = source.frame(t)
        now = pd.DataFrame(xyz, index=pid)
        disp = None
        if prev is not None:
            diff = now - prev.reindex(now.index)
            disp = pd.Series(np.sqrt((diff.to_numpy() ** 2).sum(axis=1)) / params.diameter_um, index=now.index)
        truth.append(_truth_rows(t, ids, copy, c, r, params, window, disp))
        prev = now
    truth = pd.concat(truth, ignore_index=True)

    def images() -> Iterator[np.ndarray]:
        for n, (t, (ids, copy, c, r)) in enumerate(zip(taps, placed)):
            yield render_image(c, r, params, window, image_index=n, tap=t, check=False)
            if progress is not None:
                progress(n + 1, len(taps))

    container = None
    if params.container_diameter_um is not None:
        container = {"kind": "cylinder", "diameter_um": params.container_diameter_um,
                     "axis_yx_um": [float(axis[0]), float(axis[1])]}
    provenance = {"renderer": "tapjump.simulation.render", "params": params.to_dict(), "window": window.to_dict(),
                  "source": source_label, "run": {k: source.meta[k] for k in ("N", "L", "seed", "version")
                                                   if k in source.meta},
                  "periodic_box_xy_um": list(source.box_xy_um) if source.box_xy_um else None}
    if jumps_info:
        provenance["around_jumps"] = jumps_info
    out = Path(out)
    with atomic_path(out, overwrite=overwrite) as tmp:
        write_sequence(tmp, images(), taps=taps, voxel_um=voxel, origin_um=origin_out,
                       diameter_um=params.diameter_um, container=container, provenance=provenance,
                       format=format, overwrite=True, compression=compression, z_floor_um=params.floor_z_um)
        truth.to_parquet(tmp / "truth.parquet", index=False)
        params.save(tmp / "render.json")
    return out
