"""Numba kernels of the confocal renderer (plain arrays in, arrays filled in place).

Nothing here validates its input: :mod:`tapjump.simulation.render` does that.  Lengths
are micrometres throughout; voxel ``(k, j, i)`` has its centre at
``origin + (k dz, j dy, i dx)``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

__all__ = [
    "disc_rect_area",
    "voxel_integral",
    "bead_coverage",
    "wall_coverage",
    "shade_and_blur_x",
    "blur_y",
    "blur_z",
    "detect",
    "coverage_shade_blur_xy",
    "blur_z_detect",
    "poisson_sample",
    "poisson_split",
    "ziggurat_tables",
]

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_INV53 = 1.0 / 9007199254740992.0  # 2**-53


# ----------------------------------------------------------------------------- geometry
@njit(cache=True, inline="always")
def _corner(x, y, r):
    """Signed area of the disc (centre 0, radius r) within [0, x] x [0, y]."""
    s = 1.0
    if x < 0.0:
        x = -x
        s = -s
    if y < 0.0:
        y = -y
        s = -s
    return s * _corner_abs(x, y, r * r, r)


@njit(cache=True, inline="always")
def _corner_abs(u, v, r2, r):
    """Area of the disc (centre 0, radius r) within [0, u] x [0, v], u, v >= 0."""
    if u >= r:
        if v >= r:
            return 0.25 * math.pi * r2  # quarter disc
        # u clipped: int_0^{t} sqrt(r^2 - s^2) ds + t v with t = sqrt(r^2 - v^2)
        t = math.sqrt(max(r2 - v * v, 0.0))
        return 0.5 * (t * v + r2 * math.atan2(r * v, r * t))
    if v >= r:
        t = math.sqrt(max(r2 - u * u, 0.0))
        return 0.5 * (t * u + r2 * math.atan2(r * u, r * t))
    if u * u + v * v <= r2:
        return u * v
    t = math.sqrt(max(r2 - v * v, 0.0))  # where the circle meets y = v; t < u here
    w = math.sqrt(max(r2 - u * u, 0.0))
    # int_t^u sqrt(r^2 - s^2) ds, asin(u/r) - asin(t/r) folded into one angle
    return 0.5 * (t * v + u * w + r2 * _atan_ratio(u * v - w * t, w * v + u * t))


@njit(cache=True, inline="always")
def _atan_ratio(num, den):
    """atan2(num, den) for num >= 0, den > 0; a short series when the angle is small.

    The arc cut off by a pixel corner just outside a circle subtends a small
    angle; below num/den = 1/8 the odd series to z^11 is exact to 1e-13.
    """
    if num < 0.125 * den:
        z = num / den
        z2 = z * z
        return z * (1.0 - z2 * (1.0 / 3.0 - z2 * (0.2 - z2 * (1.0 / 7.0 - z2 * (1.0 / 9.0 - z2 / 11.0)))))
    return math.atan2(num, den)


@njit(cache=True, inline="always")
def disc_rect_area(a0, a1, b0, b1, r):
    """Exact area of the disc of radius ``r`` at the origin inside [a0, a1] x [b0, b1]."""
    if r <= 0.0:
        return 0.0
    na = 0.0 if a0 <= 0.0 <= a1 else min(a0 * a0, a1 * a1)
    nb = 0.0 if b0 <= 0.0 <= b1 else min(b0 * b0, b1 * b1)
    r2 = r * r
    if na + nb >= r2:
        return 0.0
    fa = max(a0 * a0, a1 * a1)
    fb = max(b0 * b0, b1 * b1)
    if fa + fb <= r2:
        return (a1 - a0) * (b1 - b0)
    return (_corner(a1, b1, r) - _corner(a0, b1, r)
            - _corner(a1, b0, r) + _corner(a0, b0, r))


@njit(cache=True)
def voxel_integral(x0, x1, y0, y1, za, zb, R, gl_nodes, gl_weights, brk):
    """Volume of the sphere (centre 0, radius R) inside [x0, x1] x [y0, y1] x [za, zb].

    The cross-section area A(z) (disc of radius sqrt(R^2 - z^2) inside the
    rectangle) is exact; along z the interval is split wherever the circle
    becomes tangent to an edge of the rectangle or passes one of its
    corners (the only places where A(z) is not smooth) and each piece is
    integrated with the Gauss-Legendre rule.  ``brk`` is scratch (>= 18).
    """
    R2 = R * R
    brk[0] = za
    nb = 1
    # r^2 = R^2 - z^2 spans [r2lo, r2hi] over the slab; only radii inside it break the slab
    r2lo = R2 - max(za * za, zb * zb)
    r2hi = R2 if za <= 0.0 <= zb else R2 - min(za * za, zb * zb)
    for c in range(8):
        if c == 0:
            rb2 = x0 * x0 if y0 <= 0.0 <= y1 else -1.0
        elif c == 1:
            rb2 = x1 * x1 if y0 <= 0.0 <= y1 else -1.0
        elif c == 2:
            rb2 = y0 * y0 if x0 <= 0.0 <= x1 else -1.0
        elif c == 3:
            rb2 = y1 * y1 if x0 <= 0.0 <= x1 else -1.0
        elif c == 4:
            rb2 = x0 * x0 + y0 * y0
        elif c == 5:
            rb2 = x1 * x1 + y0 * y0
        elif c == 6:
            rb2 = x0 * x0 + y1 * y1
        else:
            rb2 = x1 * x1 + y1 * y1
        if rb2 <= r2lo or rb2 >= r2hi:
            continue
        h = math.sqrt(R2 - rb2)
        for sgn in range(2):
            zz = h if sgn == 0 else -h
            if za < zz < zb:
                b = nb - 1
                while b >= 1 and brk[b] > zz:
                    brk[b + 1] = brk[b]
                    b -= 1
                brk[b + 1] = zz
                nb += 1
    brk[nb] = zb
    nq = gl_nodes.shape[0]
    acc = 0.0
    for s in range(nb):
        lo = brk[s]
        hi = brk[s + 1]
        if hi <= lo:
            continue
        half = 0.5 * (hi - lo)
        mid = 0.5 * (hi + lo)
        part = 0.0
        for q in range(nq):
            z = mid + half * gl_nodes[q]
            part += gl_weights[q] * disc_rect_area(x0, x1, y0, y1, math.sqrt(max(R2 - z * z, 0.0)))
        acc += half * part
    return acc


@njit(cache=True, parallel=True)
def bead_coverage(P, centres, radii, slab_start, slab_beads, origin, spacing,
                  gl_nodes, gl_weights, cue_level, cue_fraction):
    """Add the exact fraction of every voxel covered by the beads to ``P``.

    Parameters
    ----------
    P : float32 array (Z, Y, X)
        Accumulator, filled in place (coverage of overlapping beads adds up,
        then everything is clipped to [0, 1]).
    centres : float64 array (N, 3)
        Bead centres (z, y, x), micrometres, image frame.
    radii : float64 array (N,)
        Bead radii, micrometres.
    slab_start, slab_beads : int64 arrays
        CSR list: the beads touching slice k are
        ``slab_beads[slab_start[k]:slab_start[k + 1]]``.
    origin, spacing : float64 arrays (3,)
        Centre of voxel (0, 0, 0) and voxel size (dz, dy, dx), micrometres.
    gl_nodes, gl_weights : float64 arrays (Q,)
        Gauss-Legendre rule on [-1, 1] used along z between break points.
    cue_level, cue_fraction : float
        Lower-layer cue: a bead whose centre is below the slice's mid-plane has
        its darkness reduced by ``cue_level`` inside ``cue_fraction`` of its
        apparent radius there (0 switches it off).

    Notes
    -----
    The volume of a sphere inside a voxel is the integral of the exact
    disc-rectangle area of its cross-sections, split at its break points
    (:func:`voxel_integral`), taken along the axis most parallel to the
    sphere's surface at the voxel (z on the flanks, x or y near the poles),
    which keeps the number of pieces small.
    Voxels wholly inside a bead are set without any integral; voxels wholly
    outside are skipped.
    """
    for k in prange(P.shape[0]):
        brk = np.empty(18)
        _coverage_slice(P[k], k, centres, radii, slab_start, slab_beads, origin, spacing,
                        gl_nodes, gl_weights, cue_level, cue_fraction, brk)


@njit(cache=True, inline="always")
def _coverage_slice(S, k, centres, radii, slab_start, slab_beads, origin, spacing,
                    gl_nodes, gl_weights, cue_level, cue_fraction, brk):
    """Coverage of slice k into the (Y, X) array S (see :func:`bead_coverage`)."""
    ny, nx = S.shape
    oz, oy, ox = origin[0], origin[1], origin[2]
    dz, dy, dx = spacing[0], spacing[1], spacing[2]
    inv_vol = 1.0 / (dx * dy * dz)
    inv_area = 1.0 / (dx * dy)
    z0 = oz + (k - 0.5) * dz
    z1 = z0 + dz
    zmid = oz + k * dz
    for m in range(slab_start[k], slab_start[k + 1]):
        b = slab_beads[m]
        zc = centres[b, 0]
        yc = centres[b, 1]
        xc = centres[b, 2]
        R = radii[b]
        R2 = R * R
        za = max(z0, zc - R) - zc
        zb = min(z1, zc + R) - zc
        if zb <= za:
            continue
        dzf2 = max((z0 - zc) ** 2, (z1 - zc) ** 2)
        dzn2 = 0.0 if z0 <= zc <= z1 else min((z0 - zc) ** 2, (z1 - zc) ** 2)
        j_lo = max(0, int(math.ceil((yc - R - oy) / dy - 0.5)))
        j_hi = min(ny - 1, int(math.floor((yc + R - oy) / dy + 0.5)))
        for j in range(j_lo, j_hi + 1):
            y0 = oy + (j - 0.5) * dy - yc
            y1 = y0 + dy
            dyf2 = max(y0 * y0, y1 * y1)
            dyn2 = 0.0 if y0 <= 0.0 <= y1 else min(y0 * y0, y1 * y1)
            near2 = dzn2 + dyn2
            if near2 >= R2:
                continue
            xr = math.sqrt(R2 - near2)
            far2 = dzf2 + dyf2
            xin = math.sqrt(R2 - far2) if far2 < R2 else -1.0
            i_lo = max(0, int(math.ceil((xc - xr - ox) / dx - 0.5)))
            i_hi = min(nx - 1, int(math.floor((xc + xr - ox) / dx + 0.5)))
            for i in range(i_lo, i_hi + 1):
                x0 = ox + (i - 0.5) * dx - xc
                x1 = x0 + dx
                if max(-x0, x1) <= xin:
                    S[j, i] += 1.0
                    continue
                # integrate along the axis most parallel to the surface here (fewest break
                # points); the sphere is symmetric, so only the roles of the axes change
                sx = abs(x0 + 0.5 * dx) * dx / min(dy, dz)
                sy = abs(y0 + 0.5 * dy) * dy / min(dx, dz)
                sz = abs(0.5 * (z0 + z1) - zc) * dz / min(dx, dy)
                if sz <= sx and sz <= sy:
                    vol = voxel_integral(x0, x1, y0, y1, za, zb, R, gl_nodes, gl_weights, brk)
                elif sx <= sy:
                    vol = voxel_integral(y0, y1, za, zb, max(x0, -R), min(x1, R), R, gl_nodes, gl_weights, brk)
                else:
                    vol = voxel_integral(x0, x1, za, zb, max(y0, -R), min(y1, R), R, gl_nodes, gl_weights, brk)
                S[j, i] += vol * inv_vol
    if cue_level != 0.0:
        for m in range(slab_start[k], slab_start[k + 1]):
            b = slab_beads[m]
            zc = centres[b, 0]
            R = radii[b]
            h = zmid - zc
            if h <= 0.0 or h >= R:
                continue  # centre above the mid-plane (stays black) or plane misses it
            ri = cue_fraction * math.sqrt(R * R - h * h)
            yc = centres[b, 1]
            xc = centres[b, 2]
            j_lo = max(0, int(math.ceil((yc - ri - oy) / dy - 0.5)))
            j_hi = min(ny - 1, int(math.floor((yc + ri - oy) / dy + 0.5)))
            i_lo = max(0, int(math.ceil((xc - ri - ox) / dx - 0.5)))
            i_hi = min(nx - 1, int(math.floor((xc + ri - ox) / dx + 0.5)))
            for j in range(j_lo, j_hi + 1):
                y0 = oy + (j - 0.5) * dy - yc
                for i in range(i_lo, i_hi + 1):
                    x0 = ox + (i - 0.5) * dx - xc
                    a = disc_rect_area(x0, x0 + dx, y0, y0 + dy, ri) * inv_area
                    if a > 0.0:
                        S[j, i] -= cue_level * a
    for j in range(ny):
        for i in range(nx):
            v = S[j, i]
            if v > 1.0:
                S[j, i] = 1.0
            elif v < 0.0:
                S[j, i] = 0.0


@njit(cache=True, parallel=True)
def wall_coverage(G, origin_yx, spacing_yx, axis_yx, radius):
    """Fraction of each pixel outside a vertical cylinder (the container glass).

    Parameters
    ----------
    G : float32 array (Y, X)
        Filled in place with 1 - (area of the pixel inside the disc) / (pixel area).
    origin_yx, spacing_yx, axis_yx : float64 arrays (2,)
        Pixel (0, 0) centre, pixel size and cylinder axis (y, x), micrometres.
    radius : float
        Inner radius of the container, micrometres.
    """
    ny, nx = G.shape
    dy, dx = spacing_yx[0], spacing_yx[1]
    inv = 1.0 / (dx * dy)
    for j in prange(ny):
        y0 = origin_yx[0] + (j - 0.5) * dy - axis_yx[0]
        for i in range(nx):
            x0 = origin_yx[1] + (i - 0.5) * dx - axis_yx[1]
            G[j, i] = 1.0 - disc_rect_area(x0, x0 + dx, y0, y0 + dy, radius) * inv


# ----------------------------------------------------------------------------- shading + PSF
@njit(cache=True, inline="always")
def _reflect(t, n):
    """Index t folded into [0, n) with half-sample symmetric ('reflect') edges."""
    period = 2 * n
    t = t % period
    if t < 0:
        t += period
    if t >= n:
        t = period - 1 - t
    return t


@njit(cache=True, parallel=True)
def shade_and_blur_x(P, G, illum_z, lat_y, lat_x, lat_amp, bead_level, kern):
    """Turn coverage into fluorescence and blur it along x, in place.

    ``P[k, j, i] <- sum_t kern[t] * S[k, j, reflect(i + t - r)]`` with
    ``S = Iz[k] (1 + A ly[j] lx[i]) (1 - (1 - C) min(1, P + G[j, i]))``:
    the fluid is bright, beads (level C) and the glass outside the container
    are dark.  ``kern`` (odd length 2r + 1, sums to one) of length 1 means
    no blur.
    """
    nk = kern.shape[0]
    for k in prange(P.shape[0]):
        row = np.empty(P.shape[2] + nk, dtype=np.float32)
        _shade_blur_x_slice(P[k], G, illum_z[k], lat_y, lat_x, lat_amp, bead_level, kern, row)


@njit(cache=True, inline="always")
def _shade_blur_x_slice(S, G, iz, lat_y, lat_x, lat_amp, bead_level, kern, row):
    """Shade one (Y, X) slice and blur its rows along x (see :func:`shade_and_blur_x`)."""
    ny, nx = S.shape
    nk = kern.shape[0]
    r = nk // 2
    for j in range(ny):
        lj = lat_amp * lat_y[j]
        for i in range(nx):
            d = S[j, i] + G[j, i]
            if d > 1.0:
                d = 1.0
            row[i + r] = iz * (1.0 + lj * lat_x[i]) * (1.0 - (1.0 - bead_level) * d)
        if r == 0:
            for i in range(nx):
                S[j, i] = row[i]
            continue
        for t in range(r):
            row[t] = row[_reflect(t - r, nx) + r]
            row[nx + r + t] = row[_reflect(nx + t, nx) + r]
        for i in range(nx):
            S[j, i] = 0.0
        for t in range(nk):
            w = kern[t]
            for i in range(nx):
                S[j, i] += w * row[i + t]


@njit(cache=True, parallel=True)
def blur_y(A, kern):
    """Convolve along y in place with reflect edges (kern of odd length, normalised)."""
    for k in prange(A.shape[0]):
        buf = np.empty((A.shape[1], A.shape[2]), dtype=np.float32)
        _blur_y_slice(A[k], kern, buf)


@njit(cache=True, inline="always")
def _blur_y_slice(S, kern, buf):
    """Blur one (Y, X) slice along y in place, ``buf`` (Y, X) scratch."""
    ny, nx = S.shape
    nk = kern.shape[0]
    r = nk // 2
    for j in range(ny):
        for i in range(nx):
            buf[j, i] = 0.0
        for t in range(nk):
            jj = _reflect(j + t - r, ny)
            w = kern[t]
            for i in range(nx):
                buf[j, i] += w * S[jj, i]
    for j in range(ny):
        for i in range(nx):
            S[j, i] = buf[j, i]


@njit(cache=True, parallel=True)
def coverage_shade_blur_xy(P, G, centres, radii, slab_start, slab_beads, origin, spacing, gl_nodes, gl_weights,
                           cue_level, cue_fraction, illum_z, lat_y, lat_x, lat_amp, bead_level, kx, ky):
    """Fused :func:`bead_coverage`, :func:`shade_and_blur_x` and :func:`blur_y`, one slice at a time.

    Each slice stays in cache from its coverage to its blurred fluorescence;
    the result equals the three kernels run one after the other.
    """
    nz, ny, nx = P.shape
    for k in prange(nz):
        brk = np.empty(18)
        row = np.empty(nx + kx.shape[0], dtype=np.float32)
        buf = np.empty((ny, nx), dtype=np.float32)
        S = P[k]
        _coverage_slice(S, k, centres, radii, slab_start, slab_beads, origin, spacing,
                        gl_nodes, gl_weights, cue_level, cue_fraction, brk)
        _shade_blur_x_slice(S, G, illum_z[k], lat_y, lat_x, lat_amp, bead_level, kx, row)
        if ky.shape[0] > 1:
            _blur_y_slice(S, ky, buf)


@njit(cache=True, parallel=True)
def blur_z(A, kern):
    """Convolve along z in place with reflect edges (kern of odd length, normalised)."""
    nz, ny, nx = A.shape
    nk = kern.shape[0]
    r = nk // 2
    for j in prange(ny):
        buf = np.empty((nz, nx), dtype=np.float32)
        for k in range(nz):
            for i in range(nx):
                buf[k, i] = 0.0
            for t in range(nk):
                kk = _reflect(k + t - r, nz)
                w = kern[t]
                for i in range(nx):
                    buf[k, i] += w * A[kk, j, i]
        for k in range(nz):
            for i in range(nx):
                A[k, j, i] = buf[k, i]


# ----------------------------------------------------------------------------- detector
@njit(cache=True, inline="always")
def _mix(z):
    """splitmix64 finaliser: a bijective hash of a uint64."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit(cache=True, inline="always")
