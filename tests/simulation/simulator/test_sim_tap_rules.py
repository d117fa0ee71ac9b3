"""The rules of ``simulation/simulator/tap.py`` pinned against answers derived by hand or in plain numpy.

* ``SimConfig.validate``: every limit, accepted exactly at its boundary and refused just past it, with an
  error that names the parameter; the pile-height limit at a box where the height is exactly 600 R.
* ``cell_columns`` (the most cells per side at least 2 + 5 s (1 + noise) R wide, with a 1e-6 R margin),
  ``State.unwrapped``, and what ``SimConfig.from_dict`` fills in for old runs.
* ``inhibition_thresholds`` of a hand-made state: d*_i = 2<d>_k - delta_k ln u_i, delta_k = (1 - 2<d>_k) /
  ln(1 / p_R), layers k = floor((z - 1) / thickness) clamped at 0, u_i from stream 3 of the generator.
* ``do_tap``: free-falling isolated spheres (and one rolling off a floor sphere) whose final positions are
  known, so that the jump counts, the bulk jumps, the event table and the per-layer means are exact; a
  fall of exactly 0.25 D is no 0.25 D jump; an inhibited sphere stops within one step of d*; every column
  of a real tap's row recomputed in numpy from the two packings; eps = 0 is the redeposition alone; the
  hard-sphere invariant check.
* ``tap0_row`` recomputed in numpy; ``initial_packing`` is ``redeposit`` of the random gas of height
  N (4/3) pi / (L^2 gas_phi); ``redeposit``'s input checks, wrapping into [0, L), defaults and sweep cap.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tapjump.conventions import PHI_COLUMNS
from tapjump.errors import ParameterError
from tapjump.simulation.simulator import _kernels as K
from tapjump.simulation.simulator.tap import (SimConfig, State, cell_columns, do_tap, inhibition_thresholds,
                                              initial_packing, redeposit, tap0_row)

# ----------------------------------------------------------------------------- plain-numpy measurements


def _slab_phi(z, L, a, b):
    """Packing fraction of the slab [a, b]: pi * integral of (1 - (t - z)^2) dt over each sphere's part."""
    lo = np.maximum(a, z - 1.0)
    hi = np.minimum(b, z + 1.0)
    vol = np.pi * ((hi - lo) - ((hi - z) ** 3 - (lo - z) ** 3) / 3.0)
    return float(np.where(hi > lo, vol, 0.0).sum() / (L * L * (b - a)))


def _surface(pos, L):
    """Mean over the occupied columns of an 8 x 8 grid of the highest sphere top."""
    top = {}
    for x, y, z in pos:
        key = (min(int(x / L * 8), 7), min(int(y / L * 8), 7))
        top[key] = max(top.get(key, -np.inf), z + 1.0)
    return float(np.mean(list(top.values())))


def _bulk(pos, L, floor_excl, surf_excl):
    hs = _surface(pos, L)
    a, b = floor_excl, hs - surf_excl
    return (0.0, hs) if b - a < 2.0 else (a, b)


def _min_gap(pos, L):
    d = pos[:, None, :] - pos[None, :, :]
    d[..., :2] -= L * np.round(d[..., :2] / L)
    r = np.linalg.norm(d, axis=2)
    np.fill_diagonal(r, np.inf)
    return float(r.min() - 2.0)


def _key(thr):
    return f"jumps_{round(thr * 100):03d}"


def _keys_in_order(thresholds):
    """phi.csv's contract columns first (those present), then the others in the order the row adds them."""
    rest = [_key(t) for t in thresholds] + ["jumps_025_bulk", "sweeps", "capped", "min_gap_R", "unsupported",
                                            "min_z_R", "n_inhibited", "n_undone", "h_surface_R", "bulk_lo_R",
                                            "bulk_hi_R", "median_disp_D", "mean_dz_D"]
    head = [c for c in PHI_COLUMNS if c in rest or c in ("tap", "phi_bulk", "mean_disp_D")]
    return head + [c for c in rest if c not in head]


# ----------------------------------------------------------------------------- SimConfig.validate

