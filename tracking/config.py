"""Tracker configuration: one dataclass, saved beside every output as JSON."""

from __future__ import annotations

import math
from dataclasses import dataclass

from tapjump.config import Config
from tapjump.conventions import AMBIGUOUS_D, LAYER_D
from tapjump.errors import ParameterError



def auto_fit_bin(radius_um: float, voxel_um, block_R: float = 1.0 / 6.0, psf_sigma_um=None,
                 block_psf: float = 2.0) -> tuple[int, int, int]:
    """Block sizes (z, y, x) in voxels for :func:`fit_grid`: at most ``block_R`` bead radii and, with the PSF
    known, at most ``block_psf`` PSF widths per axis.

    The model takes a block's integration as a Gaussian blur of the same variance (``d^2 / 12``); that holds
    while a block is no wider than about two PSF widths.  On the ``realistic`` bench scene (sigma 24 / 12 µm
    in z / xy on 24 x 12 x 12 µm voxels, 2 taps, PSF given, settling sweeps) blocks of 2 x 4 x 4 voxels
    (48 µm laterally: four lateral PSF widths) gave error/sigma up to 1.41 in x, 2 x 2 x 2 voxels 0.85-1.18
    at a centre RMSE of 0.00012 D (single voxels: 0.00011 D).

    R/6 alone gives (2, 4, 4) for 600 µm beads on 24 x 12 x 12 µm voxels and (1, 2, 2) on 48 x 24 x 24 µm;
    with that PSF (sigma_z, sigma_xy) = (24, 12) µm the first becomes (2, 2, 2); (1, 1, 1) where the voxels
    are already that coarse.

    Parameters
    ----------
    radius_um : float
        Bead radius R, µm.
    voxel_um : (float, float, float)
        Voxel size (dz, dy, dx), µm.
    block_R : float
        Largest block side in bead radii.
    psf_sigma_um : (float, float) or None
        PSF widths (sigma_z, sigma_xy), µm; None: the radius bound only.
    block_psf : float
        Largest block side in PSF widths of its axis.
    """
    side = [block_R * float(radius_um)] * 3
    if psf_sigma_um is not None and all(float(v) > 0 for v in psf_sigma_um):
        sz, sxy = (float(v) for v in psf_sigma_um)
        side = [min(a, block_psf * b) for a, b in zip(side, (sz, sxy, sxy))]
    return tuple(int(max(1, math.floor(a / float(v) + 1e-9))) for a, v in zip(side, voxel_um))


#: the named block rules of ``TrackConfig.fit_bin``: at most R/6 and two PSF widths per axis, or R/6 alone
FIT_BIN_RULES = ("auto", "coarse")


def resolve_fit_bin(fit_bin, radius_um: float, voxel_um, psf_sigma_um=None) -> tuple[int, int, int]:
    """The blocks a :class:`TrackConfig`'s ``fit_bin`` means for this grid: ``"auto"`` through
    :func:`auto_fit_bin` with the PSF where it is known, ``"coarse"`` with the radius bound alone
    (the ``--fast`` preset), else the three ints given."""
    if fit_bin == "auto":
        return auto_fit_bin(radius_um, voxel_um, psf_sigma_um=psf_sigma_um)
    if fit_bin == "coarse":
        return auto_fit_bin(radius_um, voxel_um)
    return tuple(int(b) for b in fit_bin)


class AccuracyWarning(UserWarning):
    """The tracker ran, but the scene limits its accuracy (coarse voxels, wide PSF, noise, saturation)."""

__all__ = ["TrackConfig", "FAST", "preset_changes", "auto_fit_bin", "resolve_fit_bin"]