def _uniform(state):
    """Next (state, u) of a splitmix64 stream; u in the open interval (0, 1)."""
    state = state + _GOLDEN
    u = (np.float64(_mix(state) >> _S11) + 0.5) * _INV53
    return state, u


@njit(cache=True, inline="always")
def poisson_sample(lam, state, logfact):
    """One Poisson deviate of mean ``lam`` from the stream ``state``.

    Returns ``(k, state)``.  Multiplication (inversion) method below 10,
    Hoermann's PTRS transformed rejection above (the algorithm numpy uses),
    with log k! from the table ``logfact`` where it reaches.
    """
    if lam <= 0.0:
        return 0.0, state
    if lam < 10.0:
        enlam = math.exp(-lam)
        x = 0.0
        prod = 1.0
        while True:
            state, u = _uniform(state)
            prod *= u
            if prod > enlam:
                x += 1.0
            else:
                return x, state
    slam = math.sqrt(lam)
    b = 0.931 + 2.53 * slam
    a = -0.059 + 0.02483 * b
    vr = 0.9277 - 3.6224 / (b - 2.0)
    while True:
        state, u = _uniform(state)
        state, v = _uniform(state)
        u -= 0.5
        us = 0.5 - abs(u)
        kk = math.floor((2.0 * a / us + b) * u + lam + 0.43)
        if us >= 0.07 and v <= vr:
            return float(kk), state
        if kk < 0 or (us < 0.013 and v > us):
            continue
        invalpha = 1.1239 + 1.1328 / (b - 3.4)
        lf = logfact[kk] if kk < logfact.shape[0] else math.lgamma(kk + 1.0)
        if math.log(v * invalpha / (a / (us * us) + b)) <= -lam + kk * math.log(lam) - lf:
            return float(kk), state


