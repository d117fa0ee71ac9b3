"""The tapping model: dilation plus nonsequential steric redeposition, with optional jump inhibition.

Model (Ribiere et al., PRL; Philippe & Bideau, PRE 63, 051304 for the
redeposition, as reconstructed in ``docs/simulation.md``):

* N hard spheres of radius R = 1 in a box of side L (R), periodic in x and y,
  flat floor at z = 0 (centres z >= 1), free top.  float64 throughout.
* **Tap** = dilation ``z - 1 -> (z - 1)(1 + eps)`` then redeposition.
* **Redeposition** (nonsequential): every sphere is *mobile* after the
  dilation.  In each *sweep* every mobile sphere, visited bottom to top (cell
  layers of side ~2.1 R, which orders by height to within a cell), moves once
  by ``s v*/|v*|`` where v* = argmin |v - g|^2 subject to n_k . v >= 0 for
  its contacts (free fall, rolling on one sphere, rolling in the groove of
  two): constant speed, so a sphere rolls down a shallow slope as fast as it
  falls.  ``roll = "proportional"`` (``--roll proportional``)
  moves by s v* instead: speed proportional to gravity's tangential
  component (s sin a on a slope a), the noise ball scaled by |v*| alike, free
  fall unchanged, the snap of groove rolling to the groove circle's lowest
  point still done once that point is within s; it is an option for model
  studies, the default is ``"constant"``.  The move is cut at the
  first new contact (analytic, straight segment), then re-projected onto the contacts to remove the
  second-order penetration of rolling.  A sphere with v* = 0 (floor, or the
  vertical inside the cone of its contact normals) is supported and skipped
  until a neighbour moves.  The tap ends when a sweep moves nobody, or at the
  sweep cap (``capped`` in phi.csv).  So all spheres settle together in steps
  of at most s; none goes all the way down first.
* Optional **noise** (Mehta-Barker-style stochastic moves): the move
  s v*/|v*| is perturbed by a random vector uniform in a ball of radius
  ``noise * s``; a perturbed move that would go up or into a contact falls
  back to s v*/|v*|.  Random numbers come from a counter-based hash of
  (seed, tap, sweep, sphere), so runs are bit-identical whatever the threads
  or resume point.  ``noise = 0`` makes the tap a deterministic map.
* **Jump inhibition** (the PRL's rule): if a sphere's net displacement
  d_i = |r_i - r_i(before the tap)| (3D, unwrapped, measured from the packing
  before the dilation) exceeds 2<d> while its net dz < 0, the displacement is
  accepted only with probability exp(-(d_i - 2<d>)/delta), delta = (R - 2<d>)
  / ln(10^6) so that the probability is 1e-6 at d_i = R.  <d> is the mean net
  per-tap displacement of the sphere's *layer* in the previous tap; layers are
  horizontal slabs of thickness ``inhibit_layer`` (default 2R = one diameter)
  by pre-tap height, k = floor((z - 1) / inhibit_layer); for the first tap
  <d> = 0.  Implementation: one uniform u_i per sphere and tap gives the
  largest acceptable displacement d*_i = 2<d> - delta ln u_i (then
  P(d_i accepted) = P(d*_i >= d_i) = the PRL's probability, for every d_i at
  once, so re-trying every sweep cannot let a jump through); a move that
  would take the sphere beyond d*_i downwards is refused and the sphere is
  frozen where it is for the rest of the tap (an obstacle for the others).

Defaults: step s = 0.02 R, noise = 0.01.  The reading decisions, the calibration of s and noise, and what
the model does and does not reproduce of the paper are in ``docs/simulation.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tapjump.config import Config
from tapjump.conventions import PHI_COLUMNS, SIM_JUMP_THRESHOLDS_D, layer_index
from tapjump.errors import ParameterError

from . import _kernels as K
from .packing import FLOOR_EXCLUSION_R, SURFACE_EXCLUSION_R, bulk_limits, phi_slab

__all__ = ["SimConfig", "State", "TapResult", "initial_packing", "do_tap", "cell_columns", "redeposit",
           "JUMP_THRESHOLDS_D", "inhibition_thresholds"]

#: Jump thresholds (net per-tap displacement with dz < 0), in diameters D.
JUMP_THRESHOLDS_D = SIM_JUMP_THRESHOLDS_D


def _ordered(row: dict) -> dict:
    head = {k: row[k] for k in PHI_COLUMNS if k in row}
    head.update({k: v for k, v in row.items() if k not in head})
    return head


#: Most centres a pile may have per R^2 of floor before the box is "too small" (pile ~ 600 R tall).
_MAX_PILE_HEIGHT_R = 600.0


@dataclass
class SimConfig(Config):
    """Every parameter of a simulation run (saved in ``run.json``).

    Lengths in R (sphere radius = 1).  Reading a saved configuration ignores
    keys it does not know, and gives fields that older runs did not record the
    value those runs used (``skin`` 0: cell lists only; ``roll`` constant).
    """

    _what = "simulation parameters"
    _tuple_fields = ("jump_thresholds_D",)
    _ignore_unknown = True

    n: int = 4096
    taps: int = 10000
    eps: float = 0.05
    seed: int = 0
    box: float = 32.0
    step: float = 0.02
    noise: float = 0.01
    roll: str = "constant"
    inhibit_jumps: bool = False
    inhibit_layer: float = 2.0
    inhibit_p_at_R: float = 1e-6
    max_sweeps: int = 5000
    skin: float = 0.0
    gas_phi: float = 0.10
    save_every: int = 1
    checkpoint_every: int = 100
    floor_exclusion: float = FLOOR_EXCLUSION_R
    surface_exclusion: float = SURFACE_EXCLUSION_R
    jump_thresholds_D: tuple = JUMP_THRESHOLDS_D

    def validate(self) -> None:
        """Raise :class:`ParameterError` for any value that cannot work."""
        if not isinstance(self.n, (int, np.integer)) or self.n <= 0:
            raise ParameterError(f"n = {self.n!r}: the number of spheres must be a positive integer; "
                                 "give e.g. --n 4096")
        if self.taps < 0:
            raise ParameterError(f"taps = {self.taps}: must be >= 0; give e.g. --taps 10000")
        if not (self.eps >= 0) or not math.isfinite(self.eps):
            raise ParameterError(f"eps = {self.eps}: the dilation must be a finite number >= 0; "
                                 "give e.g. --eps 0.05")
        if not (0 < self.step <= 0.1):
            raise ParameterError(f"step = {self.step}: the redeposition step must be in (0, 0.1] R; "
                                 "give e.g. --step 0.02")
        if not (0 <= self.noise <= 2):
            raise ParameterError(f"noise = {self.noise}: must be in [0, 2]; give e.g. --noise 0")
        if not isinstance(self.roll, str) or self.roll not in K.ROLL_CODES:
            raise ParameterError(f"roll = {self.roll!r}: the rolling rule must be one of "
                                 f"{', '.join(map(repr, K.ROLL_CODES))}; give e.g. --roll constant")
        if not (math.isfinite(self.box) and self.box > 0):
            raise ParameterError(f"box = {self.box}: the box side must be a positive number of R")
        if self.box < MIN_BOX_R:
            raise ParameterError(
                f"box = {self.box} R is too small: below {MIN_BOX_R:g} R (4 D) the floor is so narrow that "
                "arches span the periodic box and the redeposition can overlap spheres (seen at 6.4-7.3 R); "
                f"give --box {MIN_BOX_R:g} or more")
        if cell_columns(self) < 3:
            raise ParameterError(
                f"box = {self.box} R is too small: the periodic cell list needs a side of at least "
                f"{3 * _min_cell(self):.2f} R; give a larger --box")
        height = self.n * (4.0 / 3.0) * math.pi / (self.box ** 2 * 0.55)
        if height > _MAX_PILE_HEIGHT_R:
            raise ParameterError(
                f"box = {self.box} R is too small for n = {self.n}: the pile would be about "
                f"{height:.0f} R tall (limit {_MAX_PILE_HEIGHT_R:.0f} R); give a larger --box "
                "or fewer spheres")
        if not (0 < self.gas_phi <= 0.3):
            raise ParameterError(f"gas_phi = {self.gas_phi}: the initial gas fraction must be in (0, 0.3]")
        if not (self.skin >= 0 and math.isfinite(self.skin)):
            raise ParameterError(f"skin = {self.skin}: the Verlet skin must be >= 0 R (0 = cell lists only)")
        if self.max_sweeps < 1:
            raise ParameterError(f"max_sweeps = {self.max_sweeps}: must be >= 1")
        if self.save_every < 1 or self.checkpoint_every < 1:
            raise ParameterError("save_every and checkpoint_every must be >= 1 taps")
        if not (self.inhibit_layer > 0):
            raise ParameterError(f"inhibit_layer = {self.inhibit_layer}: the layer thickness must be > 0 R")
        if not (0 < self.inhibit_p_at_R < 1):
            raise ParameterError(f"inhibit_p_at_R = {self.inhibit_p_at_R}: must be in (0, 1)")
        for name in ("floor_exclusion", "surface_exclusion"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(v) and v >= 0):
                raise ParameterError(f"{name} = {v!r}: the bulk slab's margin must be a finite number >= 0 R "
                                     f"(default {getattr(SimConfig, name)})")
        thr = tuple(self.jump_thresholds_D)
        if not thr or not all(isinstance(t, (int, float, np.integer, np.floating)) and math.isfinite(t)
                              and 0 < t <= 1 for t in thr):
            raise ParameterError(f"jump_thresholds_D = {thr!r}: give thresholds in (0, 1] D")

    @classmethod
    def _upgrade(cls, kw: dict) -> dict:
        kw.setdefault("skin", 0.0)         # runs without the key used the cell list only
        kw.setdefault("roll", "constant")  # runs without the key moved at constant speed
        return kw


class SimulationWarning(UserWarning):
    """A run finished, but some taps did not settle (sweep cap) or a parameter limits the model."""


#: Smallest floor side (R) accepted: at 6.4-7.3 R, 64 spheres settled from a gas overlapped by up to 0.5 R
#: in 1-2 of 3-8 seeds (box-spanning arches); 7.6 R and up were clean in 8 of 8 (``tapjump bench stress``).
MIN_BOX_R = 8.0


def _min_cell(cfg: SimConfig) -> float:
    return 2.0 + 5.0 * cfg.step * (1.0 + cfg.noise) + 1e-6


def cell_columns(cfg: SimConfig) -> int:
    """Cell columns per box side: the most with side >= 2 + 5 s (1 + noise) R + 1e-6 R (a margin for rounding)."""
    return int(cfg.box / _min_cell(cfg))


@dataclass
class State:
    """Everything the next tap depends on (what a checkpoint holds)."""

    tap: int
    pos: np.ndarray  # (N, 3) wrapped, R
    img: np.ndarray  # (N, 2) int32
    layer_mean_d: np.ndarray = field(default_factory=lambda: np.zeros(0))  # previous tap, R

    def unwrapped(self, L: float) -> np.ndarray:
        u = self.pos.copy()
        u[:, :2] += L * self.img
        return u


@dataclass
class TapResult:
    """Per-tap measurements (one row of phi.csv) and the jump events."""

    row: dict
    jumps: dict  # column -> array


def initial_packing(cfg: SimConfig) -> tuple[State, dict]:
    """Loose initial packing: a random gas at ``gas_phi`` settled by the same redeposition.

    The gas is a random sequential addition in [0, L)^2 x [1, 1 + H], H =
    N (4/3) pi / (L^2 gas_phi); it is then redeposited (no dilation) with the
    run's step, noise and rolling rule, tap counter 0.

    Returns
    -------
    state : State
        Tap 0.
    info : dict
        ``sweeps``, ``capped`` of the settling.
    """
    cfg.validate()
    L = float(cfg.box)
    height = cfg.n * (4.0 / 3.0) * math.pi / (L * L * cfg.gas_phi)
    pos, ok = K.random_gas(cfg.n, L, height, np.uint64(cfg.seed))
    if not ok:
        raise ParameterError(f"gas_phi = {cfg.gas_phi}: could not place the random gas; lower it")
    img = np.zeros((cfg.n, 2), np.int32)
    mobile = np.ones(cfg.n, np.uint8)
    frozen = np.zeros(cfg.n, np.uint8)
    dstar = np.full(cfg.n, np.inf)
    sweeps, capped, _, _ = K.settle(pos, img, L, cell_columns(cfg), cfg.step, cfg.noise,
                                    np.uint64(cfg.seed), 0, 10 ** 7, mobile, frozen, pos.copy(), dstar,
                                    False, cfg.skin, K.ROLL_CODES[cfg.roll])
    return State(0, pos, img, np.zeros(0)), {"sweeps": int(sweeps), "capped": bool(capped)}


def _layers(z: np.ndarray, thickness: float) -> np.ndarray:
    """Inhibition layer of each height (R): layers of ``thickness`` from the floor contact z = R = 1."""
    return np.maximum(layer_index(z, 1.0, thickness), 0)


def inhibition_thresholds(cfg: SimConfig, state: State) -> np.ndarray:
    """Largest accepted net downward displacement d*_i (R) of every sphere for the next tap.

    d*_i = 2<d>_k - delta_k ln u_i, delta_k = (1 - 2<d>_k) / ln(1 / p_R) with
    <d>_k the previous tap's mean displacement of sphere i's layer k (0 for the
    first tap and for layers above the previous tap's highest one; a layer left
    empty below it takes the previous tap's mean over all spheres), u_i uniform
    from the run's counter-based generator (stream 3, tap, sphere).  ``inf``
    where 2<d> >= R.
    """
    n = state.pos.shape[0]
    k = _layers(state.pos[:, 2], cfg.inhibit_layer)
    md = np.zeros(n)
    lm = state.layer_mean_d
    inside = k < lm.size
    md[inside] = lm[k[inside]]
    tap = state.tap + 1
    u = np.array([K.uniform(np.uint64(cfg.seed), K.STREAM_INHIBIT, tap, i, 0) for i in range(n)])
    delta = (1.0 - 2.0 * md) / math.log(1.0 / cfg.inhibit_p_at_R)
    return np.where(delta > 0, 2.0 * md - np.maximum(delta, 1e-300) * np.log(u), np.inf)


def do_tap(cfg: SimConfig, state: State) -> TapResult:
    """Apply one tap to ``state`` in place and measure it.

    Returns
    -------
    TapResult
        ``row``: tap, phi_bulk, mean_disp_D, jumps_020/025/035 (net per-tap
        displacement above 0.2/0.25/0.35 D with dz < 0, anywhere),
        jumps_025_bulk (those whose pre-tap centre was in the bulk slab),
        sweeps, capped, min_gap_R, min_z_R (lowest centre above z = 1),
        unsupported (spheres left with v* != 0: inhibited spheres frozen in
        mid-fall, and, without inhibition, one or two spheres at a marginal
        3-contact position whose every move was undone, see n_undone: in 0.2-0.5 %
        of the taps of the deterministic map (noise 0), in 5.0 % of those of the
        noise-0.01 paper run (495 of 10^4 taps, at most 2 spheres); such a sphere
        moves < 0.014 D in the next tap),
        n_inhibited, n_undone, h_surface_R, bulk_lo_R, bulk_hi_R, mean_dz_D.
        ``jumps``: the events above the lowest threshold.
    """
    L = float(cfg.box)
    nc = cell_columns(cfg)
    n = state.pos.shape[0]
    pre = state.unwrapped(L)
    lo_pre, hi_pre = bulk_limits(state.pos, L, cfg.floor_exclusion, cfg.surface_exclusion)
    if cfg.inhibit_jumps:
        dstar = inhibition_thresholds(cfg, state)
    else:
        dstar = np.full(n, np.inf)
    state.pos[:, 2] = 1.0 + (state.pos[:, 2] - 1.0) * (1.0 + cfg.eps)
    mobile = np.ones(n, np.uint8)
    frozen = np.zeros(n, np.uint8)
    tap = state.tap + 1
    sweeps, capped, n_inh, n_undone = K.settle(
        state.pos, state.img, L, nc, cfg.step, cfg.noise, np.uint64(cfg.seed), tap,
        cfg.max_sweeps, mobile, frozen, pre, dstar, False, cfg.skin, K.ROLL_CODES[cfg.roll])
    if capped:
        import warnings

        warnings.warn("a tap stopped at the sweep cap with spheres still moving: its packing is not fully "
                      "settled (phi.csv, column capped, counts them); raise max_sweeps (--max-sweeps)",
                      SimulationWarning, stacklevel=2)
    state.tap = tap
    post = state.unwrapped(L)
    disp = post - pre
    d = np.sqrt((disp ** 2).sum(axis=1))
    dz = disp[:, 2]
    # layer means for the next tap's inhibition, by pre-tap layer
    k = _layers(pre[:, 2], cfg.inhibit_layer)
    sums = np.bincount(k, weights=d)
    cnt = np.bincount(k)
    state.layer_mean_d = np.where(cnt > 0, sums / np.maximum(cnt, 1), d.mean())
    gap, zgap = K.min_gap(state.pos, L, nc)
    if gap < -2e-9 or zgap < 0.0:  # hard-sphere invariants, checked every tap
        raise RuntimeError(f"tap {tap}: hard-sphere constraint violated (min gap {gap:.3g} R, "
                           f"lowest centre {zgap:.3g} R above z = R); this is a bug, please report it")
    lo, hi = bulk_limits(state.pos, L, cfg.floor_exclusion, cfg.surface_exclusion)
    row = {
        "tap": tap,
        "phi_bulk": phi_slab(state.pos[:, 2], L, lo, hi),
        "mean_disp_D": float(d.mean() / 2.0),
    }
    down = dz < 0
    for thr in cfg.jump_thresholds_D:
        row[f"jumps_{round(thr * 100):03d}"] = int(np.count_nonzero(down & (d > 2.0 * thr)))
    inbulk = (pre[:, 2] >= lo_pre) & (pre[:, 2] <= hi_pre)
    row["jumps_025_bulk"] = int(np.count_nonzero(down & (d > 0.5) & inbulk))
    row.update({
        "sweeps": int(sweeps), "capped": bool(capped), "min_gap_R": float(gap),
        "unsupported": int(K.unsupported(state.pos, L, nc)),
        "min_z_R": float(zgap), "n_inhibited": int(n_inh), "n_undone": int(n_undone),
        "h_surface_R": float(bulk_limits(state.pos, L, 0.0, 0.0)[1]),
        "bulk_lo_R": float(lo), "bulk_hi_R": float(hi),
        "median_disp_D": float(np.median(d) / 2.0),
        "mean_dz_D": float(dz.mean() / 2.0),
    })
    thr0 = 2.0 * min(cfg.jump_thresholds_D)
    sel = np.flatnonzero(down & (d > thr0))
    jumps = {
        "tap": np.full(sel.size, tap, np.int64), "sphere": sel.astype(np.int64),
        "x_before": pre[sel, 0], "y_before": pre[sel, 1], "z_before": pre[sel, 2],
        "x_after": post[sel, 0], "y_after": post[sel, 1], "z_after": post[sel, 2],
        "d_D": d[sel] / 2.0, "dz_D": dz[sel] / 2.0,
    }
    return TapResult(_ordered(row), jumps)


def tap0_row(cfg: SimConfig, state: State) -> dict:
    """The phi.csv row of the initial packing (tap 0): no displacement, no jumps."""
    L = float(cfg.box)
    nc = cell_columns(cfg)
    lo, hi = bulk_limits(state.pos, L, cfg.floor_exclusion, cfg.surface_exclusion)
    gap, zgap = K.min_gap(state.pos, L, nc)
    row = {"tap": 0, "phi_bulk": phi_slab(state.pos[:, 2], L, lo, hi), "mean_disp_D": 0.0}
    for thr in cfg.jump_thresholds_D:
        row[f"jumps_{round(thr * 100):03d}"] = 0
    row["jumps_025_bulk"] = 0
    row.update({"sweeps": 0, "capped": False, "min_gap_R": float(gap), "min_z_R": float(zgap),
                "unsupported": int(K.unsupported(state.pos, L, nc)),
                "n_inhibited": 0, "n_undone": 0,
                "h_surface_R": float(bulk_limits(state.pos, L, 0.0, 0.0)[1]),
                "bulk_lo_R": float(lo), "bulk_hi_R": float(hi), "median_disp_D": 0.0,
                "mean_dz_D": 0.0})
    return _ordered(row)


def redeposit(pos: np.ndarray, box: float, *, step: float = 0.02, noise: float = 0.0, seed: int = 0,
              max_sweeps: int = 10 ** 6, skin: float = 0.0,
              roll: str = "constant") -> tuple[np.ndarray, np.ndarray, dict]:
    """Settle arbitrary non-overlapping spheres by the redeposition alone (no dilation).

    Parameters
    ----------
    pos : (N, 3) ndarray, R
        Centres; x and y are wrapped into [0, box).
    box : float, R
        Box side.
    step, noise, seed, max_sweeps, skin, roll
        As in :class:`SimConfig`.

    Returns
    -------
    pos : (N, 3) ndarray, R
        Settled wrapped centres.
    img : (N, 2) ndarray of int32
        Image counts, relative to the wrapped input.
    info : dict
        ``sweeps``, ``capped``.
    """
    cfg = SimConfig(n=len(pos), box=box, step=step, noise=noise, seed=seed, skin=skin, roll=roll)
    cfg.validate()
    p = np.array(pos, dtype=float, copy=True)
    if p.ndim != 2 or p.shape[1] != 3 or not np.isfinite(p).all():
        raise ParameterError("pos: need an (N, 3) array of finite centres in R")
    if (p[:, 2] < 1.0).any():
        raise ParameterError("pos: centres below z = 1 R go through the floor; lift them")
    p[:, :2] = np.mod(p[:, :2], box)
    p[:, :2] = np.where(p[:, :2] >= box, 0.0, p[:, :2])
    img = np.zeros((len(p), 2), np.int32)
    n = len(p)
    sweeps, capped, _, _ = K.settle(p, img, float(box), cell_columns(cfg), step, noise, np.uint64(seed),
                                    0, max_sweeps, np.ones(n, np.uint8), np.zeros(n, np.uint8),
                                    p.copy(), np.full(n, np.inf), False, skin, K.ROLL_CODES[roll])
    return p, img, {"sweeps": int(sweeps), "capped": bool(capped)}
