"""The tap model: analytic settling, invariants, periodic wrap, determinism, parameter errors."""

import math

import numpy as np
import pytest

from tapjump.errors import ParameterError
from tapjump.simulation.simulator import _kernels as K
from tapjump.simulation.simulator.tap import (SimConfig, State, cell_columns, do_tap, inhibition_thresholds,
                            initial_packing, redeposit)

POCKET_Z = 1.0 + 2.0 * math.sqrt(2.0 / 3.0)  # centre of a sphere on three touching floor spheres


def _triangle(cx, cy):
    """Three touching floor spheres centred on (cx, cy) (equilateral, side 2)."""
    r = 2.0 / math.sqrt(3.0)
    return np.array([[cx + r * math.cos(a), cy + r * math.sin(a), 1.0]
                     for a in (0.3, 0.3 + 2 * math.pi / 3, 0.3 + 4 * math.pi / 3)])


def test_single_sphere_falls_to_the_floor():
    p, img, info = redeposit(np.array([[3.0, 4.0, 9.3]]), 8.0)
    np.testing.assert_allclose(p, [[3.0, 4.0, 1.0]])
    assert not info["capped"]


def test_sphere_rolls_off_a_floor_sphere_and_lands_beside_it():
    p, _, _ = redeposit(np.array([[4.0, 4.0, 1.0], [4.3, 4.0, 6.0]]), 12.0)
    np.testing.assert_allclose(p[0], [4.0, 4.0, 1.0])
    assert p[1, 2] == pytest.approx(1.0)
    assert math.dist(p[0], p[1]) == pytest.approx(2.0, abs=1e-9)
    assert p[1, 1] == pytest.approx(4.0)  # rolls in the plane of the contact


@pytest.mark.parametrize("skin", [0.0, 0.6])
@pytest.mark.parametrize("centre", [(4.0, 4.0), (0.0, 0.0), (7.9, 0.2)])
def test_sphere_settles_in_the_tetrahedral_pocket_also_across_the_box_edges(centre, skin):
    L = 8.0
    tri = _triangle(*centre)
    top = np.array([[centre[0] + 0.2, centre[1] - 0.1, 7.0]])
    p, img, _ = redeposit(np.vstack([tri, top]), L, skin=skin)
    assert p[3, 2] == pytest.approx(POCKET_Z, abs=1e-9)
    dx = (p[3, 0] - centre[0] + L / 2) % L - L / 2
    dy = (p[3, 1] - centre[1] + L / 2) % L - L / 2
    assert math.hypot(dx, dy) < 1e-6
    assert np.all((p[:, :2] >= 0) & (p[:, :2] < L))
    assert K.unsupported(p, L, 3) == 0


def _small(**kw):
    cfg = SimConfig(n=kw.pop("n", 160), box=kw.pop("box", 8.0), seed=kw.pop("seed", 3), **kw)
    state, info = initial_packing(cfg)
    return cfg, state, info


def _check_packing(cfg, state):
    gap, zgap = K.min_gap(state.pos, cfg.box, cell_columns(cfg))
    assert gap >= -2e-9, gap  # no pair closer than 2R (1 - 1e-9)
    assert zgap >= 0.0
    assert np.all((state.pos[:, :2] >= 0) & (state.pos[:, :2] < cfg.box))
    # the same in plain numpy, every pair at its nearest periodic image (not the kernel's cell lists)
    d = state.pos[:, None, :] - state.pos[None, :, :]
    d[..., :2] -= cfg.box * np.round(d[..., :2] / cfg.box)
    r = np.linalg.norm(d, axis=2)[np.triu_indices(len(state.pos), 1)]
    assert r.min() >= 2.0 * (1 - 1e-9) and state.pos[:, 2].min() >= 1.0 - 1e-9