@njit(cache=True, inline="always")
def poisson_split(lam, state, logfact, cdf, off, length, guide, scale, G):
    """Poisson deviate as Poisson(m / scale) + Poisson(lam - m / scale), m = floor(lam * scale).

    The first part is drawn by inversion from tabulated CDFs (``cdf`` from
    ``off[m]``, ``length[m]`` entries, a guide table of ``G`` entries per m),
    the small remainder (below 1 / scale) by inversion, usually accepted as 0
    without an exponential.  The sum of independent Poisson deviates is
    Poisson of the summed mean, so the result is exact.  Means beyond the
    tables fall back to :func:`poisson_sample`.
    """
    if lam <= 0.0:
        return 0.0, state
    m = int(lam * scale)
    if m >= off.shape[0]:
        return poisson_sample(lam, state, logfact)
    k = 0
    if m > 0:
        state, u = _uniform(state)
        o = off[m]
        k = guide[m * G + int(u * G)]
        last = length[m] - 1
        while k < last and cdf[o + k] < u:
            k += 1
    d = lam - m / scale
    if d > 0.0:
        state, u = _uniform(state)
        if u <= 1.0 - d:  # 1 - d <= exp(-d) = P(0): accept 0 without the exponential
            return float(k), state
        p = math.exp(-d)
        F = p
        j = 0
        while u > F and j < 40:
            j += 1
            p *= d / j
            F += p
        k += j
    return float(k), state


