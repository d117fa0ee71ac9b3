"""Kernels of the tap simulator against analytic answers."""

import math

import numpy as np
import pytest

from tapjump.simulation.simulator import _kernels as K
from tapjump.simulation.simulator.packing import phi_slab, slab_volume


def _desc(normals):
    nrm = np.zeros((16, 3))
    nrm[: len(normals)] = normals
    v = np.zeros(3)
    act = np.zeros(3, np.int64)
    vn = K.descent_direction(nrm, len(normals), v, act)
    return v, vn, act


def _unit(x):
    x = np.asarray(x, float)
    return x / np.linalg.norm(x)


def test_uniform_is_deterministic_and_uniform():
    u = np.array([K.uniform(np.uint64(7), 2, 3, i, 0) for i in range(20000)])
    assert np.all((u > 0) & (u < 1))
    assert abs(u.mean() - 0.5) < 0.01
    assert abs(u.var() - 1 / 12) < 0.005
    assert K.uniform(np.uint64(7), 2, 3, 5, 0) == u[5]
    assert K.uniform(np.uint64(8), 2, 3, 5, 0) != u[5]
    assert K.uniform(np.uint64(7), 2, 4, 5, 0) != u[5]


def test_free_fall_without_contacts_below():
    v, vn, act = _desc([_unit([1, 0, -0.3])])  # a contact above: no constraint on falling
    np.testing.assert_allclose(v, [0, 0, -1])
    assert act[0] == 0 and vn == 1.0


def test_rolling_on_one_sphere_is_tangential_gravity():
    n = _unit([0.6, 0.0, 0.8])
    v, vn, act = _desc([n])
    g = np.array([0, 0, -1.0])
    np.testing.assert_allclose(v, g - g.dot(n) * n, atol=1e-15)
    assert abs(v.dot(n)) < 1e-15
    assert act[0] == 1 and act[1] == 0
    assert vn == pytest.approx(0.6)


def test_groove_rolling_follows_the_axis():
    a = _unit([0.5, 0.5, 0.7])
    b = _unit([-0.5, 0.5, 0.7])
    v, vn, act = _desc([a, b])
    assert act[0] == 2
    assert abs(v.dot(a)) < 1e-14 and abs(v.dot(b)) < 1e-14
    t = _unit(np.cross(a, b))
    np.testing.assert_allclose(v, -t[2] * t, atol=1e-14)


def test_three_contacts_around_the_vertical_support():
    ns = [_unit([math.cos(k * 2 * math.pi / 3), math.sin(k * 2 * math.pi / 3), 1.2]) for k in range(3)]
    v, vn, act = _desc(ns)
    assert vn == 0.0 and np.all(v == 0)


def test_three_contacts_off_to_one_side_roll():
    ns = [_unit([1, 0.1, 0.5]), _unit([1, -0.1, 0.5]), _unit([0.9, 0.0, 0.7])]
    v, vn, act = _desc(ns)
    assert vn > 0.1
    for n in ns:
        assert n.dot(v) >= -1e-12
    assert v[0] > 0  # partners lie on the -x side: it rolls off towards +x


def test_slab_volume_exact():
    assert slab_volume(np.array([5.0]), 0.0, 10.0)[0] == pytest.approx(4 * math.pi / 3)
    assert slab_volume(np.array([5.0]), 5.0, 10.0)[0] == pytest.approx(2 * math.pi / 3)
    assert slab_volume(np.array([5.0]), 7.0, 10.0)[0] == 0.0
    # cap of height h: pi h^2 (3 - h) / 3
    h = 0.4
    assert slab_volume(np.array([5.0]), 6.0 - h, 10.0)[0] == pytest.approx(math.pi * h * h * (3 - h) / 3)


def test_phi_slab_of_simple_cubic_lattice():
    L = 8.0
    g = np.arange(1.0, 8.0, 2.0)
    x, y, z = np.meshgrid(g, g, np.arange(1.0, 41.0, 2.0), indexing="ij")
    z = z.ravel()
    assert phi_slab(z, L, 4.0, 30.0) == pytest.approx(math.pi / 6, rel=1e-12)


def test_min_gap_and_floor():
    pos = np.array([[1.0, 1.0, 1.0], [3.5, 1.0, 1.0], [7.6, 1.0, 1.2]])  # 0 and 2 across the edge
    gap, zgap = K.min_gap(pos, 8.0, 3)
    assert gap == pytest.approx(np.hypot(1.4, 0.2) - 2.0)
    assert zgap == 0.0