GOOD = [dict(n=1, box=8.0), dict(n=np.int64(64), box=8.0), dict(taps=0), dict(eps=0.0), dict(step=0.1),
        dict(noise=0.0), dict(noise=2.0, box=8.0), dict(roll="proportional"), dict(box=8.0),
        dict(gas_phi=0.3), dict(skin=0.0), dict(max_sweeps=1), dict(save_every=1, checkpoint_every=1),
        dict(inhibit_layer=0.5), dict(inhibit_p_at_R=0.999), dict(floor_exclusion=0.0, surface_exclusion=0.0),
        dict(jump_thresholds_D=(0.35, 0.25, 0.2, 1.0))]

BAD = [
    (dict(n=2.0), "n = 2.0"), (dict(n=0), "n = 0"), (dict(taps=-1), "taps = -1"),
    (dict(eps=-1e-12), "eps"), (dict(eps=float("inf")), "eps = inf"), (dict(eps=float("nan")), "eps"),
    (dict(step=0.0), "step"), (dict(step=0.1000001), "step"), (dict(step=2.0), "step"),
    (dict(noise=-1e-9), "noise"), (dict(noise=2.0000001), "noise"), (dict(noise=2.5), "noise"),
    (dict(roll="sideways"), "roll"), (dict(roll=["constant"]), "roll"), (dict(roll=1), "roll"),
    (dict(box=float("inf")), "positive number"), (dict(box=float("nan")), "positive number"),
    (dict(box=0.0), "positive number"), (dict(box=-8.0), "positive number"),
    (dict(box=0.5), "too small: below 8 R"), (dict(box=7.99), "arches span the periodic box"),
    (dict(box=8.0, step=0.1, noise=2.0), "periodic cell list needs a side of at least 10.50 R"),
    (dict(gas_phi=0.0), "gas_phi"), (dict(gas_phi=0.3000001), "gas_phi"), (dict(gas_phi=1.0), "gas_phi"),
    (dict(skin=-1e-9), "skin"), (dict(skin=float("inf")), "skin"), (dict(skin=float("nan")), "skin"),
    (dict(max_sweeps=0), "max_sweeps"), (dict(save_every=0), "save_every"),
    (dict(checkpoint_every=0), "checkpoint_every"), (dict(inhibit_layer=0.0), "inhibit_layer"),
    (dict(inhibit_layer=float("nan")), "inhibit_layer"), (dict(inhibit_p_at_R=0.0), "inhibit_p_at_R"),
    (dict(inhibit_p_at_R=1.0), "inhibit_p_at_R"), (dict(inhibit_p_at_R=1.5), "inhibit_p_at_R"),
    (dict(floor_exclusion=-1e-9), "floor_exclusion"), (dict(surface_exclusion=float("nan")), "surface_exclusion"),
    (dict(floor_exclusion="4"), "floor_exclusion"),
    (dict(jump_thresholds_D=(0.2, 0.25, 0.35, 0.0)), r"in \(0, 1\] D"),
    (dict(jump_thresholds_D=(0.2, 0.25, 0.35, 1.5)), "jump_thresholds_D"), (dict(jump_thresholds_D=()), "jump_thr"),
]


@pytest.mark.parametrize("kw", GOOD, ids=lambda kw: ",".join(f"{k}={v}" for k, v in kw.items()))
def test_values_at_the_limits_are_accepted(kw):
    SimConfig(**kw).validate()


@pytest.mark.parametrize("kw, match", BAD, ids=[",".join(f"{k}={v}" for k, v in kw.items()) for kw, _ in BAD])
def test_values_past_the_limits_are_refused_naming_the_parameter(kw, match):
    with pytest.raises(ParameterError, match=match):
        SimConfig(**kw).validate()


def _box_for_height_600(n):
    """A box side at which the pile height n (4/3) pi / (L^2 0.55) (a pile at Phi 0.55) is exactly 600 R."""
    b0 = math.sqrt(n * (4.0 / 3.0) * math.pi / (600.0 * 0.55))
    for b in (b0, *np.nextafter(b0, [0.0, 99.0]), *np.nextafter(np.nextafter(b0, [0.0, 99.0]), [0.0, 99.0])):
        if n * (4.0 / 3.0) * math.pi / (float(b) ** 2 * 0.55) == 600.0:
            return float(b)
    return None