def ziggurat_tables():
    """Tables (kn, wn, fn) of Marsaglia & Tsang's 128-strip normal ziggurat (J. Stat. Soft. 5, 8, 2000)."""
    m1 = 2147483648.0
    dn = 3.442619855899
    tn = dn
    vn = 9.91256303526217e-3
    kn = np.zeros(128)
    wn = np.zeros(128)
    fn = np.zeros(128)
    q = vn / math.exp(-0.5 * dn * dn)
    kn[0] = (dn / q) * m1
    kn[1] = 0.0
    wn[0] = q / m1
    wn[127] = dn / m1
    fn[0] = 1.0
    fn[127] = math.exp(-0.5 * dn * dn)
    for i in range(126, 0, -1):
        dn = math.sqrt(-2.0 * math.log(vn / dn + math.exp(-0.5 * dn * dn)))
        kn[i + 1] = (dn / tn) * m1
        tn = dn
        fn[i] = math.exp(-0.5 * dn * dn)
        wn[i] = dn / m1
    return kn, wn, fn


_S32 = np.uint64(32)
_M127 = np.uint64(127)


@njit(cache=True, inline="always")
def _normal(state, kn, wn, fn):
    """One standard normal deviate (ziggurat; index and value from separate bits of one draw)."""
    while True:
        state = state + _GOLDEN
        z = _mix(state)
        iz = np.int64(z & _M127)
        hz = np.float64(np.int64(z >> _S32) - 2147483648)
        if abs(hz) < kn[iz]:
            return hz * wn[iz], state
        if iz == 0:  # tail beyond r, Marsaglia's exponential method
            r = 3.442619855899
            while True:
                state, u1 = _uniform(state)
                state, u2 = _uniform(state)
                x = -math.log(u1) / r
                y = -math.log(u2)
                if y + y >= x * x:
                    break
            return (r + x if hz > 0 else -r - x), state
        x = hz * wn[iz]
        state, u = _uniform(state)
        if fn[iz] + u * (fn[iz - 1] - fn[iz]) < math.exp(-0.5 * x * x):
            return x, state