def test_initial_packing_is_settled_and_loose():
    cfg, state, info = _small()
    assert not info["capped"]
    _check_packing(cfg, state)
    assert K.unsupported(state.pos, cfg.box, cell_columns(cfg)) == 0
    # all spheres supported: mean height well below the gas
    assert state.pos[:, 2].max() < 40.0


@pytest.mark.parametrize("skin", [0.0, 0.6])
def test_taps_keep_hard_sphere_constraints_and_supports(skin):
    cfg, state, _ = _small(eps=0.05, skin=skin)
    for _ in range(5):
        pre = state.unwrapped(cfg.box)
        r = do_tap(cfg, state)
        _check_packing(cfg, state)
        assert not r.row["capped"]
        assert r.row["min_gap_R"] >= -2e-9
        assert r.row["unsupported"] == 0
        assert K.unsupported(state.pos, cfg.box, cell_columns(cfg)) == 0
        # the mean per-tap displacement, in D (= 2 R), as numpy measures it from the two packings ...
        mean_D = np.linalg.norm(state.unwrapped(cfg.box) - pre, axis=1).mean() / 2.0
        assert r.row["mean_disp_D"] == pytest.approx(mean_D, rel=1e-12)
        # ... is cage motion: 0.004-0.007 D in these early taps of a loose packing (0.002-0.004 D in the paper)
        assert 0.002 < r.row["mean_disp_D"] < 0.02


def test_eps_zero_leaves_a_settled_packing_unchanged():
    cfg, state, _ = _small(eps=0.0)
    before = state.pos.copy()
    r = do_tap(cfg, state)
    np.testing.assert_array_equal(state.pos, before)
    assert r.row["mean_disp_D"] == 0.0 and r.row["sweeps"] == 1


def test_large_eps_still_settles():
    cfg, state, _ = _small(eps=0.5)
    r = do_tap(cfg, state)
    assert not r.row["capped"]
    _check_packing(cfg, state)
    assert K.unsupported(state.pos, cfg.box, cell_columns(cfg)) == 0


def test_shift_by_a_box_period_gives_the_same_tap():
    cfg, s1, _ = _small()
    s2 = State(s1.tap, s1.pos.copy(), s1.img.copy() + np.int32(1), s1.layer_mean_d.copy())
    r1 = do_tap(cfg, s1)
    r2 = do_tap(cfg, s2)
    np.testing.assert_array_equal(s1.pos, s2.pos)
    np.testing.assert_array_equal(s1.img + 1, s2.img)
    assert r1.row == pytest.approx(r2.row, rel=1e-12, abs=1e-15)  # displacements from x + L


def test_bit_identical_with_one_and_two_threads(with_two_threads):
    out = with_two_threads("""
import numba, numpy as np
from tapjump.simulation.simulator.tap import SimConfig, do_tap, initial_packing
res = []
for threads in (1, 2):
    numba.set_num_threads(threads)
    cfg = SimConfig(n=160, box=8.0, seed=11, noise=0.5)
    state, _ = initial_packing(cfg)
    for _ in range(3):
        do_tap(cfg, state)
    res.append(state.pos.copy())
print(numba.get_num_threads(), np.array_equal(res[0], res[1]), bool(np.abs(res[0] - res[0][0]).max() > 0))
""")
    assert out.split() == ["2", "True", "True"]    # two threads ran, the same bits, a real packing


def _kernel_taps(pos, L, nc, skin, taps, noise, inhibit):
    """Settle ``pos`` (tap 0) and tap it ``taps`` times with the kernels alone; all the returns."""
    pos = pos.copy()
    n = len(pos)
    img = np.zeros((n, 2), np.int32)
    out = []
    for tap in range(taps + 1):
        pre = pos.copy()
        pre[:, :2] += L * img
        if tap:
            pos[:, 2] = 1.0 + (pos[:, 2] - 1.0) * 1.05
        dstar = np.full(n, 0.3 if inhibit and tap else np.inf)
        out.append(K.settle(pos, img, L, nc, 0.02, noise, np.uint64(5), tap, 10 ** 6, np.ones(n, np.uint8),
                            np.zeros(n, np.uint8), pre, dstar, False, skin))
    return pos, img, out


