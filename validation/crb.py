"""Cramer-Rao bound of a bead centre under the renderer's image model and noise.

The renderer's expected image of one bead, in photo-electrons per voxel, is
``lambda(theta) = photons (M(theta) + background)`` with ``M`` the blurred
shading of :mod:`tapjump.simulation.render` (illumination, attenuation, bleaching,
lateral modulation, PSF).  The detector adds Poisson shot noise, Gaussian read
noise of ``read_noise_e`` electrons and, for integer outputs, rounding to
ADU (a uniform error of ``1 / (12 gain^2)`` electrons^2).  The Fisher
information of the voxel values is taken in the shifted-Poisson form::

    F_ij = sum_voxels d_i lambda d_j lambda / (lambda + read_noise^2 + q)

(exact for pure Poisson noise: read noise 0 and float32 output; the usual
approximation otherwise, e.g. Huang et al., Nat. Methods 10, 653, 2013).
Voxels whose expected value is saturated carry no information and are
dropped.  The derivatives come from central differences of the renderer's own
noiseless image (``render_image`` with ``noise=False``), so the bound is that
of the exact model the test images are drawn from, not of the tracker's
approximation of it.  The bead's radius, the bead-to-fluid contrast and a
uniform offset are nuisance parameters by default (the tracker fits them); the
bound on the centre is the (z, y, x) block of the inverse information.
"""

from __future__ import annotations

import math

import numpy as np

from tapjump.errors import ParameterError

__all__ = ["crb_centre", "fisher_information"]


def _scene(params, centre_um, radius_um, neighbours_um, quadrature):
    """Render parameters without noise or container, the window, the bead and its neighbours."""
    from tapjump.simulation.render import Window

    if params.section_z_um is not None:
        raise ParameterError("crb_centre works on stacks; the section preset has section_z_um set "
                             "(give the stack parameters, section_z_um=None)")
    p = params.replace(noise=False, dtype="float32", saturation_adu=None, container_diameter_um=None,
                       container_axis_yx_um=None, quadrature=max(int(params.quadrature), int(quadrature)))
    R = float(params.radius_um if radius_um is None else radius_um)
    if not (math.isfinite(R) and R > 0):
        raise ParameterError(f"radius_um = {radius_um!r}: give a positive bead radius in um")
    sxy, sz = params.psf_sigmas_um
    vox = np.asarray(params.voxel_um, float)
    blur = np.sqrt(np.array([sz, sxy, sxy]) ** 2 + vox ** 2 / 12.0)
    pad = R + 5.0 * blur + 2.0 * vox
    n = np.ceil(2.0 * pad / vox).astype(int)
    if centre_um is None:   # a generic sub-voxel position, one pad above the floor
        centre = np.array([params.floor_z_um, 0.0, 0.0]) + pad + np.array([0.31, 0.17, 0.43]) * vox
    else:
        centre = np.asarray(centre_um, float).reshape(3)
    lo = centre - 0.5 * n * vox
    win = Window((lo[2], lo[2] + n[2] * vox[2]), (lo[1], lo[1] + n[1] * vox[1]), (lo[0], lo[0] + n[0] * vox[0]))
    nb = np.zeros((0, 3)) if neighbours_um is None else np.asarray(neighbours_um, float).reshape(-1, 3)
    return p, win, centre, R, nb