@njit(cache=True, parallel=True)
def detect(M, out, key, photons, background, gain, read_noise, offset, vmax, noise, rounding, logfact,
           cdf, off, length, guide, scale, G, kn, wn, fn):
    """Detector: photons, shot noise, read noise, gain, offset, rounding, saturation.

    Parameters
    ----------
    M : float32 array (Z, Y, X)
        Blurred fluorescence in fluid units (1 = unattenuated fluid).
    out : array (Z, Y, X)
        Output (uint8, uint16 or float32), filled in place with
        ``clip(round(offset + gain (Poisson(photons (M + background)) + read_noise N)), 0, vmax)``.
    key : uint64
        Stream key of this image (from the seed and the tap).  Row (k, j)
        draws from its own splitmix64 stream seeded with
        ``mix(key ^ (k Y + j + 1) golden)``, so the result does not depend on
        the number of threads.
    photons : float
        Mean photons detected from one fluid voxel at unit illumination.
    background : float
        Uniform background, fluid units, added after the blur.
    gain, read_noise, offset, vmax : float
        ADU per photo-electron, read noise (electrons rms), offset (ADU),
        saturation (ADU).
    noise, rounding : bool
        Draw shot and read noise; round to integers.
    logfact : float64 array
        ``log(k!)`` for k = 0, 1, ... (speeds up the Poisson rejection step).
    cdf, off, length, guide, scale, G
        Poisson CDF tables of the means m / scale (see :func:`poisson_split`).
    kn, wn, fn
        Ziggurat tables of the read-noise normal deviates (:func:`ziggurat_tables`).
    """
    nz, ny, nx = M.shape
    for k in prange(nz):
        lam = np.empty(nx)
        cnt = np.empty(nx)
        for j in range(ny):
            _detect_row(M[k, j], out[k, j], k * ny + j, key, photons, background, gain, read_noise, offset, vmax,
                        noise, rounding, logfact, cdf, off, length, guide, scale, G, kn, wn, fn, lam, cnt)


