"""Stage 4: register taps, link beads across taps with trackpy in physical units, remove drift per layer.

The whole field may shift between taps (the sample moves on the stage); that
rigid shift is measured from the images (phase correlation, see
:func:`register_shift`) and removed before linking, so trackpy's search range
only has to cover bead motion: 0.95 D catches jumps of up to 0.95 D, and no other
centre can lie within 1 D of a bead (hard spheres touch at 1 D).  Longer jumps
(the simulator makes them up to ~2 D: 2 % of its jumps exceed 0.95 D) end one
trajectory and start another; :func:`stitch_jumps` joins such pairs, a track that
ends inside the volume and one that starts inside it on the next tap(s), both
away from the faces and the container wall, within ``jump_search_D``, closest
pairs first.  Compaction drift differs
between layers, so the drift is the *median* displacement per horizontal
layer (robust to jumpers, unlike trackpy's mean ``compute_drift``):
:func:`tapjump.analysis.msd.layer_drift` and ``remove_layer_drift``; the jump
stage compares each step with its layer's median step (:mod:`tapjump.tracking.jumps`).
"""

from __future__ import annotations

import logging
import warnings

import numpy as np
import pandas as pd

__all__ = ["register_shift", "phase_spectrum", "link_taps", "stitch_jumps"]

log = logging.getLogger(__name__)


def _fast_shape(shape) -> tuple:
    """The largest shape <= ``shape`` whose FFT is fast (factors 2, 3, 5, ...; 166 -> 162, 86 -> 81)."""
    from scipy import fft

    out = []
    for n in shape:
        m = int(n)
        while m > 1 and fft.next_fast_len(m, real=True) != m:
            m -= 1
        out.append(max(m, 1))
    return tuple(out)


