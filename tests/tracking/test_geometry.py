"""tapjump.tracking.geometry: the one object an image's geometry travels in."""

from __future__ import annotations

import numpy as np
import pytest

from tapjump.tracking.geometry import Container, Geometry


def test_bounds_and_binned_grid_follow_the_voxel_centre_convention():
    g = Geometry((24, 12, 12), (100, 0, 6), 300)
    lo, hi = g.bounds((10, 20, 30))
    np.testing.assert_allclose(lo, [88, -6, 0])                 # half a voxel below the first centre
    np.testing.assert_allclose(hi, [88 + 240, -6 + 240, 360])
    b = g.binned((2, 4, 4))
    assert b.voxel_um == (48.0, 48.0, 48.0)
    assert b.origin_um == (112.0, 18.0, 24.0)                   # centred on the first block's voxels
    assert b.radius_um == 300.0 and b.bounds((5, 5, 7))[0].tolist() == lo.tolist()


def test_the_container_gives_the_wall_and_the_interior():
    g = Geometry((24, 12, 12))
    assert g.wall is None and g.inside((4, 4)) is None
    w = g.replace(container=Container((60.0, 60.0), 100.0))
    assert w.wall == ((60.0, 60.0), 100.0)
    mask = w.inside((11, 11))
    assert mask[5, 5] and not mask[0, 0] and mask.sum() == np.count_nonzero(
        np.hypot(*np.meshgrid(12 * np.arange(11) - 60.0, 12 * np.arange(11) - 60.0)) < 50.0)


def test_values_are_plain_floats_and_bad_ones_are_refused():
    g = Geometry(np.array([24, 12, 12]), [0, 0, 0], np.float32(300), psf_sigma_um=[24, 12])
    assert g.voxel_um == (24.0, 12.0, 12.0) and type(g.radius_um) is float and g.psf_sigma_um == (24.0, 12.0)
    assert Geometry((np.nan, 6.0, 6.0)).voxel_um[1:] == (6.0, 6.0)   # a single section: dz unknown
    with pytest.raises(ValueError, match="voxel_um"):
        Geometry((24, 0, 12))
    with pytest.raises(ValueError, match="origin_um"):
        Geometry((24, 12, 12), (0, np.inf, 0))