#: The ``fast`` preset (``tapjump track --fast``, the bench's ``fast`` setting): fits on block means of R/6 per axis
#: whatever the PSF (``"coarse"``: 2 x 4 x 4 voxels for 600 um beads on 24 x 12 x 12 um), two sweeps on a cold tap,
#: one on a warm tap, no settling sweeps.  On the 22-tap ``realistic`` validation (PSF given, 2-core machine, one
#: run): centre RMSE 0.00019/0.00020/0.00027 D and error/sigma up to 2.69 in 20.4 s of tracking, against
#: 0.00011/0.00011/0.00014 D, error/sigma 1.00-1.10, in 40.0 s with the defaults (blocks of at most two PSF
#: widths, ``"auto"``) and 0.00010/0.00010/0.00013 D in 173.0 s on single voxels (docs/tracking.md, "The
#: --fast preset").
FAST = {"fit_bin": "coarse", "n_sweeps": 2, "warm_sweeps": 1, "settle_sigma": 0.0}


def preset_changes(*, fast: bool = False, fit_bin=None) -> dict:
    """TrackConfig fields for the ``--fast`` / ``--fit-bin`` options.

    ``fast`` takes :data:`FAST`; ``fit_bin`` (three ints or ``"auto"``) overrides its blocks.
    ``"auto"`` stays ``"auto"``: the tracker resolves it on the first tap (:func:`auto_fit_bin`, with
    the PSF given or estimated there) and records the blocks in ``run.json`` (``scene.fit_bin``).
    Neither option gives ``{}`` (the defaults).
    """
    changes = dict(FAST) if fast else {}
    if fit_bin is not None:
        changes["fit_bin"] = fit_bin
    if changes.get("fit_bin", "auto") not in FIT_BIN_RULES:
        changes["fit_bin"] = tuple(int(b) for b in changes["fit_bin"])
    return changes