def fisher_information(params, *, centre_um=None, radius_um=None, neighbours_um=None, nuisance: bool = True,
                       step_voxels: float = 0.1, quadrature: int = 6) -> np.ndarray:
    """Fisher information matrix of (cz, cy, cx[, R, contrast, offset]) for one bead.

    Parameters
    ----------
    params : tapjump.simulation.render.RenderParams
        Image model and detector (stacks only).
    centre_um : sequence of 3 float, optional
        Bead centre (z, y, x), micrometres; default a generic sub-voxel
        position in a window around the bead (the window is always centred on
        the bead, so its faces stay clear of it).
    radius_um : float, optional
        Bead radius, micrometres (default ``params.radius_um``).
    neighbours_um : array (K, 3), optional
        Centres (z, y, x) of other beads of the same radius held fixed in the
        scene (touching neighbours shade the bead's edge).
    nuisance : bool
        Also estimate the radius, the contrast (scale of ``photons * M``) and a
        uniform offset (electrons) -- the information matrix is then 6 x 6.
    step_voxels : float
        Central-difference step, voxels of each axis (radius: of dx).
    quadrature : int
        Gauss-Legendre nodes of the coverage integral (at least the preset's);
        a smooth model needs more nodes than a noisy image does.

    Returns
    -------
    numpy.ndarray (3, 3) or (6, 6)
        Information, per um^2 for the geometric parameters (contrast is
        relative, offset in electrons); zeros when ``params.noise`` is False.
    """
    from tapjump.simulation.render import render_image

    p, win, c, R, nb = _scene(params, centre_um, radius_um, neighbours_um, quadrature)
    vox = np.asarray(params.voxel_um, float)

    def lam(cc, rr):
        cs = np.vstack([cc[None], nb])
        rs = np.r_[rr, np.full(len(nb), R)]
        img = render_image(cs, rs, p, win, check=False).astype(np.float64)
        return (img - p.offset_adu) / p.gain                       # electrons

    base = lam(c, R)
    derivs = []
    for k in range(3):
        h = step_voxels * vox[k]
        e = np.zeros(3)
        e[k] = h
        derivs.append((lam(c + e, R) - lam(c - e, R)) / (2 * h))
    if nuisance:
        h = step_voxels * vox[2]
        derivs.append((lam(c, R + h) - lam(c, R - h)) / (2 * h))
        signal = base - p.photons * p.background
        derivs.append(signal)                                      # d lambda / d log(contrast)
        derivs.append(np.ones_like(base))                          # d lambda / d offset
    J = np.stack([d.ravel() for d in derivs], axis=1)
    if not params.noise:
        return np.zeros((J.shape[1], J.shape[1]))
    var = base.ravel() + params.read_noise_e ** 2
    if params.dtype != "float32":
        var = var + 1.0 / (12.0 * params.gain ** 2)
    adu = params.offset_adu + params.gain * base.ravel()
    ok = (adu < params.vmax) & (adu > 0) & (var > 0)               # saturated or clipped voxels say nothing
    Jw = J[ok] / np.sqrt(var[ok])[:, None]
    return Jw.T @ Jw


def crb_centre(params, *, centre_um=None, radius_um=None, neighbours_um=None, nuisance: bool = True,
               step_voxels: float = 0.1, quadrature: int = 6) -> np.ndarray:
    """Cramer-Rao lower bound on the standard error of a bead centre, per axis.

    Parameters
    ----------
    params : tapjump.simulation.render.RenderParams
        Image model and detector of the images (e.g. a sequence's
        ``render.json``, or ``RenderParams.preset("realistic")``).
    centre_um, radius_um, neighbours_um, nuisance, step_voxels, quadrature
        See :func:`fisher_information`.

    Returns
    -------
    numpy.ndarray (3,)
        Smallest standard deviation of an unbiased estimate of (z, y, x),
        micrometres; 0 for noiseless images (``params.noise`` False), inf
        where the image says nothing about an axis.

    Examples
    --------
    >>> from tapjump.simulation.render import RenderParams
    >>> crb_centre(RenderParams.preset("realistic"))            # doctest: +SKIP
    array([0.05..., 0.03..., 0.03...])
    """
    F = fisher_information(params, centre_um=centre_um, radius_um=radius_um, neighbours_um=neighbours_um,
                           nuisance=nuisance, step_voxels=step_voxels, quadrature=quadrature)
    if not params.noise:
        return np.zeros(3)
    # scale to unit diagonal before inverting (um^-2 next to electrons^-2)
    d = np.sqrt(np.diag(F))
    if np.any(d[:3] == 0):
        out = np.full(3, np.inf)
        return out
    Fs = F / np.outer(d, d)
    try:
        cov = np.linalg.inv(Fs) / np.outer(d, d)
    except np.linalg.LinAlgError:
        return np.full(3, np.inf)
    return np.sqrt(np.clip(np.diag(cov)[:3], 0.0, None))
