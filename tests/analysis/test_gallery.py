"""The jump gallery on model stacks with one known jump into a hole."""

from __future__ import annotations

import numpy as np
import pytest
from analysis_helpers import D, table

import tapjump.acquisition as aq
from tapjump.analysis import gallery as gal
from tapjump.analysis.jumpstats import threshold_jumps
from tapjump.tracking.refine import model_image
from tapjump.tracking.geometry import Geometry

VOX = (24.0, 24.0, 24.0)
SHAPE = (40, 80, 80)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """Four beads (x, y, z µm); bead 3 jumps 0.54 D sideways and down at tap 2, into free space."""
    base = np.array([[400.0, 400.0, 320.0], [1100.0, 400.0, 320.0], [400.0, 1100.0, 320.0], [760.0, 760.0, 500.0]])
    traj = [base, base + 0.5, base + 1.0]
    traj[2] = traj[2].copy()
    traj[2][3] += [300.0, 80.0, -80.0]
    xyz = np.stack(traj)

    def images():
        for c in traj:
            P = model_image(SHAPE, c[:, ::-1], np.full(len(c), D / 2), Geometry(VOX, psf_sigma_um=(24.0, 12.0)))
            f = np.clip(1 - P, 0, 1)
            yield (100.0 + 200.0 * f).astype(np.float32)

    path = aq.write_sequence(tmp_path_factory.mktemp("gal") / "seq", images(), taps=range(3), voxel_um=VOX,
                             diameter_um=D)
    return aq.open_sequence(path), table(xyz)


def test_the_slices_show_the_bead_in_the_hole_it_fell_into(scene):
    seq, pos = scene
    cat, _ = threshold_jumps(pos, diameter_um=D)
    assert len(cat) == 1
    j = cat.iloc[0]
    new = (j.x_um, j.y_um)

    def at(img, z, xy):
        crop, ext, zs = gal.crop_slice(seq, img, z, new, 1.6 * D)
        i = int((xy[0] - ext[0]) / VOX[2])
        k = int((xy[1] - ext[3]) / VOX[1])
        return crop[k, i], zs

    before, after = seq.tap(1), seq.tap(2)
    dark_after, zs = at(after, j.z_um, new)
    bright_before, _ = at(before, j.z_um, new)
    assert abs(zs - j.z_um) <= VOX[0] / 2
    assert dark_after < 130 and bright_before > 250        # fluid 300, bead 100: the hole was empty before
    old_after, _ = at(after, j.z_before_um, (j.x_before_um, j.y_before_um))
    assert old_after > 250                                 # and the old place is empty after


def test_gallery_writes_one_png_per_jump_and_a_contact_sheet(scene, tmp_path):
    seq, pos = scene
    cat, _ = threshold_jumps(pos, diameter_um=D)
    res = gal.gallery(cat, pos, tmp_path / "g", seq=seq, diameter_um=D, taps_around=2)
    assert list(res["png"]) == ["jump_t000002_p3.png"] and res.attrs["contact_sheet"] == "contact_sheet.png"
    big = (tmp_path / "g" / "jump_t000002_p3.png").stat().st_size
    assert big > 20_000 and (tmp_path / "g" / "contact_sheet.png").stat().st_size > 5_000
    only = gal.gallery(cat, pos, tmp_path / "t", seq=None, diameter_um=D)
    assert only.attrs["contact_sheet"] is None
    assert (tmp_path / "t" / only["png"].iloc[0]).stat().st_size < big      # the trajectory alone


def test_single_section_sequences_get_one_row_of_slices(tmp_path):
    imgs = [np.full((60, 60), 300, np.float32) for _ in range(3)]
    for k, img in enumerate(imgs):                       # the bead's disc, moved at tap 2
        yy, xx = np.mgrid[0:60, 0:60] * 24.0
        cx = 500.0 + (200.0 if k == 2 else 0.0)
        img[(xx - cx) ** 2 + (yy - 500.0) ** 2 < 250.0 ** 2] = 100
    seq = aq.open_sequence(aq.write_sequence(tmp_path / "sec", iter(imgs), taps=range(3),
                                             voxel_um=(float("nan"), 24.0, 24.0), origin_um=(300.0, 0.0, 0.0),
                                             diameter_um=D))
    assert seq.is_section
    xyz = np.array([[[500.0, 500.0, 300.0], [1100.0, 1100.0, 400.0]]] * 3)
    xyz[2, 0] += [200.0, 0.0, -100.0]
    pos = table(xyz)
    cat, _ = threshold_jumps(pos, diameter_um=D)
    crop, ext, zs = gal.crop_slice(seq, seq.tap(2), 123.0, (700.0, 500.0), 1.6 * D)
    assert zs == 300.0 and crop[int((500 - ext[3]) / 24), int((700 - ext[0]) / 24)] == 100
    res = gal.gallery(cat, pos, tmp_path / "g", seq=seq, diameter_um=D)
    png = tmp_path / "g" / res["png"].iloc[0]
    import matplotlib.image as mpimg
    h, w = mpimg.imread(png).shape[:2]
    assert w > 2.5 * h                                    # one row of slices beside the trajectory