def test_the_pile_height_limit_accepts_exactly_600_R_and_refuses_more():
    n, box = next((n, b) for n in range(5100, 5400) if (b := _box_for_height_600(n)) is not None)
    assert box >= 8.0
    SimConfig(n=n, box=box).validate()                      # 600 R tall: the limit itself
    with pytest.raises(ParameterError, match=f"too small for n = {n + 1}: the pile would be about 600 R"):
        SimConfig(n=n + 1, box=box).validate()                # 600.1 R
    with pytest.raises(ParameterError, match="too small for n"):
        SimConfig(n=200000, box=32.0).validate()            # 1487 R
    SimConfig(n=80000, box=32.0).validate()                   # 595 R


# ----------------------------------------------------------------------------- cells, images, old configs


@pytest.mark.parametrize("step, noise", [(0.02, 0.0), (0.05, 0.5), (0.1, 1.0)])
@pytest.mark.parametrize("k", [4, 7])
def test_cells_are_the_most_of_side_at_least_the_reach_plus_a_margin(step, noise, k):
    side = 2.0 + 5.0 * step * (1.0 + noise)   # two radii plus five (noisy) steps, the kernel's reach
    # a box of exactly k reach-sized cells: the 1e-6 R margin leaves room for k - 1 only
    assert cell_columns(SimConfig(box=k * side, step=step, noise=noise)) == k - 1
    # 1e-5 R more per cell: k cells
    assert cell_columns(SimConfig(box=k * (side + 1e-5), step=step, noise=noise)) == k


def test_unwrapped_adds_the_box_side_per_image():
    pos = np.array([[1.0, 2.0, 3.0], [7.5, 0.5, 1.0]])
    s = State(0, pos.copy(), np.array([[1, -2], [0, 3]], np.int32))
    np.testing.assert_array_equal(s.unwrapped(8.0), [[9.0, -14.0, 3.0], [7.5, 24.5, 1.0]])
    np.testing.assert_array_equal(s.pos, pos)   # the state itself is left wrapped


def test_configs_of_old_runs_get_the_rules_those_runs_used():
    d = SimConfig(roll="proportional", skin=0.6).to_dict()
    assert SimConfig.from_dict(d).roll == "proportional" and SimConfig.from_dict(d).skin == 0.6
    del d["roll"], d["skin"]
    old = SimConfig.from_dict(d)
    assert old.roll == "constant" and old.skin == 0.0


# ----------------------------------------------------------------------------- inhibition thresholds


def test_inhibition_thresholds_of_a_hand_made_state():
    layer, p_R, seed, tap = 1.5, 1e-3, 11, 5
    cfg = SimConfig(n=9, box=8.0, seed=seed, inhibit_jumps=True, inhibit_layer=layer, inhibit_p_at_R=p_R)
    z = np.array([1.0 - 1e-12, 1.0, 2.4999, 2.5, 4.0, 5.5, 7.0, 8.5, 100.0])
    layers = [0, 0, 0, 1, 2, 3, 4, 5, 66]          # floor((z - 1) / 1.5), below the floor contact: 0
    means = np.array([0.0, 0.05, 0.2, 0.5, 0.7])    # <d> of layers 0-4 in the previous tap; none above
    pos = np.column_stack([np.linspace(0.5, 7.5, 9), np.full(9, 4.0), z])
    state = State(tap, pos, np.zeros((9, 2), np.int32), means)
    got = inhibition_thresholds(cfg, state)
    assert got.shape == (9,)
    want = []
    for i, k in enumerate(layers):
        md = means[k] if k < means.size else 0.0
        delta = (1.0 - 2.0 * md) / math.log(1.0 / p_R)
        u = K.uniform(np.uint64(seed), 3, tap + 1, i, 0)    # stream 3, the coming tap, sphere i
        want.append(2.0 * md - delta * math.log(u) if delta > 0 else math.inf)
    want = np.array(want)
    assert np.isinf(want[[5, 6]]).all()    # 2<d> = R and 2<d> > R: nothing is inhibited
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    np.testing.assert_allclose(got[np.isfinite(want)], want[np.isfinite(want)], rtol=1e-13)
    # with no history (the first tap) every layer has <d> = 0: d* = -ln(u) / ln(1 / p_R)
    fresh = inhibition_thresholds(cfg, State(0, pos, np.zeros((9, 2), np.int32)))
    u1 = np.array([K.uniform(np.uint64(seed), 3, 1, i, 0) for i in range(9)])
    np.testing.assert_allclose(fresh, -np.log(u1) / math.log(1.0 / p_R), rtol=1e-13)