@pytest.mark.parametrize("noise,inhibit", [(0.01, False), (0.0, False), (0.3, True)])
def test_neighbour_lists_give_the_cell_scan_result_bit_for_bit(noise, inhibit):
    # box 12 R: large enough for the neighbour lists (2 (rv + 4 s (1 + noise)) + L / nc <= L), which
    # settle uses by default (skin 0); skin < 0 is the plain 27-cell scan they must reproduce exactly
    L = 12.0
    nc = cell_columns(SimConfig(box=L, noise=noise))
    smax = 0.02 * (1 + noise)
    assert 2 * (2 + 2.5 * smax + K.LIST_SKIN + 4 * smax) + L / nc <= L
    gas, ok = K.random_gas(600, L, 60.0, np.uint64(9))
    assert ok
    a = _kernel_taps(gas, L, nc, 0.0, 6, noise, inhibit)
    b = _kernel_taps(gas, L, nc, -1.0, 6, noise, inhibit)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert a[2] == b[2]
    assert not any(r[1] for r in a[2])  # none capped
    if inhibit:
        assert sum(r[2] for r in a[2]) > 0  # the inhibition path was exercised


def test_noise_changes_the_outcome_and_seed_reproduces_it():
    a = _small(noise=0.5, seed=1)[1].pos
    b = _small(noise=0.5, seed=1)[1].pos
    c = _small(noise=0.5, seed=2)[1].pos
    d = _small(noise=0.0, seed=1)[1].pos  # same cell grid (box 8: 3 columns either way)
    e = _small(noise=0.6, seed=1)[1].pos
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert not np.array_equal(a, d) and not np.array_equal(a, e)


