"""Numba kernels of the tracker: the blurred-sphere image model and its least-squares fit.

Plain-array signatures only; :mod:`tapjump.tracking.refine` validates input and owns the types.

Image model (physical micrometres, image frame)::

    I(v) = a + (b0 + bz tz + by ty + bx tx) (1 - sum_j m(|v - c_j|; R_j, sigma_n))

with t = (v - c_ref) / R_ref, the fluid level's linear change across the bead
(depth attenuation, bleaching, lateral illumination).  Voxels are weighted by
1 / (v0 + v1 (I_model - a)): read noise plus Poisson noise growing with the signal.

``m`` is the dark fraction of a ball of radius R convolved with a Gaussian,
evaluated with the width s the anisotropic PSF has along the local surface
normal (s^2 = s_xy^2 (1 - n_z^2) + s_z^2 n_z^2) and the mean tangential variance
t^2 = (s_xy^2 + s_xy^2 n_z^2 + s_z^2 (1 - n_z^2)) / 2::

    m(r) = 1/2 [erf((R - r)/(sqrt2 s)) + erf((R + r)/(sqrt2 s))]
           - t^2 / (s r sqrt(2 pi)) [exp(-(R - r)^2 / 2s^2) - exp(-(R + r)^2 / 2s^2)]

exact for an isotropic blur (s = t); the second term is the curvature
correction, an edge shift of about t^2 / R.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

_SQRT2 = math.sqrt(2.0)
_SQRT2PI = math.sqrt(2.0 * math.pi)
_INVSQRTPI = 1.0 / math.sqrt(math.pi)
NPAR = 9  # cz, cy, cx, R, a, b0, bz, by, bx
#: a Gauss-Newton step (centre, radius) shorter than this fraction of the narrower blur width ends the iterations
_LIN_STEP = 0.1


@njit(cache=True, fastmath=False)
def ball_profile(r, R, s, sc2=-1.0):
    """Dark fraction m(r) of a blurred ball and dm/dr (r, R, s in the same unit).

    ``s`` is the blur width across the surface (along its normal); ``sc2`` the
    mean variance of the blur along the surface's two tangent directions, which
    sets the curvature shift of the blurred edge (about sc2 / R).  For an
    isotropic Gaussian (sc2 = s^2, the default) the profile is exact.
    """
    if s <= 0.0:
        return (1.0 if r < R else 0.0), 0.0
    if sc2 < 0.0:
        sc2 = s * s
    d = r - R
    if d > 5.0 * s:
        return 0.0, 0.0
    if d < -5.0 * s:
        return 1.0, 0.0
    q = _SQRT2 * s
    a = (R - r) / q
    b = (R + r) / q
    ea = math.exp(-a * a)
    if b > 6.0:  # the far side of the ball: erf(b) = 1, exp(-b^2) = 0 to double precision
        eb = 0.0
        erfb = 1.0
    else:
        eb = math.exp(-b * b)
        erfb = math.erf(b)
    rr = r if r > 1e-9 * R else 1e-9 * R
    h = ea - eb
    kc = sc2 / (s * _SQRT2PI)
    m = 0.5 * (math.erf(a) + erfb) - kc / rr * h
    dh = (2.0 * a * ea + 2.0 * b * eb) / q
    dm = (-ea + eb) * _INVSQRTPI / q - kc * (dh / rr - h / (rr * rr))
    return m, dm


@njit(cache=True)
def _sigma_n(dz, r, sxy, sz):
    if r <= 0.0:
        return sxy
    nz2 = (dz / r) ** 2
    return math.sqrt(sxy * sxy * (1.0 - nz2) + sz * sz * nz2)


@njit(cache=True)
def _sigma_t2(dz, r, sxy, sz):
    """Mean blur variance along the two surface tangents (azimuthal: sxy; meridional: mixes sxy and sz)."""
    if r <= 0.0:
        return sxy * sxy
    nz2 = (dz / r) ** 2
    return 0.5 * (sxy * sxy + sxy * sxy * nz2 + sz * sz * (1.0 - nz2))


@njit(cache=True)
def _solve_damped(A, g, lam):
    n = A.shape[0]
    M = A.copy()
    for k in range(n):
        M[k, k] += lam * (A[k, k] + 1e-12)
    return np.linalg.solve(M, g)


@njit(cache=True)
def _ball_dark(z, y, x, j, centres, radii, sxy, sz, reach):
    """Dark fraction of ball j at (z, y, x); ``reach`` (5 of the widest blur widths) short-cuts the far field.

    Beyond R + reach the blurred ball's dark fraction is exactly 0 and inside
    R - reach exactly 1, as in :func:`ball_profile`, so those cost a distance test only.
    """
    dzv = z - centres[j, 0]
    d2 = dzv * dzv + (y - centres[j, 1]) ** 2 + (x - centres[j, 2]) ** 2
    hi = radii[j] + reach
    if d2 >= hi * hi:
        return 0.0
    lo = radii[j] - reach
    if lo > 0.0 and d2 <= lo * lo:
        return 1.0
    r = math.sqrt(d2)
    m, dm = ball_profile(r, radii[j], _sigma_n(dzv, r, sxy, sz), _sigma_t2(dzv, r, sxy, sz))
    return m


@njit(cache=True)
def _fit_one(image, wall_dark, origin, voxel, k, centres, radii, ab, nb_ptr, nb_idx, sxy, sz, pad_z, pad_xy, n_iter,
             free, inner_excl, v0, v1, stride, tol, r_cap, p_out, cov_out, stats_out):
    """Fit bead k with its neighbours frozen; writes p_out (9), cov_out (9x9), stats_out (4).

    The fit region is the spheroid of semi-axes R + ``pad_z`` (z) and R +
    ``pad_xy`` (y, x) around the current centre: the blurred edge reaches
    farther along the axial PSF.  The radius is kept below ``r_cap`` (when > 0).

    The neighbours' darkness comes from the CSR lists ``nb_ptr``/``nb_idx``
    (beads whose blurred image reaches bead k's fit region) at their input
    parameters, plus ``wall_dark`` (Y, X) when it is not empty.  ``free``
    marks the parameters that are fitted (the others keep their input values);
    voxels closer to the bead's or a neighbour's axis than ``inner_excl`` times
    its apparent radius in their slice are left out (the lower-layer cue of
    sections is not in the model: a bead's fit region reaches into the discs
    of its neighbours).
    ``stride`` > 1 fits on every stride-th row and column only (the
    uncertainties are those of that subset).  Gauss-Newton stops after
    ``n_iter`` steps, or once a step's Newton decrement ``step' J'W J step``
    falls below ``tol`` (in units of the residual variance: the step is then at
    most sqrt(tol) standard errors, and Gauss-Newton's quadratic convergence
    leaves far less; the last pass's Jacobian and cost stand for the final point).
    """
    nz, ny, nx = image.shape
    oz, oy, ox = origin[0], origin[1], origin[2]
    dz, dy, dx = voxel[0], voxel[1], voxel[2]
    reach = 5.0 * max(sxy, sz)
    lin_step = _LIN_STEP * min(sxy, sz)
    p = np.empty(NPAR)
    p[0] = centres[k, 0]
    p[1] = centres[k, 1]
    p[2] = centres[k, 2]
    p[3] = radii[k]
    for u in range(5):
        p[4 + u] = ab[k, u]
    R0 = radii[k]
    zref = p[0]
    yref = p[1]
    xref = p[2]
    lam = 1e-3
    JtJ = np.zeros((NPAR, NPAR))
    Jtr = np.zeros(NPAR)
    grad = np.zeros(NPAR)
    cost = 0.0
    nvox = 0
    k0 = 0
    k1 = 0
    j0 = 0
    j1 = 0
    i0 = 0
    i1 = 0
    st = max(1, stride)
    # neighbours' darkness, filled in as the passes first visit a voxel (a box around the start with a margin
    # for the bead's moves; NaN = not yet computed); a row's candidate neighbours are listed once per row
    rbz = p[3] + 1.25 * pad_z
    rbxy = p[3] + 1.25 * pad_xy
    bk0 = max(0, int(math.floor((p[0] - rbz - oz) / dz)))
    bk1 = min(nz, int(math.ceil((p[0] + rbz - oz) / dz)) + 1)
    bj0 = max(0, int(math.floor((p[1] - rbxy - oy) / dy)))
    bj1 = min(ny, int(math.ceil((p[1] + rbxy - oy) / dy)) + 1)
    bi0 = max(0, int(math.floor((p[2] - rbxy - ox) / dx)))
    bi1 = min(nx, int(math.ceil((p[2] + rbxy - ox) / dx)) + 1)
    bj0 = (bj0 // st) * st   # the fitted rows and columns are multiples of the stride: store only those
    bi0 = (bi0 // st) * st
    nbuf = np.full((max(bk1 - bk0, 0), max((bj1 - bj0 + st - 1) // st, 0), max((bi1 - bi0 + st - 1) // st, 0)),
                   np.nan)
    has_wall = wall_dark.shape[0] > 0
    nnb = nb_ptr[k + 1] - nb_ptr[k]
    row = np.empty(max(nnb, 1), np.int64)   # the neighbours whose blurred ball a row of voxels crosses
    it = 0
    converged = False
    while True:
        # ROI around the current centre: a spheroid, longer along the axial blur
        rz = p[3] + pad_z
        rxy = p[3] + pad_xy
        k0 = max(0, int(math.floor((p[0] - rz - oz) / dz)))
        k1 = min(nz, int(math.ceil((p[0] + rz - oz) / dz)) + 1)
        j0 = max(0, int(math.floor((p[1] - rxy - oy) / dy)))
        j1 = min(ny, int(math.ceil((p[1] + rxy - oy) / dy)) + 1)
        i0 = max(0, int(math.floor((p[2] - rxy - ox) / dx)))
        i1 = min(nx, int(math.ceil((p[2] + rxy - ox) / dx)) + 1)
        j0 = ((j0 + st - 1) // st) * st
        i0 = ((i0 + st - 1) // st) * st
        JtJ[:, :] = 0.0
        Jtr[:] = 0.0
        cost = 0.0
        nvox = 0
        iz2 = 1.0 / (rz * rz)
        ixy2 = 1.0 / (rxy * rxy)
        for kk in range(k0, k1):
            z = oz + kk * dz
            dzv = z - p[0]
            tz = (z - zref) / R0
            ez = dzv * dzv * iz2
            for jj in range(j0, j1, st):
                y = oy + jj * dy
                dyv = y - p[1]
                ty = (y - yref) / R0
                ey = ez + dyv * dyv * ixy2
                if ey > 1.0:
                    continue
                r2y = dzv * dzv + dyv * dyv
                nrow = -1
                for ii in range(i0, i1, st):
                    x = ox + ii * dx
                    dxv = x - p[2]
                    tx = (x - xref) / R0
                    if ey + dxv * dxv * ixy2 > 1.0:
                        continue
                    r2 = r2y + dxv * dxv
                    if inner_excl > 0.0:
                        ra2 = p[3] * p[3] - dzv * dzv
                        if ra2 > 0.0 and dyv * dyv + dxv * dxv < inner_excl * inner_excl * ra2:
                            continue
                    pn = np.nan
                    inbox = bk0 <= kk < bk1 and bj0 <= jj < bj1 and bi0 <= ii < bi1
                    if inbox:
                        pn = nbuf[kk - bk0, (jj - bj0) // st, (ii - bi0) // st]
                    if pn != pn:
                        if nrow < 0:
                            nrow = 0
                            for q in range(nb_ptr[k], nb_ptr[k + 1]):
                                j = nb_idx[q]
                                hi = radii[j] + reach
                                if (z - centres[j, 0]) ** 2 + (y - centres[j, 1]) ** 2 < hi * hi:
                                    row[nrow] = j
                                    nrow += 1
                        excluded = False
                        if inner_excl > 0.0:
                            # a neighbour's inner disc holds its unmodelled cue as much as the bead's own does
                            for q in range(nrow):
                                j = row[q]
                                dzj = z - centres[j, 0]
                                raj2 = radii[j] * radii[j] - dzj * dzj
                                if raj2 > 0.0 and ((y - centres[j, 1]) ** 2 + (x - centres[j, 2]) ** 2
                                                   < inner_excl * inner_excl * raj2):
                                    excluded = True
                                    break
                        if excluded:
                            pn = -1.0
                        else:
                            pn = wall_dark[jj, ii] if has_wall else 0.0
                            for q in range(nrow):
                                pn += _ball_dark(z, y, x, row[q], centres, radii, sxy, sz, reach)
                        if inbox:
                            nbuf[kk - bk0, (jj - bj0) // st, (ii - bi0) // st] = pn
                    if pn < 0.0:
                        continue
                    r = math.sqrt(r2)
                    m, dm = ball_profile(r, p[3], _sigma_n(dzv, r, sxy, sz), _sigma_t2(dzv, r, sxy, sz))
                    fluid = 1.0 - m - pn
                    bz = p[5] + p[6] * tz + p[7] * ty + p[8] * tx
                    model = p[4] + bz * fluid
                    res = image[kk, jj, ii] - model
                    above = bz * fluid  # signal above the dark level (ADU): Poisson variance grows with it
                    wgt = 1.0 / (v0 + v1 * (above if above > 0.0 else 0.0))
                    cost += wgt * res * res
                    nvox += 1
                    grad[4] = 1.0
                    grad[5] = fluid
                    grad[6] = fluid * tz
                    grad[7] = fluid * ty
                    grad[8] = fluid * tx
                    if dm == 0.0:
                        # deep inside or far outside the blurred edge: only the levels feel this voxel
                        for u in range(4, NPAR):
                            gw = grad[u] * wgt
                            Jtr[u] += gw * res
                            for w in range(u, NPAR):
                                JtJ[u, w] += gw * grad[w]
                        continue
                    if r > 1e-12:
                        ginv = -bz * dm / r
                        grad[0] = ginv * (-dzv)
                        grad[1] = ginv * (-dyv)
                        grad[2] = ginv * (-dxv)
                    else:
                        grad[0] = 0.0
                        grad[1] = 0.0
                        grad[2] = 0.0
                    grad[3] = bz * dm
                    for u in range(NPAR):
                        gw = grad[u] * wgt
                        Jtr[u] += gw * res
                        for w in range(u, NPAR):
                            JtJ[u, w] += gw * grad[w]
        for u in range(NPAR):
            for w in range(u):
                JtJ[u, w] = JtJ[w, u]
        dmax = 0.0
        for u in range(NPAR):
            if JtJ[u, u] > dmax:
                dmax = JtJ[u, u]
        for u in range(NPAR):
            # fixed parameters, and those the voxels do not constrain (a bead barely inside the image)
            if not free[u] or JtJ[u, u] <= 1e-12 * dmax:
                for w in range(NPAR):
                    JtJ[u, w] = 0.0
                    JtJ[w, u] = 0.0
                JtJ[u, u] = 1.0
                Jtr[u] = 0.0
        if it >= n_iter or converged or nvox < 4 * NPAR:
            break
        step = np.zeros(NPAR)
        try:
            step = _solve_damped(JtJ, Jtr, lam)
        except Exception:
            break
        # keep steps physical: at most a quarter radius per iteration
        smax = 0.0
        for u in range(4):
            if abs(step[u]) > smax:
                smax = abs(step[u])
        if smax > 0.25 * R0:
            for u in range(NPAR):
                step[u] *= 0.25 * R0 / smax
        # Newton decrement in units of the residual variance: step' J'WJ step / s^2
        dec = 0.0
        for u in range(NPAR):
            acc = 0.0
            for w in range(NPAR):
                acc += JtJ[u, w] * step[w]
            dec += step[u] * acc
        s2_now = cost / max(nvox - NPAR, 1)
        for u in range(NPAR):
            p[u] += step[u]
        if p[3] < 0.3 * R0:
            p[3] = 0.3 * R0
        if r_cap > 0.0 and p[3] > r_cap:
            p[3] = r_cap
        it += 1
        if tol > 0.0 and (dec < tol * s2_now or smax < lin_step):
            # the step is far below the standard errors, or so small against the blur width that the model is
            # linear over it (Gauss-Newton's own error ~ step^3 / s^2): this pass's J stands for the result and
            # the cost is the linear model's prediction at the new point
            cost -= dec
            break
        if smax < 1e-3 * voxel[2]:
            converged = True  # one more pass refreshes J and the cost at the final point
    for u in range(NPAR):
        p_out[u] = p[u]
    # covariance: residual variance times (J^T J)^-1
    nfree = 0
    for u in range(NPAR):
        if free[u]:
            nfree += 1
    dof = nvox - nfree
    s2 = cost / dof if dof > 0 else np.inf
    ok = nvox >= 4 * NPAR
    inv = np.zeros((NPAR, NPAR))
    if ok:
        try:
            inv = np.linalg.inv(JtJ)
        except Exception:  # degenerate geometry: report the fit without uncertainties
            ok = False
    if ok:
        for u in range(NPAR):
            for w in range(NPAR):
                cov_out[u, w] = inv[u, w] * s2
        for u in range(NPAR):
            if not free[u]:
                cov_out[u, u] = 0.0
    else:
        for u in range(NPAR):
            for w in range(NPAR):
                cov_out[u, w] = np.inf if u == w else 0.0
    stats_out[0] = cost
    stats_out[1] = nvox
    stats_out[2] = s2
    stats_out[3] = it


@njit(cache=True)
def greedy_colours(nb_ptr, nb_idx, active, colour):
    """Colour the active beads in index order with the smallest colour no neighbour has; others get -1.

    ``nb_ptr``/``nb_idx`` is the CSR neighbour list; ``colour`` (N,) int64 is filled.
    """
    n = active.shape[0]
    maxdeg = 0
    for k in range(n):
        colour[k] = -1
        if nb_ptr[k + 1] - nb_ptr[k] > maxdeg:
            maxdeg = nb_ptr[k + 1] - nb_ptr[k]
    used = np.zeros(maxdeg + 2, np.bool_)
    for k in range(n):
        if not active[k]:
            continue
        for q in range(nb_ptr[k], nb_ptr[k + 1]):
            c = colour[nb_idx[q]]
            if 0 <= c < used.shape[0]:
                used[c] = True
        c = 0
        while used[c]:
            c += 1
        colour[k] = c
        for q in range(nb_ptr[k], nb_ptr[k + 1]):
            c2 = colour[nb_idx[q]]
            if 0 <= c2 < used.shape[0]:
                used[c2] = False


@njit(cache=True, parallel=True)
def fit_beads(image, wall_dark, origin, voxel, centres, radii, ab, active, nb_ptr, nb_idx, sxy, sz, pad_z, pad_xy,
              n_iter, free, inner_excl, v0, v1, stride, tol, r_cap, p_out, cov_out, stats_out):
    """Jacobi sweep: fit every active bead with all others frozen at their input values.

    ``nb_ptr``/``nb_idx`` (CSR) list for each bead the beads whose blurred
    image can reach its fit region; ``wall_dark`` (Y, X) is the container
    glass's darkness, or an empty (0, 0) array.  ``stats_out`` rows are (cost,
    voxels, residual variance, Gauss-Newton steps).  Each bead reads only the
    input arrays and writes only its own output row, so the result does not
    depend on the number of threads.
    """
    n = centres.shape[0]
    for k in prange(n):
        if active[k]:
            # np.int64: the parallel loop's index is unsigned once lowered, and a uint64 k would make numba
            # compile _fit_one (~20 s) a second time
            _fit_one(image, wall_dark, origin, voxel, np.int64(k), centres, radii, ab, nb_ptr, nb_idx, sxy, sz,
                     pad_z, pad_xy, n_iter, free, inner_excl, v0, v1, stride, tol, r_cap, p_out[k], cov_out[k],
                     stats_out[k])
        else:
            p_out[k, 0] = centres[k, 0]
            p_out[k, 1] = centres[k, 1]
            p_out[k, 2] = centres[k, 2]
            p_out[k, 3] = radii[k]
            for u in range(5):
                p_out[k, 4 + u] = ab[k, u]


@njit(cache=True, parallel=True)
def render_model(shape, origin, voxel, centres, radii, sxy, sz, pad, out):
    """Dark fraction sum_j m_j on the grid (for residual maps and tests); out (Z, Y, X) float64."""
    nz, ny, nx = shape[0], shape[1], shape[2]
    n = centres.shape[0]
    reach = 5.0 * max(sxy, sz)   # beyond it the profile is exactly 0 or 1 (ball_profile): a distance test decides
    for kk in prange(nz):
        z = origin[0] + kk * voxel[0]
        for j in range(n):
            if abs(z - centres[j, 0]) > radii[j] + pad:
                continue
            rr = radii[j] + pad
            j0 = max(0, int(math.floor((centres[j, 1] - rr - origin[1]) / voxel[1])))
            j1 = min(ny, int(math.ceil((centres[j, 1] + rr - origin[1]) / voxel[1])) + 1)
            i0 = max(0, int(math.floor((centres[j, 2] - rr - origin[2]) / voxel[2])))
            i1 = min(nx, int(math.ceil((centres[j, 2] + rr - origin[2]) / voxel[2])) + 1)
            for jj in range(j0, j1):
                y = origin[1] + jj * voxel[1]
                for ii in range(i0, i1):
                    x = origin[2] + ii * voxel[2]
                    out[kk, jj, ii] += _ball_dark(z, y, x, j, centres, radii, sxy, sz, reach)


@njit(cache=True, parallel=True)
def unexplained_mask(norm, origin, voxel, centres, radii, sxy, sz, wall_dark, dark_max, explained_min, out):
    """Voxels dark in the image but not in the model: ``norm < dark_max`` and model darkness < ``explained_min``.

    The model darkness is the container glass ``wall_dark`` (Y, X; or an empty
    (0, 0) array) plus the blurred balls, summed in bead order as
    :func:`render_model` does; a voxel stops being looked at once it is bright
    or explained (darkness is never negative, so the partial sum decides), and
    a voxel inside a ball is explained by it alone, so only the dark voxels
    between the balls cost a profile.  ``out`` (Z, Y, X) bool.
    """
    nz, ny, nx = norm.shape
    n = centres.shape[0]
    reach = 5.0 * max(sxy, sz)
    smin = min(sxy, sz)
    kc_max = max(sxy, sz) ** 2 / (max(smin, 1e-12) * _SQRT2PI)
    has_wall = wall_dark.shape[0] > 0
    for kk in prange(nz):
        z = origin[0] + kk * voxel[0]
        acc = np.zeros((ny, nx))
        for jj in range(ny):
            for ii in range(nx):
                out[kk, jj, ii] = norm[kk, jj, ii] < dark_max
                if has_wall:
                    acc[jj, ii] = wall_dark[jj, ii]
                    if acc[jj, ii] >= explained_min:
                        out[kk, jj, ii] = False
        for j in range(n):
            rr = radii[j] + reach
            dzj = z - centres[j, 0]
            rz2 = rr * rr - dzj * dzj   # the ball's reach in this slice: a disk (beyond it _ball_dark is 0)
            if rz2 <= 0.0:
                continue
            ry = math.sqrt(rz2)
            # a voxel inside ball j (distance < R) has a dark fraction >= m(R) >= 1/2 - kc / R (ball_profile:
            # kc = sc2 / (s sqrt(2 pi)) <= smax^2 / (smin sqrt(2 pi))): where that bound reaches explained_min the
            # voxel is explained whatever the other beads add, without evaluating the profile
            core = 0.5 - kc_max / max(radii[j], 1e-12) >= explained_min
            core2 = rr * rr - radii[j] * radii[j]   # rx2 - dx^2 > core2  <=>  distance < R
            j0 = max(0, int(math.floor((centres[j, 1] - ry - origin[1]) / voxel[1])))
            j1 = min(ny, int(math.ceil((centres[j, 1] + ry - origin[1]) / voxel[1])) + 1)
            for jj in range(j0, j1):
                y = origin[1] + jj * voxel[1]
                rx2 = rz2 - (y - centres[j, 1]) ** 2
                if rx2 <= 0.0:
                    continue
                rx = math.sqrt(rx2)
                i0 = max(0, int(math.floor((centres[j, 2] - rx - origin[2]) / voxel[2])))
                i1 = min(nx, int(math.ceil((centres[j, 2] + rx - origin[2]) / voxel[2])) + 1)
                for ii in range(i0, i1):
                    if not out[kk, jj, ii]:
                        continue
                    x = origin[2] + ii * voxel[2]
                    if core and rx2 - (x - centres[j, 2]) ** 2 > core2:
                        out[kk, jj, ii] = False   # inside the ball: its darkness alone is enough
                        continue
                    acc[jj, ii] += _ball_dark(z, y, x, j, centres, radii, sxy, sz, reach)
                    if acc[jj, ii] >= explained_min:
                        out[kk, jj, ii] = False


@njit(cache=True, parallel=True)
def slice_areas(norm, origin, voxel, seeds, radii, nb_ptr, nb_idx, pad, step, area, cy, cx):
    """Dark area and its centroid per bead and slice (stage 2: apparent radius r(z)).

    ``step`` > 1 samples every step-th row and column (each sample stands for
    step^2 pixels): stage 2 only starts the refinement.

    A voxel belongs to the bead whose surface is nearest (power distance
    |v - c|^2 - R^2, the tangent plane between touching beads); its darkness is
    clip(1 - norm, 0, 1).  Blur conserves the integral, so ``area`` (µm^2) is
    the section's dark area even where edges are blurred.  Outputs are (N, Z).
    """
    nz, ny, nx = norm.shape
    n = seeds.shape[0]
    for k in prange(n):
        for kk in range(nz):
            area[k, kk] = 0.0
            cy[k, kk] = np.nan
            cx[k, kk] = np.nan
        rr = radii[k] + pad
        j0 = max(0, int(math.floor((seeds[k, 1] - rr - origin[1]) / voxel[1])))
        j1 = min(ny, int(math.ceil((seeds[k, 1] + rr - origin[1]) / voxel[1])) + 1)
        i0 = max(0, int(math.floor((seeds[k, 2] - rr - origin[2]) / voxel[2])))
        i1 = min(nx, int(math.ceil((seeds[k, 2] + rr - origin[2]) / voxel[2])) + 1)
        st = max(1, step)
        j0 = ((j0 + st - 1) // st) * st
        i0 = ((i0 + st - 1) // st) * st
        k0 = max(0, int(math.floor((seeds[k, 0] - rr - origin[0]) / voxel[0])))
        k1 = min(nz, int(math.ceil((seeds[k, 0] + rr - origin[0]) / voxel[0])) + 1)
        for kk in range(k0, k1):
            z = origin[0] + kk * voxel[0]
            s = 0.0
            sy = 0.0
            sx = 0.0
            for jj in range(j0, j1, st):
                y = origin[1] + jj * voxel[1]
                for ii in range(i0, i1, st):
                    x = origin[2] + ii * voxel[2]
                    d2 = (y - seeds[k, 1]) ** 2 + (x - seeds[k, 2]) ** 2
                    if d2 > rr * rr:
                        continue
                    own = d2 + (z - seeds[k, 0]) ** 2 - radii[k] ** 2
                    mine = True
                    for q in range(nb_ptr[k], nb_ptr[k + 1]):
                        j = nb_idx[q]
                        other = ((z - seeds[j, 0]) ** 2 + (y - seeds[j, 1]) ** 2 + (x - seeds[j, 2]) ** 2
                                 - radii[j] ** 2)
                        if other < own:
                            mine = False
                            break
                    if not mine:
                        continue
                    w = 1.0 - norm[kk, jj, ii]
                    if w < 0.0:
                        w = 0.0
                    elif w > 1.0:
                        w = 1.0
                    s += w
                    sy += w * y
                    sx += w * x
            area[k, kk] = s * voxel[1] * voxel[2] * st * st
            if s > 0.0:
                cy[k, kk] = sy / s
                cx[k, kk] = sx / s


@njit(cache=True, parallel=True)
def block_mean_norm(image, fz, fy, fx, dark, inv, out):
    """Means of (image - dark[k]) * inv[k] over blocks of fz x fy x fx voxels (k: the voxel's slice), float32 out.

    ``out`` has shape (ceil(Z/fz), ceil(Y/fy), ceil(X/fx)); blocks cut by the
    far faces repeat the last voxel (edge padding), so a partial block is not
    darkened by missing voxels.  ``dark = 0, inv = 1`` gives plain block means.
    """
    nz, ny, nx = image.shape
    bz, by, bx = out.shape
    scale = 1.0 / (fz * fy * fx)
    for kb in prange(bz):
        for jb in range(by):
            for ib in range(bx):
                s = 0.0
                for a in range(fz):
                    kk = min(kb * fz + a, nz - 1)
                    d = dark[kk]
                    v = inv[kk]
                    t = 0.0
                    for b in range(fy):
                        jj = min(jb * fy + b, ny - 1)
                        for c in range(fx):
                            ii = min(ib * fx + c, nx - 1)
                            t += image[kk, jj, ii]
                    s += (t - d * (fy * fx)) * v
                out[kb, jb, ib] = s * scale


@njit(cache=True, parallel=True)
def slice_block_means(image, b1, b2, out1, out2):
    """Per-slice block means of two sizes in one read of the image.

    ``out1`` (Z, ceil(Y/b1), ceil(X/b1)): blocks of b1 x b1 pixels, those cut
    by the far faces repeating the last row and column (as
    :func:`block_mean_norm` with dark 0, inv 1); ``out2`` (Z, Y//b2, X//b2):
    whole blocks of b2 x b2 pixels only (the rest is cut, as
    ``fluid_levels`` does).  Both float64.
    """
    nz, ny, nx = image.shape
    by1, bx1 = out1.shape[1], out1.shape[2]
    by2, bx2 = out2.shape[1], out2.shape[2]
    # weight of a pixel in its b1 block: the last row/column stands for the rows/columns the far face cut
    wy = np.ones(ny)
    wx = np.ones(nx)
    wy[ny - 1] += by1 * b1 - ny
    wx[nx - 1] += bx1 * b1 - nx
    cb1 = np.empty(nx, np.int64)
    cb2 = np.empty(nx, np.int64)
    for ii in range(nx):
        cb1[ii] = ii // b1
        cb2[ii] = ii // b2 if ii < bx2 * b2 else -1
    s1 = 1.0 / (b1 * b1)
    s2 = 1.0 / (b2 * b2)
    for kk in prange(nz):
        for jb in range(by1):
            for ib in range(bx1):
                out1[kk, jb, ib] = 0.0
        for jb in range(by2):
            for ib in range(bx2):
                out2[kk, jb, ib] = 0.0
        for jj in range(ny):
            j1 = jj // b1
            j2 = jj // b2 if jj < by2 * b2 else -1
            w = wy[jj]
            for ii in range(nx):
                v = float(image[kk, jj, ii])
                out1[kk, j1, cb1[ii]] += w * wx[ii] * v
                if j2 >= 0 and cb2[ii] >= 0:
                    out2[kk, j2, cb2[ii]] += v
        for jb in range(by1):
            for ib in range(bx1):
                out1[kk, jb, ib] *= s1
        for jb in range(by2):
            for ib in range(bx2):
                out2[kk, jb, ib] *= s2


@njit(cache=True, parallel=True)
def normalise_slices(image, dark, inv, out):
    """``out = (image - dark[k]) * inv[k]`` slice by slice (float32 out)."""
    nz, ny, nx = image.shape
    for kk in prange(nz):
        d = dark[kk]
        v = inv[kk]
        for jj in range(ny):
            for ii in range(nx):
                out[kk, jj, ii] = (image[kk, jj, ii] - d) * v


@njit(cache=True)
def _edt_line(f, w2, d, v, zb):
    """1D squared distance transform (Felzenszwalb & Huttenlocher): d[p] = min_q w2 (p - q)^2 + f[q]."""
    n = f.shape[0]
    k = -1
    for q in range(n):
        fq = f[q]
        if fq == np.inf:
            continue
        s = 0.0
        while k >= 0:
            p = v[k]
            s = ((fq + w2 * q * q) - (f[p] + w2 * p * p)) / (2.0 * w2 * (q - p))
            if s <= zb[k]:
                k -= 1
            else:
                break
        if k < 0:
            k = 0
            v[0] = q
            zb[0] = -np.inf
        else:
            k += 1
            v[k] = q
            zb[k] = s
        zb[k + 1] = np.inf
    if k < 0:
        for q in range(n):
            d[q] = np.inf
        return
    j = 0
    for q in range(n):
        while zb[j + 1] < q:
            j += 1
        d[q] = w2 * (q - v[j]) ** 2 + f[v[j]]


@njit(cache=True, parallel=True)
def _edt_pass(a, w2, root):
    """One separable pass in place along ``a``'s last axis (lines in parallel over its first); ``root``: sqrt."""
    n0, n1, n2 = a.shape
    for p in prange(n0):
        f = np.empty(n2)
        d = np.empty(n2)
        v = np.empty(n2, np.int64)
        zb = np.empty(n2 + 1)
        for q in range(n1):
            for r in range(n2):
                f[r] = a[p, q, r]
            _edt_line(f, w2, d, v, zb)
            for r in range(n2):
                a[p, q, r] = math.sqrt(d[r]) if root else d[r]


def distance_transform(mask, sz, sy, sx, out):
    """Euclidean distance (sampling sz, sy, sx) from each True voxel of ``mask`` to the nearest False one.

    Exact separable transform (three 1D lower-envelope passes, along x, y and
    z through transposed views of ``out``); False voxels get 0.  As
    :func:`scipy.ndimage.distance_transform_edt`, the array's border is not
    background: a voxel's distance is to False voxels inside.
    """
    out[...] = np.where(mask, np.inf, 0.0)
    _edt_pass(out, sx * sx, False)
    _edt_pass(out.transpose((0, 2, 1)), sy * sy, False)
    _edt_pass(out.transpose((1, 2, 0)), sz * sz, True)