def test_an_inhibited_sphere_stops_within_one_step_of_its_threshold():
    step, seed = 0.02, 7
    pos = np.array([[4.0, 4.0, 9.0], [1.0, 1.0, 1.0]])     # one sphere in mid-air, one on the floor
    means = np.full(5, 0.1)                                  # <d> = 0.1 R in every layer, the sphere's (4) too
    cfg = SimConfig(n=2, box=8.0, eps=0.05, seed=seed, noise=0.0, step=step, inhibit_jumps=True)
    state = State(3, pos.copy(), np.zeros((2, 2), np.int32), means.copy())
    delta = (1.0 - 0.2) / math.log(1e6)
    dstar = 0.2 - delta * math.log(K.uniform(np.uint64(seed), 3, 4, 0, 0))
    assert 0.2 < dstar < 8.0                                  # it cannot fall the 8 R to the floor
    r = do_tap(cfg, state)
    d = np.linalg.norm(state.pos[0] - pos[0])
    assert state.pos[0, 2] < pos[0, 2] and dstar - step < d <= dstar
    np.testing.assert_array_equal(state.pos[0, :2], pos[0, :2])
    np.testing.assert_array_equal(state.pos[1], pos[1])
    assert r.row["n_inhibited"] == 1 and r.row["unsupported"] == 1   # frozen in mid-fall
    assert r.row["tap"] == 4 and r.row["jumps_020"] == 0
    # the same tap without inhibition: straight down to the floor
    free = State(3, pos.copy(), np.zeros((2, 2), np.int32), means.copy())
    r = do_tap(cfg.replace(inhibit_jumps=False), free)
    np.testing.assert_allclose(free.pos[0], [4.0, 4.0, 1.0], atol=1e-9)
    assert r.row["n_inhibited"] == 0 and r.row["unsupported"] == 0


# ----------------------------------------------------------------------------- do_tap, analytic


