"""Parameters of the renderer: the image model, the optics and the detector, and the saved presets."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tapjump.config import Config
from tapjump.conventions import DIAMETER_UM, JUMP_D
from tapjump.errors import ParameterError

__all__ = ["RenderParams", "PRESETS", "psf_sigmas_from_optics", "gaussian_kernel"]

_PRESET_DIR = Path(__file__).with_name("presets")
#: Names of the saved presets (``simulation/render/presets/NAME.json``).
PRESETS = ("ideal", "realistic", "lowsnr", "section")
_DTYPES = {"uint8": np.uint8, "uint16": np.uint16, "float32": np.float32}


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
