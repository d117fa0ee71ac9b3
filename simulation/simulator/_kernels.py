"""Numba kernels of the tap simulator (plain arrays in, plain arrays out; units of R).

Nothing here validates its arguments: :mod:`tapjump.simulation.simulator.tap` does that.  Every
kernel is serial, so results never depend on the number of numba threads; the
only randomness is :func:`uniform`, a counter-based hash of
``(seed, stream, a, b)``, so a run is reproducible from its seed whatever order
or process computes it.

Where :func:`settle`'s time goes: a late tap of a full run (N = 4096, 32 R floor,
noise 0.01) makes ~2.2e5 sphere visits in ~115 sweeps, so the cost is the work
per visit, not the per-sweep scans.  Each visit takes its candidates from a
per-sphere neighbour list (radius reach + ``LIST_SKIN``), filtered with the
distance test and sorted into the order a 27-cell scan meets them, so every
move sees exactly the candidates, in exactly the order, of the cell scan (the
results are bit-identical to it).  The cell list is rebuilt only after a sweep
in which some sphere changed cell, the candidates' separations are computed
once per visit, the noise hash's per-sweep part once per sweep, and a
re-projection pass that found no overlap skips the overlap re-check.  Measured
speeds are in ``docs/simulation.md``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)

#: Random streams (the second counter of :func:`uniform`).
STREAM_GAS = 1
STREAM_NOISE = 2
STREAM_INHIBIT = 3

#: Contact tolerance: |r_ij| < 2 (1 + CONTACT_TOL) is a contact (relative).
CONTACT_TOL = 1e-9
#: A pair closer than 2 (1 - OVERLAP_TOL) after a move makes the move be undone.
OVERLAP_TOL = 1e-11
#: |v*| below this (fraction of g) means the sphere is supported.
V_TOL = 1e-10
#: Moves shorter than this (R) count as no move.
MOVE_TOL = 1e-13
#: Skin of the neighbour lists that give :func:`settle` its candidates (R): 0.3 / 0.5 / 0.8 / 1.2
#: cost 0.59 / 0.58 / 0.56 / 0.61 of the plain cell scan per tap (late taps of the full run).
LIST_SKIN = 0.8
#: Places per neighbour list (an overflow switches the lists off for the call: never seen).
LIST_MAX = 64
#: ``settle``'s ``roll``: a moving sphere advances by s (constant speed, the default) ...
ROLL_CONSTANT = 0
#: ... or by s |v*| (speed proportional to the tangential component of gravity).
ROLL_PROPORTIONAL = 1
#: SimConfig.roll names of the codes above.
ROLL_CODES = {"constant": ROLL_CONSTANT, "proportional": ROLL_PROPORTIONAL}


@njit(cache=True, inline="always")
def _mix(x):
    x = (x ^ (x >> _S30)) * _M1
    x = (x ^ (x >> _S27)) * _M2
    return x ^ (x >> _S31)


@njit(cache=True)
def uniform(seed, stream, a, b, c):
    """Uniform number in (0, 1) from the counters (splitmix64 finaliser, 53 bits)."""
    h = _mix(np.uint64(seed) + _GOLDEN)
    h = _mix(h ^ (np.uint64(stream) * _GOLDEN))
    h = _mix(h ^ (np.uint64(a) + _GOLDEN))
    h = _mix(h ^ (np.uint64(b) * _M1 + _GOLDEN))
    h = _mix(h ^ (np.uint64(c) * _M2 + _GOLDEN))
    return ((h >> _S11).item() + 0.5) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def _uniform_prefix(seed, stream, a, b):
    """The part of :func:`uniform` that does not depend on its last counter ``c``."""
    h = _mix(np.uint64(seed) + _GOLDEN)
    h = _mix(h ^ (np.uint64(stream) * _GOLDEN))
    h = _mix(h ^ (np.uint64(a) + _GOLDEN))
    return _mix(h ^ (np.uint64(b) * _M1 + _GOLDEN))


@njit(cache=True, inline="always")
def _uniform_tail(h, c):
    """``uniform(seed, stream, a, b, c)`` from ``h = _uniform_prefix(seed, stream, a, b)`` (same bits)."""
    h = _mix(h ^ (np.uint64(c) * _M2 + _GOLDEN))
    return ((h >> _S11).item() + 0.5) * (1.0 / 9007199254740992.0)


@njit(cache=True, inline="always")
def _wrap_d(d, L):
    if d > 0.5 * L:
        return d - L
    if d < -0.5 * L:
        return d + L
    return d


@njit(cache=True, inline="always")
def _cell_of(x, y, z, cs, nc, nz):
    """Cell (ix, iy, iz) of a centre, clamped to the nc x nc x nz grid of side cs."""
    ix = min(max(int(x / cs), 0), nc - 1)
    iy = min(max(int(y / cs), 0), nc - 1)
    iz = min(max(int(z / cs), 0), nz - 1)
    return ix, iy, iz


@njit(cache=True)
def build_cells(pos, L, nc, cs, zmax_cells):
    """Counting-sort the spheres into columns ``nc x nc`` and layers of side ``cs``.

    Returns ``(start, items, cell_of, nz)``; cells are numbered
    ``(iz * nc + iy) * nc + ix`` so walking them in order goes bottom to top.
    """
    n = pos.shape[0]
    zmax = 0.0
    for i in range(n):
        if pos[i, 2] > zmax:
            zmax = pos[i, 2]
    nz = int(zmax / cs) + 1
    if nz > zmax_cells:
        nz = zmax_cells
    ncell = nc * nc * nz
    cell_of = np.empty(n, np.int64)
    count = np.zeros(ncell + 1, np.int64)
    for i in range(n):
        ix, iy, iz = _cell_of(pos[i, 0], pos[i, 1], pos[i, 2], cs, nc, nz)
        c = (iz * nc + iy) * nc + ix
        cell_of[i] = c
        count[c + 1] += 1
    for c in range(ncell):
        count[c + 1] += count[c]
    start = count.copy()
    fill = count[:-1].copy()
    items = np.empty(n, np.int64)
    for i in range(n):
        c = cell_of[i]
        items[fill[c]] = i
        fill[c] += 1
    return start, items, cell_of, nz


@njit(cache=True)
def _gather(i, pos, L, nc, nz, start, items, cell_of, rcut2, cand, maxc):
    """Indices of spheres within sqrt(rcut2) of sphere i (minimum image); returns the count."""
    c = cell_of[i]
    ix = c % nc
    iy = (c // nc) % nc
    iz = c // (nc * nc)
    xi = pos[i, 0]
    yi = pos[i, 1]
    zi = pos[i, 2]
    m = 0
    for ddz in range(-1, 2):
        jz = iz + ddz
        if jz < 0 or jz >= nz:
            continue
        for ddy in range(-1, 2):
            jy = iy + ddy
            if jy < 0:
                jy += nc
            elif jy >= nc:
                jy -= nc
            for ddx in range(-1, 2):
                jx = ix + ddx
                if jx < 0:
                    jx += nc
                elif jx >= nc:
                    jx -= nc
                cc = (jz * nc + jy) * nc + jx
                for q in range(start[cc], start[cc + 1]):
                    k = items[q]
                    if k == i:
                        continue
                    dx = _wrap_d(xi - pos[k, 0], L)
                    dy = _wrap_d(yi - pos[k, 1], L)
                    dz = zi - pos[k, 2]
                    if dx * dx + dy * dy + dz * dz < rcut2 and m < maxc:
                        cand[m] = k
                        m += 1
    return m


@njit(cache=True)
def _build_sorted(pos, nc, cs, start, items, slot, cix, ciy, ciz, xs, ys, zs):
    """:func:`build_cells` into preallocated arrays, with each sphere's cell and the centres in cell order.

    Same cells and the same order in ``items`` as :func:`build_cells` (cell
    ``(iz * nc + iy) * nc + ix``, each cell's spheres by index); ``start``
    needs ``nc * nc * nz + 1`` places for this call's tallest pile.  Fills
    ``slot[i]`` (sphere i's place in ``items``), its cell ``cix, ciy, ciz[i]``
    and ``xs, ys, zs[slot[i]]`` = its centre.  Returns the number of layers nz.
    """
    n = pos.shape[0]
    zmax = 0.0
    for i in range(n):
        if pos[i, 2] > zmax:
            zmax = pos[i, 2]
    nz = int(zmax / cs) + 1
    ncell = nc * nc * nz
    if ncell + 1 > start.shape[0]:
        return -nz
    for c in range(ncell + 1):
        start[c] = 0
    for i in range(n):
        ix, iy, iz = _cell_of(pos[i, 0], pos[i, 1], pos[i, 2], cs, nc, nz)
        cix[i] = ix
        ciy[i] = iy
        ciz[i] = iz
        start[(iz * nc + iy) * nc + ix + 1] += 1
    for c in range(ncell):
        start[c + 1] += start[c]
    for i in range(n):
        c = (ciz[i] * nc + ciy[i]) * nc + cix[i]
        q = start[c]
        start[c] = q + 1
        items[q] = i
        slot[i] = q
        xs[q] = pos[i, 0]
        ys[q] = pos[i, 1]
        zs[q] = pos[i, 2]
    for c in range(ncell, 0, -1):  # start[c] is now the end of cell c
        start[c] = start[c - 1]
    start[0] = 0
    return nz


@njit(cache=True, inline="always")
def _scan_range(q0, q1, qi, xi, yi, zi, xs, ys, zs, items, L, rcut2, cand, gx, gy, gz, gr2, m, maxc):
    # branch-free: every sphere is written at place m, m advances only for a kept one
    # (the buffers have maxc + 1 places; the first maxc in scan order are kept, as in _gather)
    for q in range(q0, q1):
        dx = _wrap_d(xi - xs[q], L)
        dy = _wrap_d(yi - ys[q], L)
        dz = zi - zs[q]
        r2 = dx * dx + dy * dy + dz * dz
        keep = (r2 < rcut2) & (q != qi) & (m < maxc)
        cand[m] = items[q]
        gx[m] = dx
        gy[m] = dy
        gz[m] = dz
        gr2[m] = r2
        m += np.int64(keep)
    return m


@njit(cache=True, inline="always")
def _gather_cells(i, pos, L, nc, nz, start, items, slot, cix, ciy, ciz, xs, ys, zs, rcut2,
                  cand, gx, gy, gz, gr2, maxc):
    """:func:`_gather` on the cell-ordered copies: the same candidates in the same order.

    Also returns each candidate's separation (``gx, gy, gz``: minimum image of
    r_i - r_k, ``gr2`` its square, computed exactly as :func:`_gather` and the
    contact tests do).  The three cells of a row (x offsets -1, 0, +1) are
    consecutive in ``items`` unless the row wraps, so a row is one or two ranges.
    """
    ix = cix[i]
    iy = ciy[i]
    iz = ciz[i]
    qi = slot[i]
    xi = pos[i, 0]
    yi = pos[i, 1]
    zi = pos[i, 2]
    m = 0
    for ddz in range(-1, 2):
        jz = iz + ddz
        if jz < 0 or jz >= nz:
            continue
        for ddy in range(-1, 2):
            jy = iy + ddy
            if jy < 0:
                jy += nc
            elif jy >= nc:
                jy -= nc
            row = (jz * nc + jy) * nc
            if ix == 0:
                m = _scan_range(start[row + nc - 1], start[row + nc], qi, xi, yi, zi, xs, ys, zs, items,
                                L, rcut2, cand, gx, gy, gz, gr2, m, maxc)
                m = _scan_range(start[row], start[row + 2], qi, xi, yi, zi, xs, ys, zs, items,
                                L, rcut2, cand, gx, gy, gz, gr2, m, maxc)
            elif ix == nc - 1:
                m = _scan_range(start[row + nc - 2], start[row + nc], qi, xi, yi, zi, xs, ys, zs, items,
                                L, rcut2, cand, gx, gy, gz, gr2, m, maxc)
                m = _scan_range(start[row], start[row + 1], qi, xi, yi, zi, xs, ys, zs, items,
                                L, rcut2, cand, gx, gy, gz, gr2, m, maxc)
            else:
                m = _scan_range(start[row + ix - 1], start[row + ix + 2], qi, xi, yi, zi, xs, ys, zs,
                                items, L, rcut2, cand, gx, gy, gz, gr2, m, maxc)
    return m


@njit(cache=True, inline="always")
def _scan_key(k, ix, iy, iz, nc, n, cix, ciy, ciz):
    """Place of sphere k in :func:`_gather`'s scan around the cell (ix, iy, iz), -1 outside its 27 cells.

    Layer offset, then row offset, then column offset (each -1, 0, +1, x and y
    periodic), then index: the order :func:`_gather` meets the spheres in.
    """
    h = nc // 2
    ox = cix[k] - ix
    ox += nc * (np.int64(ox < -h) - np.int64(ox > h))
    oy = ciy[k] - iy
    oy += nc * (np.int64(oy < -h) - np.int64(oy > h))
    oz = ciz[k] - iz
    if ox < -1 or ox > 1 or oy < -1 or oy > 1 or oz < -1 or oz > 1:
        return -1
    return (((oz + 1) * 3 + oy + 1) * 3 + ox + 1) * n + k


@njit(cache=True)
def _rebuild_list(i, L, nc, cs, nz, start, items, slot, cix, ciy, ciz, xs, ys, zs, rv2, reach, nbr, cnt,
                  dirty):
    """Neighbour list of sphere i: every sphere within sqrt(rv2) now; i is added to their lists.

    Scans the cells (of the sweep's start) that meet the cube of half side
    ``reach`` around i's centre: ``reach`` is the list radius plus the
    longest move a sphere can have made since the cells were built (i has not
    moved since then; the others at most once), so no sphere within the list
    radius is missed.  Needs 2 reach + cs <= L (no cell twice).  A partner
    whose list is full is marked ``dirty`` (rebuilt before its next use).
    Returns False if i's own list overflowed (the lists must then not be used).
    """
    maxn = nbr.shape[1]
    qi = slot[i]
    xi = xs[qi]
    yi = ys[qi]
    zi = zs[qi]
    lox = int(np.floor((xi - reach) / cs))
    hix = int(np.floor((xi + reach) / cs))
    loy = int(np.floor((yi - reach) / cs))
    hiy = int(np.floor((yi + reach) / cs))
    loz = int(np.floor((zi - reach) / cs))
    hiz = int(np.floor((zi + reach) / cs))
    if loz < 0:
        loz = 0
    if hiz > nz - 1:
        hiz = nz - 1
    # the x cells as one or two contiguous ranges [a0, b0), [a1, b1)
    a1 = 0
    b1 = 0
    if lox < 0:
        a0 = lox + nc
        b0 = nc
        b1 = hix + 1
    elif hix >= nc:
        a0 = lox
        b0 = nc
        b1 = hix + 1 - nc
    else:
        a0 = lox
        b0 = hix + 1
    m = 0
    ok = True
    for jz in range(loz, hiz + 1):
        for jy0 in range(loy, hiy + 1):
            jy = jy0
            if jy < 0:
                jy += nc
            elif jy >= nc:
                jy -= nc
            row = (jz * nc + jy) * nc
            for part in range(2):
                if part == 0:
                    q0 = start[row + a0]
                    q1 = start[row + b0]
                else:
                    q0 = start[row + a1]
                    q1 = start[row + b1]
                for q in range(q0, q1):
                    dx = _wrap_d(xi - xs[q], L)
                    dy = _wrap_d(yi - ys[q], L)
                    dz = zi - zs[q]
                    if dx * dx + dy * dy + dz * dz < rv2 and q != qi:
                        k = items[q]
                        if m < maxn:
                            nbr[i, m] = k
                            m += 1
                        else:
                            ok = False
                        # symmetric: i into k's list
                        present = False
                        for p in range(cnt[k]):
                            if nbr[k, p] == i:
                                present = True
                                break
                        if not present:
                            if cnt[k] < maxn:
                                nbr[k, cnt[k]] = i
                                cnt[k] += 1
                            else:
                                dirty[k] = 1
    # keep the list in scan order (the gathers then sort almost nothing)
    ix = cix[i]
    iy = ciy[i]
    iz = ciz[i]
    n = xs.shape[0]
    for q in range(1, m):
        k = nbr[i, q]
        kv = _scan_key(k, ix, iy, iz, nc, n, cix, ciy, ciz)
        kv = kv if kv >= 0 else 1 << 62
        p = q
        while p > 0:
            kp = _scan_key(nbr[i, p - 1], ix, iy, iz, nc, n, cix, ciy, ciz)
            kp = kp if kp >= 0 else 1 << 62
            if kp <= kv:
                break
            nbr[i, p] = nbr[i, p - 1]
            p -= 1
        nbr[i, p] = k
    cnt[i] = m
    dirty[i] = 0
    return ok


@njit(cache=True, inline="always")
def _gather_list(i, pos, L, nc, n, nbr, cnt, cix, ciy, ciz, rcut2, cand, gx, gy, gz, gr2, keys, maxc):
    """:func:`_gather`'s candidates from i's neighbour list: the same spheres in the same order.

    The list holds every sphere within reach (and some farther ones): those
    within sqrt(rcut2) (the same test, same arithmetic) whose cell at the
    sweep's start is one of the 27 around i's (always, given the cell side;
    checked anyway) are kept and sorted by :func:`_scan_key`.  Fills the
    separations like :func:`_gather_cells`.  The buffers need cnt[i] + 1 places.
    """
    xi = pos[i, 0]
    yi = pos[i, 1]
    zi = pos[i, 2]
    m = 0
    for q in range(cnt[i]):  # branch-free filter: write at m, advance for a kept one
        k = nbr[i, q]
        dx = _wrap_d(xi - pos[k, 0], L)
        dy = _wrap_d(yi - pos[k, 1], L)
        dz = zi - pos[k, 2]
        r2 = dx * dx + dy * dy + dz * dz
        cand[m] = k
        gx[m] = dx
        gy[m] = dy
        gz[m] = dz
        gr2[m] = r2
        m += np.int64(r2 < rcut2)
    ix = cix[i]
    iy = ciy[i]
    iz = ciz[i]
    # insertion sort by scan place (the lists are kept in that order, so this rarely moves anything)
    mm = 0
    for q in range(m):
        kv = _scan_key(cand[q], ix, iy, iz, nc, n, cix, ciy, ciz)
        if kv < 0:
            continue  # outside the 27 cells: _gather would not see it
        k = cand[q]
        dx = gx[q]
        dy = gy[q]
        dz = gz[q]
        r2 = gr2[q]
        p = mm
        while p > 0 and keys[p - 1] > kv:
            keys[p] = keys[p - 1]
            cand[p] = cand[p - 1]
            gx[p] = gx[p - 1]
            gy[p] = gy[p - 1]
            gz[p] = gz[p - 1]
            gr2[p] = gr2[p - 1]
            p -= 1
        keys[p] = kv
        cand[p] = k
        gx[p] = dx
        gy[p] = dy
        gz[p] = dz
        gr2[p] = r2
        mm += 1
    if mm > maxc:
        mm = maxc
    return mm


@njit(cache=True, inline="always")
def descent_direction(nrm, m, out, act):
    """Constrained steepest descent v* = argmin |v - g|^2 subject to n_k . v >= 0.

    ``nrm[:m]`` are unit contact normals pointing from the partner to the
    sphere, g = (0, 0, -1).  The minimiser is the projection of g on the face
    of the feasible cone it falls in; it is found by enumerating the active
    sets of size 0 (free fall), 1 (rolling on one sphere) and 2 (rolling in
    the groove of two); the cheapest feasible candidate is the optimum.  If
    none is feasible v* = 0 and the sphere is supported (the vertical lies in
    the cone of its contact normals).  Writes v* into ``out`` and the active
    set into ``act`` (``act[0]`` = 0 free fall or supported, 1 one contact
    ``act[1]``, 2 the groove of ``act[1]`` and ``act[2]``); returns |v*|.
    """
    act[0] = 0
    act[1] = -1
    act[2] = -1
    tol = -1e-12
    free = True
    for k in range(m):
        if nrm[k, 2] > 1e-12:
            free = False
            break
    if free:
        out[0] = 0.0
        out[1] = 0.0
        out[2] = -1.0
        return 1.0
    best = 2.0
    ba = -1
    bb = -1
    bx = 0.0
    by = 0.0
    bz = 0.0
    for a in range(m):
        nz = nrm[a, 2]
        if nz <= 0.0:
            continue
        cost = nz * nz
        if cost >= best:
            continue
        vx = nz * nrm[a, 0]
        vy = nz * nrm[a, 1]
        vz = -1.0 + nz * nz
        ok = True
        for k in range(m):
            if k != a and nrm[k, 0] * vx + nrm[k, 1] * vy + nrm[k, 2] * vz < tol:
                ok = False
                break
        if ok:
            best = cost
            ba = a
            bx = vx
            by = vy
            bz = vz
    for a in range(m):
        for b in range(a + 1, m):
            tx = nrm[a, 1] * nrm[b, 2] - nrm[a, 2] * nrm[b, 1]
            ty = nrm[a, 2] * nrm[b, 0] - nrm[a, 0] * nrm[b, 2]
            tz = nrm[a, 0] * nrm[b, 1] - nrm[a, 1] * nrm[b, 0]
            tn2 = tx * tx + ty * ty + tz * tz
            if tn2 < 1e-18:
                continue
            if 1.0 - tz * tz / tn2 >= best:
                continue
            tn = np.sqrt(tn2)
            tx /= tn
            ty /= tn
            tz /= tn
            cost = 1.0 - tz * tz
            if cost >= best:
                continue
            vx = -tz * tx
            vy = -tz * ty
            vz = -tz * tz
            ok = True
            for k in range(m):
                if nrm[k, 0] * vx + nrm[k, 1] * vy + nrm[k, 2] * vz < tol:
                    ok = False
                    break
            if ok:
                best = cost
                ba = a
                bb = b
                bx = vx
                by = vy
                bz = vz
    if best >= 1.0 + 1e-15 or best == 2.0:
        out[0] = 0.0
        out[1] = 0.0
        out[2] = 0.0
        return 0.0
    out[0] = bx
    out[1] = by
    out[2] = bz
    act[0] = 1 if bb < 0 else 2
    act[1] = ba
    act[2] = bb
    return np.sqrt(bx * bx + by * by + bz * bz)


@njit(cache=True)
def build_verlet(pos, L, rv, maxn):
    """Verlet lists: the spheres within ``rv`` of each sphere (minimum image), in rows of ``nbr``.

    Returns ``(nbr, cnt, ok)``; ``ok`` is False if some sphere has more than
    ``maxn`` neighbours (the lists are then incomplete and must not be used).
    """
    n = pos.shape[0]
    nc = int(L / rv)
    cs = L / nc
    start, items, cell_of, nz = build_cells(pos, L, nc, cs, 1 << 40)
    nbr = np.empty((n, maxn), np.int64)
    cnt = np.zeros(n, np.int64)
    cand = np.empty(maxn + 1, np.int64)
    ok = True
    rv2 = rv * rv
    for i in range(n):
        m = _gather(i, pos, L, nc, nz, start, items, cell_of, rv2, cand, maxn + 1)
        if m > maxn:
            ok = False
            m = maxn
        for q in range(m):
            nbr[i, q] = cand[q]
        cnt[i] = m
    return nbr, cnt, ok


@njit(cache=True, inline="always")
def _gather_verlet(i, pos, L, nbr, cnt, rcut2, cand, gx, gy, gz, gr2, maxc):
    xi = pos[i, 0]
    yi = pos[i, 1]
    zi = pos[i, 2]
    m = 0
    for q in range(cnt[i]):
        k = nbr[i, q]
        dx = _wrap_d(xi - pos[k, 0], L)
        dy = _wrap_d(yi - pos[k, 1], L)
        dz = zi - pos[k, 2]
        r2 = dx * dx + dy * dy + dz * dz
        if r2 < rcut2 and m < maxc:
            cand[m] = k
            gx[m] = dx
            gy[m] = dy
            gz[m] = dz
            gr2[m] = r2
            m += 1
    return m


@njit(cache=True)
def settle(pos, img, L, nc, step, noise, seed, tap, max_sweeps, mobile, frozen,
           pre, dstar, wake_all=False, skin=0.0, roll=ROLL_CONSTANT):
    """Nonsequential steric redeposition until every sphere is supported.

    Parameters
    ----------
    pos : (N, 3) float64, R
        Centres, x and y wrapped in [0, L); updated in place.
    img : (N, 2) int32
        Periodic image counters, updated when a sphere crosses a box edge.
    L : float
        Box side (R).
    nc : int
        Cell columns per side (cell side L / nc >= 2 + 5 step (1 + noise)).
    step : float
        Step s (R): a mobile sphere moves by s v*/|v*| per sweep (``roll`` =
        ROLL_CONSTANT) or by s v* (ROLL_PROPORTIONAL), v* the constrained
        steepest descent (|v*| <= 1, 1 in free fall), shortened to its first
        new contact.
    noise : float
        Relative amplitude of the random perturbation of the move (0 =
        deterministic): a vector uniform in the ball of radius noise * s
        (ROLL_CONSTANT) or noise * s |v*| (ROLL_PROPORTIONAL: the whole move,
        perturbation included, is the constant-speed move times |v*|);
        perturbed moves that violate a contact or go up fall back to the
        unperturbed move.
    seed, tap : int
        Counters of the random numbers.
    max_sweeps : int
        Sweep cap.
    mobile : (N,) uint8
        1 for spheres to update; in/out.
    frozen : (N,) uint8
        1 for spheres held fixed for the rest of the call (inhibited); in/out.
    pre : (N, 3) float64, R
        Unwrapped centres before the tap (for the inhibition test).
    dstar : (N,) float64, R
        Largest accepted net downward displacement of each sphere (inf: no
        inhibition).  A move that would take a sphere's net displacement since
        ``pre`` beyond ``dstar`` while its net dz < 0 is refused and the sphere
        is frozen.

    wake_all : bool
        Wake every sphere within reach of a sphere that moved, instead of only
        its contacts (slower; the same result unless a sphere is stuck).
    skin : float
        > 0: find neighbours from Verlet lists of radius (reach + skin),
        rebuilt when a sphere may have moved skin / 2 since the last build;
        0 (the default everywhere): the candidates of the 27-cell scan
        (:func:`_gather`), in its order, found from neighbour lists (below);
        < 0: by the 27-cell scan itself (the reference the lists are tested
        against; same results, slower).  Verlet and cell candidates are the
        same spheres; only their order differs, which can matter only when
        one move overlaps two spheres at once.
    roll : int
        ROLL_CONSTANT (0, the default): every moving sphere advances by s
        whatever its slope.  ROLL_PROPORTIONAL (1): by s |v*|, i.e. in
        proportion to the tangential component of gravity (a sphere on a
        slope of angle a from the horizontal moves s sin a; free fall is the
        same in both).  In both, groove rolling snaps to the lowest point of
        the groove circle once that point is within s (not s |v*|: this
        cuts the exponential approach to the bottom that s v* alone gives).

    Candidates (skin = 0).  Each sphere's candidates are the spheres within
    ``rcut`` of it, in the order of the 27-cell scan of the cell list built at
    the sweep's start.  They are found from per-sphere neighbour lists of
    radius rv = rcut + LIST_SKIN instead (:func:`_gather_list`: same distance
    test, same arithmetic, sorted by :func:`_scan_key`), which gives the same
    candidates in the same order as long as every sphere within rcut is in
    the list.  That holds because (i) a rebuild of i's list takes every sphere
    within rv of i then and inserts i into their lists; (ii) a list is rebuilt
    before a move that could take its owner's path since the last rebuild
    past LIST_SKIN / 2 (and right after one that did); so for a pair not in
    the lists the distance at the later of the two rebuilds was >= rv, and
    since then each has moved at most LIST_SKIN / 2 along its path: the
    distance is still >= rcut.  A rebuild scans the cells within reach + two
    moves of the owner (the cells are those of the sweep's start and each
    sphere moves at most once per sweep); a move longer than 2 s (1 + noise)
    or a list overflow switches the lists off for the rest of the call (the
    cell scan gives the same candidates).  Small boxes (2 (rv + 4 s (1 +
    noise)) + L / nc > L) use the cell scan.

    The call ends after a sweep in which nobody moved *and* every sphere was
    checked (if the last sweep skipped stable spheres, one more full sweep
    follows), so no sphere is left unsupported.

    Returns
    -------
    sweeps : int
        Sweeps used.
    capped : bool
        True if ``max_sweeps`` was reached with spheres still moving.
    n_inhibited : int
        Spheres frozen by the inhibition test.
    n_undone : int
        Moves undone because the re-projection could not remove an overlap.
    """
    n = pos.shape[0]
    cs = L / nc
    smax = step * (1.0 + noise)
    rcut = 2.0 + 2.5 * smax + 1e-9
    rcut2 = rcut * rcut
    ctol2 = (2.0 * (1.0 + CONTACT_TOL)) ** 2
    otol2 = (2.0 * (1.0 - OVERLAP_TOL)) ** 2
    maxc = 96
    nbuf = max(maxc, LIST_MAX) + 1  # the gathers write one place past the last kept candidate
    cand = np.empty(nbuf, np.int64)
    nrm = np.empty((maxc, 3))
    v = np.empty(3)
    act = np.empty(3, np.int64)
    cidx = np.empty(maxc, np.int64)
    n_inhibited = 0
    n_undone = 0
    sweeps = 0
    capped = False
    use_verlet = skin > 0.0 and int(L / (rcut + skin)) >= 3
    smax_b = 1.1 * smax + 1e-6
    acc = np.zeros(n)
    acc_max = np.inf
    nbr = np.empty((1, 1), np.int64)
    cnt = np.zeros(1, np.int64)
    # the cell list (the same cells and order as build_cells), rebuilt at the start of a sweep when a
    # sphere changed cell in the sweep before; sized for the starting pile (grown if ever needed)
    zmax0 = 0.0
    for i in range(n):
        if pos[i, 2] > zmax0:
            zmax0 = pos[i, 2]
    start = np.zeros(nc * nc * (int(zmax0 / cs) + 2) + 1, np.int64)
    items = np.empty(n, np.int64)
    slot = np.empty(n, np.int64)
    cix = np.empty(n, np.int64)
    ciy = np.empty(n, np.int64)
    ciz = np.empty(n, np.int64)
    xs = np.empty(n)
    ys = np.empty(n)
    zs = np.empty(n)
    # separations of the candidates (filled by the gathers)
    gx = np.empty(nbuf)
    gy = np.empty(nbuf)
    gz = np.empty(nbuf)
    gr2 = np.empty(nbuf)
    keys = np.empty(nbuf, np.int64)
    cand_l = np.empty(nbuf, np.int64)
    # neighbour lists (the exact candidates, see the docstring): radius rv = rcut + LIST_SKIN; a sphere's
    # list is rebuilt before a move that could take its path since the last rebuild past LIST_SKIN / 2
    # (and after one that did); a move longer than mv_max (never seen) switches them off
    mv_max = 2.0 * smax + 1e-9
    rv = rcut + LIST_SKIN
    reach = rv + 2.0 * mv_max + 1e-6
    use_lists = (not use_verlet) and skin >= 0.0 and 2.0 * reach + cs <= L
    nl = n if use_lists else 1
    lnbr = np.empty((nl, LIST_MAX), np.int64)
    lcnt = np.zeros(nl, np.int64)
    ldirty = np.ones(nl, np.uint8)
    lpath = np.full(nl, np.inf)
    rv2 = rv * rv
    half_skin = 0.5 * LIST_SKIN
    cells_stale = True
    nz = 0
    while True:
        if sweeps >= max_sweeps:
            any_mobile = False
            for i in range(n):
                if mobile[i] and not frozen[i]:
                    any_mobile = True
                    break
            capped = any_mobile
            break
        if cells_stale:
            nz = _build_sorted(pos, nc, cs, start, items, slot, cix, ciy, ciz, xs, ys, zs)
            if nz < 0:  # a sphere rose above the starting pile: more layers
                start = np.zeros(nc * nc * (1 - nz) + 1, np.int64)
                nz = _build_sorted(pos, nc, cs, start, items, slot, cix, ciy, ciz, xs, ys, zs)
            cells_stale = False
        if use_verlet and acc_max + smax_b > 0.5 * skin:
            nbr, cnt, okv = build_verlet(pos, L, rcut + skin, 64)
            if not okv:
                use_verlet = False
            acc[:] = 0.0
            acc_max = 0.0
        full = True
        for i in range(n):
            if mobile[i] == 0 and frozen[i] == 0:
                full = False
                break
        sweeps += 1
        nmoved = 0
        hsweep = _uniform_prefix(seed, STREAM_NOISE, tap, sweeps)
        for q0 in range(n):
            i = items[q0]
            if mobile[i] == 0 or frozen[i] != 0:
                continue
            xi = pos[i, 0]
            yi = pos[i, 1]
            zi = pos[i, 2]
            if zi <= 1.0 + 1e-12:
                mobile[i] = 0  # on the floor: supported (no friction, gravity has no tangential part)
                continue
            if use_lists and (ldirty[i] or lpath[i] + smax > half_skin):
                if not _rebuild_list(i, L, nc, cs, nz, start, items, slot, cix, ciy, ciz, xs, ys, zs,
                                     rv2, reach, lnbr, lcnt, ldirty):
                    use_lists = False  # overflow (never seen): cell gathers from now on
                lpath[i] = 0.0
            # the candidates: every sphere within rcut, in the order of the 27-cell scan (_gather)
            if use_verlet:
                m = _gather_verlet(i, pos, L, nbr, cnt, rcut2, cand, gx, gy, gz, gr2, maxc)
            elif use_lists:
                m = _gather_list(i, pos, L, nc, n, lnbr, lcnt, cix, ciy, ciz, rcut2, cand_l, gx, gy, gz,
                                 gr2, keys, maxc)
                for q in range(m):  # (a separate buffer: measurably faster than gathering into cand)
                    cand[q] = cand_l[q]
            else:
                m = _gather_cells(i, pos, L, nc, nz, start, items, slot, cix, ciy, ciz, xs, ys, zs, rcut2,
                                  cand, gx, gy, gz, gr2, maxc)
            nct = 0
            for q in range(m):
                k = cand[q]
                dx = gx[q]
                dy = gy[q]
                dz = gz[q]
                r2 = gr2[q]
                if r2 < ctol2:
                    r = np.sqrt(r2)
                    nrm[nct, 0] = dx / r
                    nrm[nct, 1] = dy / r
                    nrm[nct, 2] = dz / r
                    cidx[nct] = k
                    nct += 1
            vn = descent_direction(nrm, nct, v, act)
            if vn < V_TOL:
                mobile[i] = 0
                continue
            if roll == ROLL_CONSTANT:
                # every moving sphere advances by s along v*/|v*| (constant speed)
                sv = step
                ux = step * v[0] / vn
                uy = step * v[1] / vn
                uz = step * v[2] / vn
            else:
                # by s v*: speed proportional to the tangential component of gravity
                sv = step * vn
                ux = step * v[0]
                uy = step * v[1]
                uz = step * v[2]
            if act[0] == 2:
                # rolling in a groove: stop exactly at the lowest point of its circle
                ga = act[1]
                gb = act[2]
                ax_ = -2.0 * nrm[ga, 0]
                ay_ = -2.0 * nrm[ga, 1]
                az_ = -2.0 * nrm[ga, 2]
                tx = 2.0 * (nrm[ga, 0] - nrm[gb, 0])
                ty = 2.0 * (nrm[ga, 1] - nrm[gb, 1])
                tz = 2.0 * (nrm[ga, 2] - nrm[gb, 2])
                tn = np.sqrt(tx * tx + ty * ty + tz * tz)
                tx /= tn
                ty /= tn
                tz /= tn
                # centre of the circle relative to sphere i: A + ((0 - A) . t) t, A = ax_
                pr = -(ax_ * tx + ay_ * ty + az_ * tz)
                cx = ax_ + pr * tx
                cy = ay_ + pr * ty
                cz = az_ + pr * tz
                rho = np.sqrt(cx * cx + cy * cy + cz * cz)
                wx = tz * tx
                wy = tz * ty
                wz = -1.0 + tz * tz
                wn = np.sqrt(wx * wx + wy * wy + wz * wz)
                if wn > 1e-6:
                    px = cx + rho * wx / wn
                    py = cy + rho * wy / wn
                    pz = cz + rho * wz / wn
                    chord = np.sqrt(px * px + py * py + pz * pz)
                    if chord <= step:
                        ux = px
                        uy = py
                        uz = pz
            if noise > 0.0:
                # Mehta-Barker-like random move: the move plus a vector uniform in the ball of
                # radius noise * s (constant) or noise * s |v*| (proportional); refused
                # (deterministic move kept) if it goes up or into a contact
                u1 = _uniform_tail(hsweep, 3 * i)
                u2 = _uniform_tail(hsweep, 3 * i + 1)
                u3 = _uniform_tail(hsweep, 3 * i + 2)
                cth = 2.0 * u1 - 1.0
                sth = np.sqrt(max(0.0, 1.0 - cth * cth))
                ph = 2.0 * np.pi * u2
                rr = noise * sv * u3 ** (1.0 / 3.0)
                px = ux + rr * sth * np.cos(ph)
                py = uy + rr * sth * np.sin(ph)
                pz = uz + rr * cth
                ok = pz < 0.0
                if ok:
                    for q in range(nct):
                        if nrm[q, 0] * px + nrm[q, 1] * py + nrm[q, 2] * pz < 0.0:
                            ok = False
                            break
                if ok:
                    ux = px
                    uy = py
                    uz = pz
                    act[0] = 0  # a random move may leave its contacts: no pull back onto them
            uu = ux * ux + uy * uy + uz * uz
            if uu < MOVE_TOL * MOVE_TOL:
                mobile[i] = 0  # at the bottom of its groove
                continue
            # shorten to the first new contact (straight segment, analytic)
            tmin = 1.0
            if uz < 0.0:
                tf = (zi - 1.0) / (-uz)
                if tf < tmin:
                    tmin = tf
            for q in range(m):
                dx = gx[q]
                dy = gy[q]
                dz = gz[q]
                b = dx * ux + dy * uy + dz * uz
                if b >= 0.0:
                    continue
                c = gr2[q] - 4.0
                if c <= 4.0 * 2.0 * CONTACT_TOL + 1e-300:
                    continue  # a contact: rolling along it, handled by the projection
                disc = b * b - uu * c
                if disc < 0.0:
                    continue
                t = (-b - np.sqrt(disc)) / uu
                if t < 0.0:
                    t = 0.0
                if t < tmin:
                    tmin = t
            ka = -1
            kb = -1
            if act[0] >= 1:
                ka = cidx[act[1]]
            if act[0] == 2:
                kb = cidx[act[2]]
            bad = True
            scale = 1.0
            nx = xi
            ny = yi
            nzp = zi
            for _attempt in range(4):
                nx = xi + scale * tmin * ux
                ny = yi + scale * tmin * uy
                nzp = zi + scale * tmin * uz
                # back onto the active contacts exactly (rolling follows the arc, not the tangent)
                if kb >= 0:
                    ex = _wrap_d(pos[kb, 0] - pos[ka, 0], L)
                    ey = _wrap_d(pos[kb, 1] - pos[ka, 1], L)
                    ez = pos[kb, 2] - pos[ka, 2]
                    en = np.sqrt(ex * ex + ey * ey + ez * ez)
                    ex /= en
                    ey /= en
                    ez /= en
                    hx = _wrap_d(nx - pos[ka, 0], L) - 0.5 * en * ex
                    hy = _wrap_d(ny - pos[ka, 1], L) - 0.5 * en * ey
                    hz = nzp - pos[ka, 2] - 0.5 * en * ez
                    pr = hx * ex + hy * ey + hz * ez
                    hx -= pr * ex
                    hy -= pr * ey
                    hz -= pr * ez
                    hn = np.sqrt(hx * hx + hy * hy + hz * hz)
                    rho = np.sqrt(max(4.0 - 0.25 * en * en, 0.0))
                    if hn > 0.0:
                        f = rho / hn - 1.0
                        nx += f * hx
                        ny += f * hy
                        nzp += f * hz
                elif ka >= 0:
                    dx = _wrap_d(nx - pos[ka, 0], L)
                    dy = _wrap_d(ny - pos[ka, 1], L)
                    dz = nzp - pos[ka, 2]
                    r = np.sqrt(dx * dx + dy * dy + dz * dz)
                    f = 2.0 / r - 1.0
                    nx += f * dx
                    ny += f * dy
                    nzp += f * dz
                # and out of any other overlap
                clean = True
                for _ in range(3):
                    worst = 0.0
                    clean = True
                    for q in range(m):
                        k = cand[q]
                        dx = _wrap_d(nx - pos[k, 0], L)
                        dy = _wrap_d(ny - pos[k, 1], L)
                        dz = nzp - pos[k, 2]
                        r2 = dx * dx + dy * dy + dz * dz
                        if r2 < 4.0:
                            clean = False
                            r = np.sqrt(r2)
                            f = 2.0 / r - 1.0
                            nx += f * dx
                            ny += f * dy
                            nzp += f * dz
                            if 2.0 - r > worst:
                                worst = 2.0 - r
                    if nzp < 1.0:
                        nzp = 1.0
                        clean = False
                    if worst < 1e-15:
                        break
                bad = False
                # a pass that found no overlap changed nothing: the check below would find none either
                for q in range(0 if clean else m):
                    k = cand[q]
                    dx = _wrap_d(nx - pos[k, 0], L)
                    dy = _wrap_d(ny - pos[k, 1], L)
                    dz = nzp - pos[k, 2]
                    if dx * dx + dy * dy + dz * dz < otol2:
                        bad = True
                        break
                if not bad:
                    break
                scale *= 0.5
            if bad:
                n_undone += 1
                mobile[i] = 0
                continue
            mx = nx - xi
            my = ny - yi
            mz = nzp - zi
            if mx * mx + my * my + mz * mz < MOVE_TOL * MOVE_TOL:
                mobile[i] = 0  # blocked: wait until a neighbour moves
                continue
            if dstar[i] < np.inf:
                ex = nx + L * img[i, 0] - pre[i, 0]
                ey = ny + L * img[i, 1] - pre[i, 1]
                ez = nzp - pre[i, 2]
                if ez < 0.0 and ex * ex + ey * ey + ez * ez > dstar[i] * dstar[i]:
                    frozen[i] = 1
                    mobile[i] = 0
                    n_inhibited += 1
                    continue
            if nx >= L:
                nx -= L
                img[i, 0] += 1
            elif nx < 0.0:
                nx += L
                img[i, 0] -= 1
            if nx >= L:  # -tiny + L rounds to L
                nx = 0.0
            if ny >= L:
                ny -= L
                img[i, 1] += 1
            elif ny < 0.0:
                ny += L
                img[i, 1] -= 1
            if ny >= L:
                ny = 0.0
            pos[i, 0] = nx
            pos[i, 1] = ny
            pos[i, 2] = nzp
            qs = slot[i]
            xs[qs] = nx
            ys[qs] = ny
            zs[qs] = nzp
            if not cells_stale:
                # the cell list stays exact for the next sweep unless a sphere changes cell
                jx = min(max(int(nx / cs), 0), nc - 1)
                jy = min(max(int(ny / cs), 0), nc - 1)
                jz = max(int(nzp / cs), 0)
                if jx != cix[i] or jy != ciy[i] or jz != ciz[i]:
                    cells_stale = True
            nmoved += 1
            mv = np.sqrt(mx * mx + my * my + mz * mz)
            acc[i] += mv
            if acc[i] > acc_max:
                acc_max = acc[i]
            if use_lists:
                if mv > mv_max:
                    use_lists = False  # a longer move than the lists allow for: cell gathers from now on
                else:
                    lpath[i] += mv
                    if lpath[i] > half_skin:  # rare: a move a little longer than smax
                        if not _rebuild_list(i, L, nc, cs, nz, start, items, slot, cix, ciy, ciz, xs, ys, zs,
                                             rv2, reach, lnbr, lcnt, ldirty):
                            use_lists = False
                        lpath[i] = 0.0
            if wake_all:
                for q in range(m):
                    k = cand[q]
                    if frozen[k] == 0:
                        mobile[k] = 1
            else:
                # only a sphere that touched i can have lost its support (new contacts only
                # add constraints); the final full sweep catches anything else
                for q in range(nct):
                    k = cidx[q]
                    if frozen[k] == 0:
                        mobile[k] = 1
        if nmoved == 0:
            if full:
                break
            for i in range(n):
                if frozen[i] == 0:
                    mobile[i] = 1
    return sweeps, capped, n_inhibited, n_undone


@njit(cache=True)
def min_gap(pos, L, nc):
    """Smallest surface gap |r_ij| - 2 over all pairs within reach, and min z - 1 (R)."""
    n = pos.shape[0]
    cs = L / nc
    start, items, cell_of, nz = build_cells(pos, L, nc, cs, 1 << 40)
    cand = np.empty(128, np.int64)
    best2 = np.inf
    zmin = np.inf
    r2cut = cs * cs
    for i in range(n):
        if pos[i, 2] < zmin:
            zmin = pos[i, 2]
        m = _gather(i, pos, L, nc, nz, start, items, cell_of, r2cut, cand, 128)
        for q in range(m):
            k = cand[q]
            dx = _wrap_d(pos[i, 0] - pos[k, 0], L)
            dy = _wrap_d(pos[i, 1] - pos[k, 1], L)
            dz = pos[i, 2] - pos[k, 2]
            r2 = dx * dx + dy * dy + dz * dz
            if r2 < best2:
                best2 = r2
    return np.sqrt(best2) - 2.0, zmin - 1.0


@njit(cache=True)
def unsupported(pos, L, nc):
    """Number of spheres whose constrained descent v* is not zero (not floor, not held)."""
    n = pos.shape[0]
    cs = L / nc
    start, items, cell_of, nz = build_cells(pos, L, nc, cs, 1 << 40)
    cand = np.empty(96, np.int64)
    nrm = np.empty((96, 3))
    v = np.empty(3)
    act = np.empty(3, np.int64)
    ctol2 = (2.0 * (1.0 + CONTACT_TOL)) ** 2
    count = 0
    for i in range(n):
        if pos[i, 2] <= 1.0 + 1e-12:
            continue
        m = _gather(i, pos, L, nc, nz, start, items, cell_of, ctol2, cand, 96)
        for q in range(m):
            k = cand[q]
            dx = _wrap_d(pos[i, 0] - pos[k, 0], L)
            dy = _wrap_d(pos[i, 1] - pos[k, 1], L)
            dz = pos[i, 2] - pos[k, 2]
            r = np.sqrt(dx * dx + dy * dy + dz * dz)
            nrm[q, 0] = dx / r
            nrm[q, 1] = dy / r
            nrm[q, 2] = dz / r
        if descent_direction(nrm, m, v, act) >= V_TOL:
            count += 1
    return count


@njit(cache=True)
def random_gas(n, L, height, seed):
    """Random sequential addition of n non-overlapping spheres in [0, L)^2 x [1, 1 + height].

    Returns (pos, ok): ok is False if some sphere found no place in 10^5 tries.
    """
    pos = np.empty((n, 3))
    gs = 2.0
    ng = max(int(L / gs), 1)
    gsx = L / ng
    nzg = int((height + 2.0) / gs) + 1
    head = -np.ones(ng * ng * nzg, np.int64)
    nxt = -np.ones(n, np.int64)
    for i in range(n):
        placed = False
        for t in range(100000):
            x = L * uniform(seed, 1, i, t, 0)
            y = L * uniform(seed, 1, i, t, 1)
            z = 1.0 + height * uniform(seed, 1, i, t, 2)
            if x >= L:
                x = 0.0
            if y >= L:
                y = 0.0
            ix = min(int(x / gsx), ng - 1)
            iy = min(int(y / gsx), ng - 1)
            iz = min(int(z / gs), nzg - 1)
            ok = True
            for ddz in range(-1, 2):
                jz = iz + ddz
                if jz < 0 or jz >= nzg:
                    continue
                for ddy in range(-1, 2):
                    jy = (iy + ddy) % ng
                    for ddx in range(-1, 2):
                        jx = (ix + ddx) % ng
                        k = head[(jz * ng + jy) * ng + jx]
                        while k >= 0:
                            dx = _wrap_d(x - pos[k, 0], L)
                            dy = _wrap_d(y - pos[k, 1], L)
                            dz = z - pos[k, 2]
                            if dx * dx + dy * dy + dz * dz < 4.0 * (1.0 + 1e-6):
                                ok = False
                                break
                            k = nxt[k]
                        if not ok:
                            break
                    if not ok:
                        break
                if not ok:
                    break
            if ok:
                pos[i, 0] = x
                pos[i, 1] = y
                pos[i, 2] = z
                c = (iz * ng + iy) * ng + ix
                nxt[i] = head[c]
                head[c] = i
                placed = True
                break
        if not placed:
            return pos, False
    return pos, True