def _falling_spheres():
    """Isolated spheres that fall straight to the floor, and one (11) that rolls off a floor sphere (10).

    Box 16 R; the spheres sit on a 4 R grid, one per column of the 8 x 8 surface grid except 10 and 11,
    which share one.  Pre-tap heights are chosen so that h_s = 10 R exactly (11 columns, tops summing to
    110 R): with exclusions 2 R and 5 R the pre-tap bulk slab is [2, 5] R, and spheres 2 and 6 sit on its
    edges.
    """
    z = [1.0, 1.5, 2.0, 2.25, 3.0, 2.9375, 5.0, 5.0625, 4.0, 67.75]
    xy = [(3.0 + 4 * (i // 4), 3.0 + 4 * (i % 4)) for i in range(len(z))]
    pos = np.array([[x, y, h] for (x, y), h in zip(xy, z)] + [[11.0, 11.0, 1.0], [11.3, 11.0, 4.5]])
    after = pos.copy()
    after[:, 2] = 1.0
    after[11, 0] = 13.0           # rolled off sphere 10 in the plane of the contact, lands touching it
    img = np.zeros((len(pos), 2), np.int32)
    img[8] = (1, -1)              # sphere 8 is one image over in x and one back in y
    return pos, img, after


def test_a_tap_of_falling_spheres_counts_jumps_and_layers_exactly():
    pos, img, after = _falling_spheres()
    L, n = 16.0, len(pos)
    thresholds = (0.25, 0.5, 0.625)                   # D: 0.5, 1.0, 1.25 R, which spheres 1-3 fall exactly
    cfg = SimConfig(n=n, box=L, eps=0.25, noise=0.0, floor_exclusion=2.0, surface_exclusion=5.0,
                    jump_thresholds_D=thresholds, inhibit_layer=1.5, max_sweeps=10 ** 5)
    assert _bulk(pos, L, 2.0, 5.0) == (2.0, 5.0)
    state = State(4, pos.copy(), img.copy())
    res = do_tap(cfg, state)
    np.testing.assert_allclose(state.pos, after, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(state.img, img)

    shift = np.zeros((n, 3))
    shift[:, :2] = L * img
    pre, post = pos + shift, after + shift             # unwrapped
    disp = post - pre
    d, dz = np.linalg.norm(disp, axis=1), disp[:, 2]
    row = res.row
    assert list(row) == _keys_in_order(thresholds)
    assert row["tap"] == 5
    assert [row[_key(t)] for t in thresholds] == [9, 8, 7]       # d > 0.5, 1.0, 1.25 R (strictly)
    for t in thresholds:
        assert row[_key(t)] == np.count_nonzero((dz < 0) & (d > 2 * t))
    assert row["jumps_025_bulk"] == 7                            # 2-6, 8, 11: pre-tap z in [2, 5]
    assert row["mean_disp_D"] == pytest.approx(d.mean() / 2, abs=1e-9)
    assert row["median_disp_D"] == pytest.approx(np.median(d) / 2, abs=1e-9)
    assert row["mean_dz_D"] == pytest.approx(dz.mean() / 2, abs=1e-9)
    assert row["min_gap_R"] == pytest.approx(0.0, abs=1e-9)      # 11 touches 10
    assert row["min_z_R"] == pytest.approx(0.0, abs=1e-12)
    assert row["h_surface_R"] == pytest.approx(2.0, abs=1e-9)    # everybody on the floor
    assert (row["bulk_lo_R"], row["bulk_hi_R"]) == (0.0, row["h_surface_R"])   # too thin for a bulk
    assert row["phi_bulk"] == pytest.approx(n * 4 / 3 * np.pi / (L * L * 2.0), rel=1e-9)
    assert row["unsupported"] == 0 and row["n_inhibited"] == 0 and not row["capped"]
    top_fall = 66.75 * 1.25                                      # sphere 9 after the dilation, in steps of s
    assert math.ceil(top_fall / 0.02) <= row["sweeps"] <= math.ceil(top_fall / 0.02) + 3

    ev = res.jumps
    sel = [2, 3, 4, 5, 6, 7, 8, 9, 11]                          # d > 0.25 D (the lowest threshold), dz < 0
    np.testing.assert_array_equal(ev["sphere"], sel)
    np.testing.assert_array_equal(ev["tap"], [5] * len(sel))
    assert ev["sphere"].dtype == np.int64 and ev["tap"].dtype == np.int64
    for j, name in enumerate("xyz"):
        np.testing.assert_allclose(ev[f"{name}_before"], pre[sel, j], atol=1e-9)
        np.testing.assert_allclose(ev[f"{name}_after"], post[sel, j], atol=1e-9)
    assert ev["x_before"][sel.index(8)] == 27.0 and ev["y_before"][sel.index(8)] == -13.0
    np.testing.assert_allclose(ev["d_D"], d[sel] / 2, atol=1e-9)
    np.testing.assert_allclose(ev["dz_D"], dz[sel] / 2, atol=1e-9)

    # the next tap's inhibition <d>: mean net displacement per 1.5 R layer of pre-tap height
    k = np.floor((pos[:, 2] - 1.0) / 1.5).astype(int)
    lm = state.layer_mean_d
    assert lm.dtype == np.float64 and lm.shape == (k.max() + 1,)
    for layer in np.unique(k):
        assert lm[layer] == pytest.approx(d[k == layer].mean(), abs=1e-9)
    assert np.count_nonzero(k == 44) == 1 and lm[44] == pytest.approx(d[9], abs=1e-9)   # a layer of one


def test_a_fall_of_exactly_a_quarter_diameter_is_no_quarter_diameter_jump():
    """A single sphere 0.5 R above its floor contact falls 0.5 R = 0.25 D: above 0.20 D, not above 0.25 D."""
    cfg = SimConfig(n=1, box=8.0, eps=0.05, noise=0.0)
    state = State(np.int32(6), np.array([[2.0, 3.0, 1.5]]), np.zeros((1, 2), np.int32))   # a 32-bit counter
    res = do_tap(cfg, state)
    np.testing.assert_array_equal(state.pos, [[2.0, 3.0, 1.0]])
    row = res.row
    assert (row["jumps_020"], row["jumps_025"], row["jumps_035"], row["jumps_025_bulk"]) == (1, 0, 0, 0)
    assert (row["bulk_lo_R"], row["bulk_hi_R"]) == (0.0, 2.0)    # the sphere starts inside the (whole-pile) slab
    assert row["mean_disp_D"] == row["median_disp_D"] == 0.25 and row["mean_dz_D"] == -0.25
    assert row["min_gap_R"] == math.inf                           # no pair in reach
    np.testing.assert_array_equal(res.jumps["d_D"], [0.25])
    assert res.jumps["tap"].tolist() == [7] and res.jumps["tap"].dtype == np.int64   # the table's type


def test_every_column_of_a_real_taps_row_is_recomputed_from_the_two_packings():
    thresholds = (0.01, 0.02, 0.05)     # D: small enough that cage moves, up and down, cross them
    cfg = SimConfig(n=160, box=8.0, seed=3, eps=0.1, floor_exclusion=3.0, surface_exclusion=5.0,
                    jump_thresholds_D=thresholds)
    state, _ = initial_packing(cfg)
    L = cfg.box
    pre = state.unwrapped(L)
    lo_pre, hi_pre = _bulk(state.pos, L, 3.0, 5.0)
    res = do_tap(cfg, state)
    post = state.unwrapped(L)
    disp = post - pre
    d, dz = np.linalg.norm(disp, axis=1), disp[:, 2]
    lo, hi = _bulk(state.pos, L, 3.0, 5.0)
    assert lo == 3.0 and hi > lo + 2.0                          # a real bulk slab
    row = res.row
    assert list(row) == _keys_in_order(thresholds)
    for t in thresholds:
        assert row[_key(t)] == np.count_nonzero((dz < 0) & (d > 2 * t))
    assert np.count_nonzero((dz >= 0) & (d > 2 * thresholds[-1])) > 0   # risen spheres are no jumps
    inbulk = (pre[:, 2] >= lo_pre) & (pre[:, 2] <= hi_pre)
    assert row["jumps_025_bulk"] == np.count_nonzero((dz < 0) & (d > 0.5) & inbulk)
    assert row["tap"] == 1 and not row["capped"] and row["sweeps"] > 1
    assert row["mean_disp_D"] == pytest.approx(d.mean() / 2, rel=1e-12)
    assert row["median_disp_D"] == pytest.approx(np.median(d) / 2, rel=1e-12)
    assert row["mean_dz_D"] == pytest.approx(dz.mean() / 2, rel=1e-12)
    assert row["h_surface_R"] == pytest.approx(_surface(state.pos, L), rel=1e-12)
    assert (row["bulk_lo_R"], row["bulk_hi_R"]) == pytest.approx((lo, hi), rel=1e-12)
    assert row["phi_bulk"] == pytest.approx(_slab_phi(state.pos[:, 2], L, lo, hi), rel=1e-12)
    assert row["min_gap_R"] == pytest.approx(_min_gap(state.pos, L), abs=1e-12)
    assert row["min_z_R"] == pytest.approx(state.pos[:, 2].min() - 1.0, abs=1e-15)
    assert row["unsupported"] == 0 and row["n_inhibited"] == 0
    sel = np.flatnonzero((dz < 0) & (d > 2 * min(thresholds)))
    assert sel.size > 0
    np.testing.assert_array_equal(res.jumps["sphere"], sel)
    np.testing.assert_allclose(res.jumps["d_D"], d[sel] / 2, rtol=1e-12)


def test_a_tap_with_eps_zero_is_the_redeposition_alone():
    """No dilation: do_tap settles an unsettled gas exactly as redeposit does (same step, rolling rule, cells)."""
    gas, ok = K.random_gas(40, 8.0, 12.0, np.uint64(2))
    assert ok
    for roll in ("constant", "proportional"):
        cfg = SimConfig(n=40, box=8.0, eps=0.0, noise=0.0, step=0.05, roll=roll, max_sweeps=10 ** 6)
        state = State(0, gas.copy(), np.zeros((40, 2), np.int32))
        res = do_tap(cfg, state)
        p, img, info = redeposit(gas, 8.0, step=0.05, noise=0.0, roll=roll)
        np.testing.assert_array_equal(state.pos, p)
        np.testing.assert_array_equal(state.img, img)
        assert res.row["sweeps"] == info["sweeps"]


@pytest.mark.parametrize("where, ok", [((3.0 + 1.5, 4.0, 1.0), False), ((3.0 + 2 - 3e-9, 4.0, 1.0), False),
                                       ((3.0 + 2 - 1e-9, 4.0, 1.0), True), ((6.0, 6.0, 1.0 - 1e-6), False)])
def test_a_tap_ending_in_an_overlap_or_under_the_floor_is_refused(where, ok):
    """Hard-sphere invariants: no pair closer than 2 R - 2e-9 R, no centre below z = R (a bug if it happens)."""
    pos = np.array([[3.0, 4.0, 1.0], where])
    state = State(0, pos, np.zeros((2, 2), np.int32))
    cfg = SimConfig(n=2, box=8.0, eps=0.05, noise=0.0)
    if ok:
        assert do_tap(cfg, state).row["min_gap_R"] == pytest.approx(-1e-9, abs=1e-15)
    else:
        with pytest.raises(RuntimeError, match="hard-sphere constraint violated"):
            do_tap(cfg, state)


# ----------------------------------------------------------------------------- tap 0, initial packing


def test_the_tap0_row_is_recomputed_from_the_packing():
    thresholds = (0.25, 0.5, 0.625)
    cfg = SimConfig(n=160, box=8.0, seed=3, floor_exclusion=3.0, surface_exclusion=5.0,
                    jump_thresholds_D=thresholds)
    state, _ = initial_packing(cfg)
    L = cfg.box
    row = tap0_row(cfg, state)
    lo, hi = _bulk(state.pos, L, 3.0, 5.0)
    assert lo == 3.0 and hi > lo + 2.0
    head = [c for c in PHI_COLUMNS if c in row]
    assert list(row)[: len(head)] == head and set(row) == set(_keys_in_order(thresholds))
    assert row == pytest.approx({
        "tap": 0, "phi_bulk": _slab_phi(state.pos[:, 2], L, lo, hi), "mean_disp_D": 0.0,
        **{_key(t): 0 for t in thresholds}, "jumps_025_bulk": 0, "sweeps": 0, "capped": False,
        "min_gap_R": _min_gap(state.pos, L), "unsupported": 0, "min_z_R": state.pos[:, 2].min() - 1.0,
        "n_inhibited": 0, "n_undone": 0, "h_surface_R": _surface(state.pos, L), "bulk_lo_R": lo,
        "bulk_hi_R": hi, "median_disp_D": 0.0, "mean_dz_D": 0.0}, rel=1e-12, abs=1e-12)
    # a sphere in mid-air is counted as unsupported
    lone = State(0, np.array([[4.0, 4.0, 5.0]]), np.zeros((1, 2), np.int32))
    r = tap0_row(SimConfig(n=1, box=8.0), lone)
    assert r["unsupported"] == 1 and r["min_z_R"] == 4.0 and r["min_gap_R"] == math.inf


def test_the_initial_packing_is_the_redeposited_random_gas():
    cfg = SimConfig(n=40, box=8.0, seed=5, gas_phi=0.2, step=0.05, noise=0.3, roll="proportional")
    state, info = initial_packing(cfg)
    height = 40 * (4.0 / 3.0) * math.pi / (8.0 * 8.0 * 0.2)     # N (4/3) pi / (L^2 gas_phi)
    gas, ok = K.random_gas(40, 8.0, height, np.uint64(5))
    assert ok
    p, img, ref = redeposit(gas, 8.0, step=0.05, noise=0.3, seed=5, roll="proportional")
    np.testing.assert_array_equal(state.pos, p)
    np.testing.assert_array_equal(state.img, img)
    assert state.img.dtype == np.int32 and state.img.shape == (40, 2)
    assert state.tap == 0 and state.layer_mean_d.size == 0
    assert info == ref and info["capped"] is False and info["sweeps"] > 100
    assert K.unsupported(state.pos, 8.0, cell_columns(cfg)) == 0


def test_a_gas_settling_stopped_by_its_cap_is_reported(monkeypatch):
    real = K.settle

    def cap_at_5(*args):             # the kernel as called, with its sweep cap (argument 9) lowered to 5
        return real(*args[:8], 5, *args[9:])

    monkeypatch.setattr(K, "settle", cap_at_5)
    state, info = initial_packing(SimConfig(n=40, box=8.0, seed=5))
    assert info == {"sweeps": 5, "capped": True}
    assert state.tap == 0 and state.pos.shape == (40, 3)
    assert K.unsupported(state.pos, 8.0, 3) > 0        # still falling


# ----------------------------------------------------------------------------- redeposit


def test_redeposit_wraps_the_input_into_the_box_and_leaves_it_alone():
    pos = np.array([[-1.0, 8.5, 3.0], [-1e-17, 4.0, 1.0], [4.0, 16.25, 2.0]])
    keep = pos.copy()
    p, img, info = redeposit(pos, 8.0)
    np.testing.assert_array_equal(pos, keep)                  # the caller's array is not touched
    np.testing.assert_array_equal(p[:, :2], [[7.0, 0.5], [0.0, 4.0], [4.0, 0.25]])   # wrapped into [0, 8)
    np.testing.assert_allclose(p[:, 2], 1.0, rtol=0, atol=1e-12)                       # fallen to the floor
    assert p.dtype == np.float64
    assert img.dtype == np.int32 and img.shape == (3, 2) and not img.any()
    assert info == {"sweeps": info["sweeps"], "capped": False} and info["sweeps"] > 1
    # integer centres are read as R
    q, _, _ = redeposit([[3, 4, 9]], 8.0)
    assert q.dtype == np.float64
    np.testing.assert_allclose(q, [[3.0, 4.0, 1.0]], rtol=0, atol=1e-12)


@pytest.mark.parametrize("pos, match", [
    (np.zeros(3) + 2.0, "an \\(N, 3\\) array"), (np.full((2, 2), 2.0), "an \\(N, 3\\) array"),
    (np.full((2, 4), 2.0), "an \\(N, 3\\) array"), (np.array([[1.0, 2.0, np.nan]]), "finite"),
    (np.array([[1.0, np.inf, 2.0]]), "finite"), (np.array([[1.0, 2.0, 1.0 - 1e-9]]), "below z = 1"),
])
def test_redeposit_refuses_bad_centres(pos, match):
    with pytest.raises(ParameterError, match=match):
        redeposit(pos, 8.0)


def test_redeposit_accepts_centres_on_the_floor_and_touching():
    p, _, _ = redeposit(np.array([[2.0, 2.0, 1.0], [4.0, 2.0, 1.0], [3.0, 5.0, 1.5]]), 8.0)
    np.testing.assert_allclose(p, [[2.0, 2.0, 1.0], [4.0, 2.0, 1.0], [3.0, 5.0, 1.0]], rtol=0, atol=1e-12)


@pytest.mark.parametrize("kw, match", [
    (dict(box=7.0), "box = 7.0 R is too small"), (dict(noise=2.5), "noise"), (dict(skin=-1.0), "skin"),
    (dict(roll="sideways"), "roll"), (dict(step=0.5), "step"), (dict(box=8.0, step=0.1, noise=2.0), "cell list"),
])
def test_redeposit_checks_its_parameters_like_a_run(kw, match):
    kw = dict(kw)                       # the parameter set is shared between runs: leave it as it is
    with pytest.raises(ParameterError, match=match):
        redeposit(np.array([[2.0, 2.0, 3.0]]), kw.pop("box", 8.0), **kw)


def test_redeposit_refuses_more_spheres_than_the_box_can_hold():
    with pytest.raises(ParameterError, match="too small for n = 6000"):
        redeposit(np.full((6000, 3), 2.0), 8.0)


def test_redeposit_defaults_and_sweep_cap():
    gas, ok = K.random_gas(30, 8.0, 10.0, np.uint64(4))
    assert ok
    noisy, _, _ = redeposit(gas, 8.0, noise=0.3)
    np.testing.assert_array_equal(noisy, redeposit(gas, 8.0, noise=0.3, seed=0)[0])     # seed 0
    assert not np.array_equal(noisy, redeposit(gas, 8.0, noise=0.3, seed=1)[0])
    np.testing.assert_array_equal(redeposit(gas, 8.0)[0], redeposit(gas, 8.0, noise=0.0, step=0.02)[0])
    _, _, info = redeposit(gas, 8.0, max_sweeps=3)
    assert info == {"sweeps": 3, "capped": True}