@njit(cache=True, inline="always")
def _detect_row(mrow, orow, row_index, key, photons, background, gain, read_noise, offset, vmax, noise, rounding,
                logfact, cdf, off, length, guide, scale, G, kn, wn, fn, lam, cnt):
    """Detector on one image row (see :func:`detect`); ``lam``, ``cnt`` scratch of the row length."""
    nx = mrow.shape[0]
    for i in range(nx):
        lam[i] = photons * (mrow[i] + background)
    if noise:
        # one stream per row: reproducible whatever the number of threads
        state = _mix(key ^ (np.uint64(row_index + 1) * _GOLDEN))
        for i in range(nx):
            n, state = poisson_split(lam[i], state, logfact, cdf, off, length, guide, scale, G)
            cnt[i] = n
        if read_noise > 0.0:
            for i in range(nx):
                g, state = _normal(state, kn, wn, fn)
                cnt[i] += read_noise * g
    else:
        for i in range(nx):
            cnt[i] = lam[i]
    for i in range(nx):
        v = offset + gain * cnt[i]
        if rounding:
            v = math.floor(v + 0.5)
        v = min(max(v, 0.0), vmax)
        orow[i] = v


@njit(cache=True, parallel=True)
def blur_z_detect(A, out, k_lo, j_lo, i_lo, kern, key, photons, background, gain, read_noise, offset, vmax, noise,
                  rounding, logfact, cdf, off, length, guide, scale, G, kn, wn, fn):
    """Fused :func:`blur_z` and :func:`detect`: out[k, j, i] is the detected voxel
    ``(k_lo + k, j_lo + j, i_lo + i)`` of A blurred along z.

    Works on one (Z, X) plane per y row, so each plane is blurred and
    detected while in cache.  The noise streams are those of :func:`detect`
    on the cropped ``A[k_lo:, j_lo:, i_lo:]`` of ``out``'s shape: the result is identical.
    ``A`` may extend beyond ``out`` by a margin (the PSF support) so that the
    border voxels see the beads outside the field of view, as a microscope does.
    """
    nz = A.shape[0]
    no, ny, nx = out.shape
    nk = kern.shape[0]
    r = nk // 2
    for j in prange(ny):
        buf = np.empty(nx, dtype=np.float32)
        lam = np.empty(nx)
        cnt = np.empty(nx)
        ja = j_lo + j
        for ko in range(no):
            k = k_lo + ko
            if nk > 1:
                for i in range(nx):
                    buf[i] = 0.0
                for t in range(nk):
                    kk = _reflect(k + t - r, nz)
                    w = kern[t]
                    for i in range(nx):
                        buf[i] += w * A[kk, ja, i_lo + i]
            else:
                for i in range(nx):
                    buf[i] = A[k, ja, i_lo + i]
            _detect_row(buf, out[ko, j], ko * ny + j, key, photons, background, gain, read_noise, offset, vmax,
                        noise, rounding, logfact, cdf, off, length, guide, scale, G, kn, wn, fn, lam, cnt)