def test_inhibition_thresholds_follow_the_prl_probability():
    n = 40000
    cfg = SimConfig(n=n, box=64.0, inhibit_jumps=True)
    z = np.full(n, 1.0)
    z[n // 2:] = 3.5  # second layer
    state = State(0, np.column_stack([np.zeros(n), np.zeros(n), z]), np.zeros((n, 2), np.int32),
                  np.array([0.0, 0.01]))
    d = inhibition_thresholds(cfg, state)
    delta0 = 1.0 / math.log(1e6)
    lo = d[: n // 2]
    assert lo.min() >= 0.0
    for x in (0.02, 0.05, 0.1):
        assert np.mean(lo > x) == pytest.approx(math.exp(-x / delta0), abs=0.01)
    hi = d[n // 2:]
    delta1 = (1.0 - 0.02) / math.log(1e6)
    assert hi.min() >= 0.02
    assert np.mean(hi > 0.02 + 0.1) == pytest.approx(math.exp(-0.1 / delta1), abs=0.01)
    # probability 1e-6 at d = R: essentially nobody beyond R
    assert np.mean(d > 1.0) < 1e-4


def test_inhibited_taps_never_accept_a_displacement_beyond_threshold():
    cfg, state, _ = _small(eps=0.1, inhibit_jumps=True, seed=5)
    total_inh = 0
    for _ in range(4):
        dstar = inhibition_thresholds(cfg, state)
        pre = state.unwrapped(cfg.box)
        r = do_tap(cfg, state)
        disp = state.unwrapped(cfg.box) - pre
        d = np.linalg.norm(disp, axis=1)
        down = disp[:, 2] < 0
        assert np.all(d[down] <= dstar[down] + 1e-12)
        total_inh += r.row["n_inhibited"]
        _check_packing(cfg, state)
    assert total_inh > 0


@pytest.mark.parametrize("kw, match", [
    ({"n": 0}, "n = 0"), ({"n": -5}, "n = -5"), ({"eps": -0.1}, "eps = -0.1"),
    ({"box": 4.0}, "too small"), ({"box": 8.0, "n": 200000}, "too small for n"),
    ({"box": 7.3}, "arches span the periodic box"),
    ({"step": 0.0}, "step"), ({"eps": float("nan")}, "eps"),
])
def test_bad_parameters_fail_before_work(kw, match):
    with pytest.raises(ParameterError, match=match):
        SimConfig(**kw).validate()
    with pytest.raises(ParameterError, match=match):
        initial_packing(SimConfig(**kw))


def test_verlet_lists_find_the_same_neighbours_as_the_cells():
    cfg, state, _ = _small(n=400, box=12.0)
    L = cfg.box
    rcut = 2.0 + 2.5 * cfg.step + 1e-9
    nbr, cnt, ok = K.build_verlet(state.pos, L, rcut + 0.6, 64)
    assert ok
    d = state.pos[:, None, :] - state.pos[None, :, :]
    d[..., :2] -= L * np.round(d[..., :2] / L)
    r = np.sqrt((d ** 2).sum(-1))
    np.fill_diagonal(r, np.inf)
    for i in range(len(r)):
        assert set(nbr[i, : cnt[i]].tolist()) == set(np.flatnonzero(r[i] < rcut + 0.6).tolist())


def test_old_run_configs_without_skin_resume_on_cell_lists():
    d = SimConfig().to_dict()
    d.pop("skin")
    assert SimConfig.from_dict(d).skin == 0.0


def test_a_tap_stopped_at_the_sweep_cap_warns_and_is_counted():
    from tapjump.simulation.simulator.tap import SimulationWarning, do_tap, initial_packing

    cfg = SimConfig(n=64, box=8.0, eps=0.05, seed=1, max_sweeps=3)
    state, _ = initial_packing(cfg)
    with pytest.warns(SimulationWarning, match="sweep cap"):
        res = do_tap(cfg, state)
    assert res.row["capped"] and res.row["sweeps"] == 3


@pytest.mark.parametrize("eps", [0.05, 0.2])
def test_the_dilation_stretches_heights_above_the_floor_contact_by_one_plus_eps(eps):
    """A vertical column of touching spheres, one sweep: each sphere was lifted to 1 + 2k (1 + eps) and has
    then fallen freely by one step (the gaps, 2 eps R, exceed the step); the floor sphere stays at z = 1."""
    from tapjump.simulation.simulator.tap import SimulationWarning

    n, step = 5, 0.02
    cfg = SimConfig(n=n, box=8.0, eps=eps, seed=0, noise=0.0, step=step, max_sweeps=1)
    k = np.arange(n)
    pos = np.column_stack([np.full(n, 4.0), np.full(n, 4.0), 1.0 + 2.0 * k])
    state = State(0, pos.copy(), np.zeros((n, 2), np.int32))
    with pytest.warns(SimulationWarning, match="sweep cap"):   # stopped after one sweep on purpose
        do_tap(cfg, state)
    want = np.where(k == 0, 1.0, 1.0 + 2.0 * k * (1.0 + eps) - step)
    np.testing.assert_allclose(state.pos[:, 2], want, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(state.pos[:, :2], pos[:, :2])   # straight down


def test_a_column_tapped_to_the_end_comes_back_to_rest():
    n = 5
    cfg = SimConfig(n=n, box=8.0, eps=0.2, seed=0, noise=0.0)
    k = np.arange(n)
    pos = np.column_stack([np.full(n, 4.0), np.full(n, 4.0), 1.0 + 2.0 * k])
    state = State(0, pos.copy(), np.zeros((n, 2), np.int32))
    res = do_tap(cfg, state)
    np.testing.assert_allclose(state.pos, pos, atol=1e-9)
    # the top sphere falls 2 (n - 1) eps = 1.6 R in steps of 0.02 R, then one sweep finds nobody moving
    assert 80 <= res.row["sweeps"] <= 82 and not res.row["capped"]