def _central(a, shape):
    lo = [(n - m) // 2 for n, m in zip(a.shape, shape)]
    return a[tuple(slice(o, o + m) for o, m in zip(lo, shape))]


def phase_spectrum(norm) -> np.ndarray:
    """The Fourier transform of a normalised image (mean removed) that :func:`register_shift` correlates.

    The image is cropped to its central :func:`_fast_shape` (a 240 x 166 x 166
    block grid to 240 x 162 x 162: its transforms 1.6x faster; the shift is the
    same for any common window).  A sequence registers each tap against the
    previous one; keeping this spectrum for the next tap saves one of the two
    forward transforms.
    """
    from scipy import fft

    a = np.asarray(norm, np.float32)
    a = _central(a, _fast_shape(a.shape))
    return fft.rfftn(a - a.mean(), workers=-1)


def register_shift(prev_norm, norm, voxel_um, max_shift_um: float | None = None, *, spectra=None) -> np.ndarray:
    """Rigid shift (z, y, x) in µm that maps the previous tap's image onto this one.

    Phase correlation of the normalised images, its peak searched within
    ``max_shift_um`` of zero along every axis and located to sub-voxel precision
    by a parabola through the peak and its two neighbours per axis.  The
    packing's own motion between taps is a tiny fraction of a voxel on average,
    so what is measured is the stage motion.  The bound matters: a packing
    with crystalline order correlates with itself shifted by one bead spacing
    almost as well as unshifted, and an unbounded peak search can pick that.

    Parameters
    ----------
    prev_norm, norm : ndarray
        Normalised images (same shape) of the previous and this tap
        (``prev_norm`` may be None when ``spectra`` holds its spectrum).
    voxel_um : sequence of float
        Voxel size per axis, micrometres.
    max_shift_um : float, optional
        Largest stage shift looked for along any axis, micrometres (default:
        any shift up to half the image).
    spectra : (ndarray, ndarray), optional
        :func:`phase_spectrum` of ``prev_norm`` and ``norm`` where the caller
        has them (either may be None: computed here).

    Returns
    -------
    ndarray
        Shift in micrometres per axis (zero where the correlation has no
        peak: blank or constant images).
    """
    from scipy import fft

    fa, fb = spectra if spectra is not None else (None, None)
    b = np.asarray(norm)
    a = b if (prev_norm is None and fa is not None) else np.asarray(prev_norm)
    if a.shape != b.shape:
        raise ValueError(f"register_shift: images differ in shape {a.shape} vs {b.shape}")
    vox = np.asarray(voxel_um, float)[-a.ndim:]
    fa = phase_spectrum(a) if fa is None else fa
    fb = phase_spectrum(b) if fb is None else fb
    if fa.shape != fb.shape:
        raise ValueError(f"register_shift: spectra differ in shape {fa.shape} vs {fb.shape}")
    cross = fb * np.conj(fa)
    cross /= np.maximum(np.abs(cross), 1e-12 * np.abs(cross).max() + 1e-30)
    shape = _fast_shape(a.shape)
    corr = fft.irfftn(cross, s=shape, workers=-1)
    del cross
    n = np.asarray(shape)
    lim = n // 2 if max_shift_um is None else np.minimum(n // 2, np.floor(max_shift_um / vox).astype(int))
    # the search box around zero shift (indices wrap: negative shifts sit at the end of each axis)
    idx = np.ix_(*[np.arange(-int(m), int(m) + 1) % int(s) for m, s in zip(lim, n)])
    box = corr[idx]
    # the cross-power spectrum has modulus <= 1, so the correlation lies in [-1, 1]: an absolute tolerance
    if not np.isfinite(box).all() or box.max() - box.min() <= 1e-9:
        return np.zeros(a.ndim)   # blank or constant images: no peak, so no measurable shift
    k = np.array(np.unravel_index(int(np.argmax(box)), box.shape))
    shift = (k - lim).astype(float)
    for ax in range(a.ndim):            # sub-voxel: parabola through the peak and its neighbours
        if n[ax] < 3:
            continue
        pos = [int(v) % int(s) for v, s in zip(k - lim, n)]
        vals = []
        for d in (-1, 0, 1):
            q = list(pos)
            q[ax] = (q[ax] + d) % int(n[ax])
            vals.append(float(corr[tuple(q)]))
        den = vals[0] - 2 * vals[1] + vals[2]
        if den < 0:
            shift[ax] += float(np.clip(0.5 * (vals[0] - vals[2]) / den, -0.5, 0.5))
    return shift * vox


def stitch_jumps(frame, particle, pos_um, eligible, *, diameter_um: float, max_D: float, memory: int) -> np.ndarray:
    """Join trajectories broken by a jump longer than the linking range.

    A jump longer than trackpy's search range ends the bead's trajectory at
    tap t and starts a new one at tap t+1.  Here a trajectory that ends before
    the last frame is joined to one that starts 1 to ``memory + 1`` frames later
    within ``max_D`` (centre distance), when both ends are ``eligible`` (the
    caller's test that the bead could not have left the scene there: inside the
    volume, away from the container wall).  Pairs are taken closest first, each
    end and each start at most once.

    Parameters
    ----------
    frame, particle : (n,) int arrays
        Frame index and trajectory id of each row (trackpy's output).
    pos_um : (n, 3) float array
        Registered positions (z, y, x) in µm.
    eligible : (n,) bool array or None
        Rows that may end or start a joined pair; None: all.
    diameter_um : float
        Bead diameter D in µm.
    max_D : float
        Longest jump joined, in D.
    memory : int
        The linker's memory: the largest gap in frames is ``memory + 1``.

    Returns
    -------
    (n,) int array
        The trajectory ids with every joined start relabelled to its end's id.
    """
    from scipy.spatial import cKDTree

    frame = np.asarray(frame, np.int64)
    particle = np.asarray(particle, np.int64)
    pos = np.asarray(pos_um, float)
    if len(frame) == 0:
        return particle.copy()
    order = np.lexsort((frame, particle))
    p_sorted = particle[order]
    first = order[np.r_[True, p_sorted[1:] != p_sorted[:-1]]]
    last = order[np.r_[p_sorted[1:] != p_sorted[:-1], True]]
    fmin, fmax = frame.min(), frame.max()
    inside = np.ones(len(frame), bool) if eligible is None else np.asarray(eligible, bool)
    ends = last[(frame[last] < fmax) & inside[last]]
    starts = first[(frame[first] > fmin) & inside[first]]
    if len(ends) == 0 or len(starts) == 0:
        return particle.copy()
    reach = max_D * diameter_um
    pairs = []  # (distance, end row, start row)
    for f in np.unique(frame[starts]):
        s_rows = starts[frame[starts] == f]
        e_rows = ends[(frame[ends] < f) & (frame[ends] >= f - memory - 1)]
        if len(e_rows) == 0:
            continue
        tree = cKDTree(pos[s_rows])
        for e, hits in zip(e_rows, tree.query_ball_point(pos[e_rows], reach)):
            for h in hits:
                pairs.append((float(np.linalg.norm(pos[s_rows[h]] - pos[e])), int(e), int(s_rows[h])))
    pairs.sort()
    used_e, used_s, parent = set(), set(), {}
    for _, e, s in pairs:
        if e in used_e or s in used_s:
            continue
        used_e.add(e)
        used_s.add(s)
        parent[int(particle[s])] = int(particle[e])
    if not parent:
        return particle.copy()

    def root(p):
        while p in parent:
            p = parent[p]
        return p

    ids, inverse = np.unique(particle, return_inverse=True)
    return np.array([root(int(p)) for p in ids], np.int64)[inverse]


def link_taps(beads: pd.DataFrame, *, diameter_um: float, search_range_D: float = 0.95, memory: int = 3,
              shifts: pd.DataFrame | None = None, jump_search_D: float = 2.0,
              container=None) -> pd.DataFrame:
    """Link the beads of all taps into trajectories (adds ``particle``).

    Parameters
    ----------
    beads : DataFrame
        One row per bead per tap with ``tap, z_um, y_um, x_um``.
    diameter_um : float
        Bead diameter D.
    search_range_D : float
        Search range in D (in physical units, the same along every axis).
    memory : int
        Taps a bead may be missing and keep its identity.
    shifts : DataFrame, optional
        ``tap, shift_z_um, shift_y_um, shift_x_um``: rigid stage shift of each
        tap relative to the previous one, removed before linking.
    jump_search_D : float
        Trajectories broken by a jump longer than ``search_range_D`` are joined
        up to this distance, in D (:func:`stitch_jumps`); at or below
        ``search_range_D`` nothing is joined.  Only ends where the bead cannot
        have left the scene are joined: ``visible >= 0.9`` (where the column
        exists: a bead leaving through a face and another entering are not a
        jump) and, with a ``container``, a centre more than 0.1 D inside the
        position where it would touch the wall (a rendered cylinder cut out of
        a periodic packing loses and gains beads there).
    container : tapjump.tracking.detect.Container, optional
        The container wall found in the first tap (image-frame µm); positions are compared with
        it after removing the stage shifts, so the wall moves with the stage.

    Returns
    -------
    DataFrame
        ``beads`` with ``particle`` (int) and ``frame`` (the tap's index in the sequence).
    """
    import trackpy as tp

    df = beads.copy()
    taps = np.sort(df["tap"].unique())
    df["frame"] = np.searchsorted(taps, df["tap"].to_numpy())
    pos = ["z_um", "y_um", "x_um"]
    reg = df[pos].to_numpy(float).copy()
    if shifts is not None and len(shifts):
        s = shifts.set_index("tap").reindex(taps).fillna(0.0)
        cum = np.cumsum(s[["shift_z_um", "shift_y_um", "shift_x_um"]].to_numpy(float), axis=0)
        reg -= cum[df["frame"].to_numpy()]
    lk = pd.DataFrame({"z": reg[:, 0], "y": reg[:, 1], "x": reg[:, 2], "frame": df["frame"].to_numpy()})
    tp.quiet()
    with warnings.catch_warnings():
        # trackpy 0.7 sorts with inplace=True, which pandas >= 3.1 deprecates; not ours to fix
        warnings.filterwarnings("ignore", message="The inplace keyword in DataFrame.sort_values is deprecated")
        # adaptive search: where a subnetwork grows too large (dense single sections, whose heights carry
        # sign errors) trackpy shrinks the range for that subnetwork only, down to 0.05 D, instead of failing
        linked = tp.link(lk, search_range=search_range_D * diameter_um, memory=memory, pos_columns=["z", "y", "x"],
                         t_column="frame", link_strategy="auto", adaptive_stop=0.05 * diameter_um,
                         adaptive_step=0.9)
    df["particle"] = linked["particle"].to_numpy().astype(np.int64)
    if jump_search_D > search_range_D:
        ok = np.ones(len(df), bool)
        if "visible" in df.columns:
            ok &= df["visible"].to_numpy(float) >= 0.9
        if container is not None:
            ay, ax = container.axis_yx_um
            rho = np.hypot(reg[:, 1] - ay, reg[:, 2] - ax)   # the wall of the first tap: its frame, as reg
            ok &= rho < 0.5 * container.diameter_um - 0.6 * diameter_um
        before = df["particle"].nunique()
        df["particle"] = stitch_jumps(df["frame"].to_numpy(), df["particle"].to_numpy(), reg, ok,
                                      diameter_um=diameter_um, max_D=jump_search_D, memory=memory)
        joined = before - df["particle"].nunique()
        if joined:
            log.info("joined %d trajectories broken by jumps longer than %.2f D", joined, search_range_D)
    dup = df.duplicated(["frame", "particle"]).sum()
    if dup:
        raise RuntimeError(f"linking produced {dup} duplicate (tap, particle) rows")
    return df


def _steps(traj: pd.DataFrame) -> pd.DataFrame:
    """Per-particle displacement between consecutive frames (t-1 -> t), one row per tap and particle."""
    t = traj.sort_values(["particle", "frame"])
    same = (t["particle"].to_numpy()[1:] == t["particle"].to_numpy()[:-1]) & \
           (np.diff(t["frame"].to_numpy()) == 1)
    a = t.iloc[:-1][same]
    b = t.iloc[1:][same]
    out = pd.DataFrame({
        "tap": b["tap"].to_numpy(), "particle": b["particle"].to_numpy(),
        "x_before_um": a["x_um"].to_numpy(), "y_before_um": a["y_um"].to_numpy(), "z_before_um": a["z_um"].to_numpy(),
        "x_um": b["x_um"].to_numpy(), "y_um": b["y_um"].to_numpy(), "z_um": b["z_um"].to_numpy(),
    })
    for ax in "xyz":
        out[f"d{ax}_um"] = out[f"{ax}_um"] - out[f"{ax}_before_um"]
    return out