@dataclass(frozen=True)
class TrackConfig(Config):
    """Parameters of :func:`tapjump.tracking.track` (lengths in micrometres unless the name says D).

    Attributes
    ----------
    diameter_um : float or None
        Bead diameter D; None takes it from the sequence metadata (600 µm if absent).
    psf_sigma_um : (float, float) or None
        (sigma_z, sigma_xy) of the Gaussian PSF; None estimates them on the first tap.
    n_sweeps : int
        Jacobi sweeps of the 3D refinement on a cold (first) tap.
    n_iter : int
        Gauss-Newton iterations per bead per sweep.
    warm_start : bool
        Start each tap from the previous tap's positions and re-detect only
        where the image disagrees with the prediction.
    warm_sweeps : int
        Refinement sweeps on a warm tap (2: with one sweep every bead is fitted
        against its neighbours' previous-tap positions, and the warm taps' errors
        are 1.5-5x the cold tap's, growing with the cage motion; a second sweep
        brings them back to the cold level for ~40 % more warm time).
    still_sigma : float
        With ``warm_sweeps`` >= 2, a bead whose centre and radius moved by at most
        ``still_sigma`` standard errors in a warm tap's first sweep agrees with its previous
        fit within the noise: it keeps that sweep's fit, and only the beads that moved and
        their neighbours get the other sweeps.  A bead that did not move steps by about
        sqrt(2) standard errors (two noisy estimates of one centre), so 5 sweeps about 1 in
        600 of them again, while the cage motion of 0.002 D moves a bead by 20 or more
        standard errors on the ``realistic`` scene.  0: every bead gets every sweep.
    lost_chi : float
        A warm fit whose residual RMS exceeds ``lost_chi`` times its reference (its
        previous residual, at least the tap's median) is refitted with its
        neighbours; still above it, it is treated as lost (jumped or left): dropped
        and its region re-detected.  On block means of n voxels (``fit_bin``) the
        lost test allows n times the excess (``rms^2 > ref^2 (1 + n (lost_chi^2 - 1))``):
        their noise variance is n times smaller while a smooth model error stays.
    min_visible : float
        Smallest fraction of a bead (by the distance-transform peak, in R) that
        is seeded: 0.12 seeds beads whose centre lies up to ~0.88 R outside a face
        of the volume.  Such a cap darkens the top or bottom slices of the beads
        below or above it, and left out of the model it pulls them off: with 0.35,
        on the ``realistic`` scene of ``tapjump bench track`` (100 x 256 x 256
        voxels, 2 taps, PSF given; a layer of caps 0.67 R above the top face) the
        layer under the caps came out 1.9 µm low at 19 standard errors in z, the
        scene's centre RMSE
        0.00040/0.00034/0.00148 D (x/y/z) against 0.00011/0.00011/0.00013 D with 0.12,
        with error/sigma 0.84-1.16 in every sigma quartile (the caps' own, larger
        sigmas included).
    search_range_D : float
        Linking search range in bead diameters.  Hard spheres touch at 1 D, so
        below 1 D no neighbour of a bead can be a candidate for it, and jumps up
        to the range keep their identity (at 0.6 D the 0.6-0.86 D jumps of a
        realistic scene come out as a lost and a new bead).
    jump_search_D : float
        Trajectories broken by a jump longer than ``search_range_D`` (one ends
        inside the volume, another starts inside it on the next tap, both away
        from the faces and from the container wall) are joined up to this
        distance, in D, closest pairs first
        (:func:`tapjump.tracking.link.stitch_jumps`; the simulator's jumps reach ~2 D,
        2 % of them beyond 0.95 D).  At or below ``search_range_D``: off.
    memory : int
        Taps a bead may vanish (leaving and re-entering the volume) and keep its id.
    layer_D : float
        Thickness of the horizontal layers used for drift and the layer mean displacement, in D.
    jump_ratio : float
        A jump moves more than ``jump_ratio`` times its layer's mean displacement ...
    jump_min_D : float
        ... and more than this absolute floor, in D (default 0.15 D: where
        the ambiguous band starts, :data:`tapjump.conventions.AMBIGUOUS_D`; 0.1 D catalogues real 0.12-0.135 D
        moves that the shared definition calls no jump).
    cage_min_change : int
        Neighbours lost plus gained (Delaunay) for the cage test to count as broken.
    workers : int
        Parallel workers (dask processes); 1 runs in this process.
    max_shift_D : float
        Largest rigid stage shift between taps looked for by the registration,
        in D along each axis (a bound keeps an ordered packing from registering
        one bead spacing off; raise it if the stage really moves that far).
    max_sweeps, settle_sigma : int, float
        After the ``n_sweeps`` (cold) or ``warm_sweeps`` (warm) full sweeps,
        the beads whose centre still moved by more than ``settle_sigma``
        standard errors in the last sweep are swept again with their
        neighbours, up to ``max_sweeps`` sweeps in all (also in a warm tap's
        refits of suspicious beads and of new beads with their neighbours).  Jacobi sweeps contract
        slowly where neighbours moved far: on a tap whose surface layers flowed
        by 0.05-0.1 D, errors are 1.7 um after two sweeps and 0.21 um after six.
        Default 1: ``settle_sigma`` 1 gives the same 22-tap validation on the
        ``realistic`` preset as 0.2 (RMSE 0.00011/0.00010/0.00013 D, error/sigma
        spread 1.05-1.17 per quartile) with a warm-tap median of 5.2 s
        against 8.5 s.
    stride : int
        The 3D refinement (and the PSF fit) uses every ``stride``-th row and
        column of the image: about ``stride**2`` times fewer voxels, centre
        errors and the reported uncertainties about ``stride`` times larger.
        1 (default) uses every voxel; 2-3 suit finely sampled stacks (beads of
        40 px and more) where speed matters more than the last factor in accuracy.
        With ``fit_bin`` > 1 the stride applies to the block means, and stage 2
        and the PSF fit sample every ``stride * max(fit_bin[1:])``-th row and column.
    fit_bin : (int, int, int), "auto" or "coarse"
        The 3D refinement fits block means of ``fit_bin`` voxels (z, y, x)
        instead of single voxels (:func:`tapjump.tracking.refine.fit_grid`): every photon
        counts, at ``prod(fit_bin)`` times fewer model evaluations; the model takes
        a block's integration as a Gaussian of the same variance, which holds for
        blocks up to about two PSF widths.  ``"auto"`` (default): :func:`auto_fit_bin`
        of the bead radius, the grid and the PSF (given, or estimated on the first
        tap), at most R/6 and two PSF widths per axis, recorded in ``run.json`` as
        ``scene.fit_bin``: 2 x 2 x 2 voxels on the ``realistic`` preset (24 x 12 x 12 µm
        voxels, PSF 24 / 12 µm), where the 22-tap validation gives the centre errors
        of single voxels within 10 % and calibrated sigmas at 1/4.3 of the time.
        ``"coarse"``: R/6 alone (2 x 4 x 4 there: errors about twice those of single
        voxels, sigmas too small by up to 2.7x); (1, 1, 1): single voxels.
    z_floor_um : float or None
        Height of the container floor in the image frame, µm (single sections only: a section does
        not show the floor, and no bead centre lies below ``z_floor_um + R``, which decides the
        side of the plane of the beads with ``|h| > plane - z_floor_um - R``).  None takes the
        sequence's ``z_floor_um`` (``sequence.json``) where it has one; without either the floor
        is not used.
    """

    _what = "tracker parameters"
    _tuple_fields = ("psf_sigma_um", "fit_bin")


    diameter_um: float | None = None
    psf_sigma_um: tuple[float, float] | None = None
    n_sweeps: int = 3
    n_iter: int = 8
    warm_start: bool = True
    warm_sweeps: int = 2
    still_sigma: float = 5.0
    lost_chi: float = 1.5
    min_visible: float = 0.12
    search_range_D: float = 0.95
    jump_search_D: float = 2.0
    memory: int = 3
    layer_D: float = LAYER_D
    jump_ratio: float = 10.0
    jump_min_D: float = AMBIGUOUS_D
    cage_min_change: int = 2
    workers: int = 1
    max_shift_D: float = 0.5
    max_sweeps: int = 8
    settle_sigma: float = 1.0
    stride: int = 1
    z_floor_um: float | None = None
    fit_bin: tuple[int, int, int] | str = "auto"

    def __post_init__(self):
        def positive(name, allow_none=False):
            v = getattr(self, name)
            if v is None and allow_none:
                return
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"{name}={v!r} must be a positive number")

        positive("diameter_um", allow_none=True)
        if not (isinstance(self.still_sigma, (int, float)) and math.isfinite(self.still_sigma)
                and self.still_sigma >= 0):
            raise ParameterError(f"still_sigma={self.still_sigma!r} must be a number >= 0 (0: no one-step check)")
        for name in ("search_range_D", "jump_search_D", "layer_D", "jump_ratio", "lost_chi", "min_visible", "max_shift_D"):
            positive(name)
        for name in ("n_sweeps", "n_iter", "warm_sweeps", "workers", "stride", "max_sweeps"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ParameterError(f"{name}={v!r} must be an integer >= 1")
        if self.psf_sigma_um is not None:
            sz, sxy = self.psf_sigma_um
            if not (sz >= 0 and sxy >= 0):
                raise ParameterError(f"psf_sigma_um={self.psf_sigma_um!r} must be two widths >= 0 (sigma_z, sigma_xy)")
        if self.z_floor_um is not None and not (isinstance(self.z_floor_um, (int, float))
                                                and math.isfinite(self.z_floor_um)):
            raise ParameterError(f"z_floor_um={self.z_floor_um!r} must be a finite height in µm (or None)")
        if self.fit_bin not in FIT_BIN_RULES:
            fb = tuple(self.fit_bin) if isinstance(self.fit_bin, (tuple, list)) else ()
            if len(fb) != 3 or not all(isinstance(b, int) and not isinstance(b, bool) and b >= 1 for b in fb):
                raise ParameterError(f"fit_bin={self.fit_bin!r} must be three integers >= 1 (z, y, x), e.g. "
                                     "(2, 2, 2), 'auto' or 'coarse'")
            object.__setattr__(self, "fit_bin", fb)
        if self.jump_min_D < 0 or self.memory < 0 or self.cage_min_change < 0 or self.settle_sigma < 0:
            raise ParameterError("jump_min_D, memory, cage_min_change and settle_sigma must be >= 0")

