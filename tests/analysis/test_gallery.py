"""The jump gallery on model stacks with one known jump into a hole."""

from __future__ import annotations

import numpy as np
import pytest
from analysis_helpers import D, table

import tapjump.acquisition as aq
from figure_helpers import axes_boxes, hue_mask, near, on_circle, read_rgb, to_px
from tapjump.analysis import gallery as gal
from tapjump.analysis.jumpstats import threshold_jumps
from tapjump.tracking.geometry import Geometry
from tapjump.tracking.refine import model_image

VOX = (24.0, 24.0, 24.0)
SHAPE = (40, 80, 80)



def _check_trajectory(rgb, box, pos, j, taps):
    """The trajectory panel: x, y, z - the position before the jump, in D, per tap; the jump tap dotted in red."""
    import matplotlib

    tr = pos[pos["particle"] == j.particle].set_index("tap").loc[list(taps)]
    rel = {a: (tr[f"{a}_um"] - j[f"{a}_before_um"]) / D for a in "xyz"}
    lo = min(v.min() for v in rel.values())
    hi = max(v.max() for v in rel.values())
    mx, my = matplotlib.rcParams["axes.xmargin"], matplotlib.rcParams["axes.ymargin"]   # autoscaled limits
    xlim = (min(taps) - mx * (max(taps) - min(taps)), max(taps) + mx * (max(taps) - min(taps)))
    ylim = (lo - my * (hi - lo), hi + my * (hi - lo))
    masks = {a: hue_mask(rgb, c) for a, c in zip("xyz", ("tab:blue", "tab:orange", "tab:green"))}
    anyc = masks["x"] | masks["y"] | masks["z"]
    for a in "xyz":
        for t in taps:            # a marker on every tap of each coordinate (before the jump they overlap at 0)
            assert near(masks[a] if t == j.tap else anyc, *to_px(box, xlim, ylim, t, rel[a][t]), tol=3), (a, t)
    top, bottom = box[:2]
    c = int(np.rint(to_px(box, xlim, ylim, j.tap - 0.5, 0.0)[1]))
    assert hue_mask(rgb, "tab:red")[top + 2:bottom - 1, c - 1:c + 2].any(axis=1).mean() > 0.25   # the tap, dotted


def _check_slice(rgb, box, seq, img, z, centre, jumper, neighbours, *, dark_at=None, dashed_ok=True):
    """A slice panel: the crop's extent as limits, the jumper's red circles, the neighbours' cyan ones, the arrow."""
    import math

    _, ext, zs = gal.crop_slice(seq, img, z, centre, 1.6 * D)
    xlim, ylim = (ext[0], ext[1]), (ext[2], ext[3])
    red, cyan, yellow = hue_mask(rgb, "tab:red"), hue_mask(rgb, "tab:cyan"), hue_mask(rgb, "yellow")
    R = D / 2
    drawn = 0
    for x, y, zc in jumper:                               # before and after: where the slice cuts them
        if abs(zs - zc) < R:
            assert on_circle(red, box, xlim, ylim, x, y, math.sqrt(R * R - (zs - zc) ** 2)) > 0.7, (x, y, zc)
            drawn += 1
    for b in neighbours.itertuples():
        if abs(zs - b.z_um) < R:
            assert on_circle(cyan, box, xlim, ylim, b.x_um, b.y_um, math.sqrt(R * R - (zs - b.z_um) ** 2)) > 0.7, b
            drawn += 1
    (xb, yb, _), (xa, ya, _) = jumper
    assert near(yellow, *to_px(box, xlim, ylim, xb + 0.4 * (xa - xb), yb + 0.4 * (ya - yb)))   # the arrow
    if dark_at is not None:                               # the bead where it is in this image: dark grey pixels
        x, y, zc = dark_at
        r = 0.5 * math.sqrt(R * R - (zs - zc) ** 2)
        grey = np.ptp(rgb, axis=2) < 0.03
        vals = []
        for t in np.linspace(0, 2 * np.pi, 12, endpoint=False):
            i, k = (int(np.rint(v)) for v in to_px(box, xlim, ylim, x + r * np.cos(t), y + r * np.sin(t)))
            if grey[i, k]:
                vals.append(rgb[i, k].mean())
        assert len(vals) >= 6 and max(vals) < 0.3
    return drawn


def _neighbours(pos, tap, particle, xyz):
    p = pos[(pos["tap"] == tap) & (pos["particle"] != particle)]
    d = np.linalg.norm(p[["x_um", "y_um", "z_um"]].to_numpy() - xyz, axis=1)
    return p[d < 1.6 * D]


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
    j = cat.iloc[0]
    t = int(j.tap)
    before = np.array([j.x_before_um, j.y_before_um, j.z_before_um])
    after = np.array([j.x_um, j.y_um, j.z_um])
    centre = 0.5 * (before[:2] + after[:2])
    # the jump's figure: 10.5 x 6.2 in at 100 dpi; slices two by two (rows: height before, after; columns:
    # image before, after the tap) and the trajectory at the right, over both rows
    rgb = read_rgb(tmp_path / "g" / "jump_t000002_p3.png")
    assert rgb.shape[:2] == (620, 1050) and rgb.std() > 0.1
    boxes = axes_boxes(rgb)
    assert len(boxes) == 5
    traj = max(boxes, key=lambda b: b[1] - b[0])
    slices = sorted((b for b in boxes if b != traj), key=lambda b: (b[0], b[2]))
    assert traj[2] > max(b[3] for b in slices) and traj[0] == slices[0][0] and traj[1] == slices[-1][1]
    _check_trajectory(rgb, traj, pos, j, taps=(0, 1, 2))
    drawn = 0
    for k, box in enumerate(slices):
        z = before[2] if k < 2 else after[2]
        tap, here = (t - 1, before) if k % 2 == 0 else (t, after)
        drawn += _check_slice(rgb, box, seq, seq.tap(tap), z, centre, (before, after),
                              _neighbours(pos, tap, j.particle, here), dark_at=here)
    assert drawn >= 4 * 2 + 4 * 3 - 2          # both circles of the jumper and its three neighbours, near all
    # the contact sheet: one thumbnail, 2.1 x 2.3 in at 100 dpi, the slice at the new height after the tap
    rgb = read_rgb(tmp_path / "g" / "contact_sheet.png")
    assert rgb.shape[:2] == (230, 210)
    (box,) = axes_boxes(rgb)
    _check_slice(rgb, box, seq, seq.tap(t), after[2], centre, (before, after), _neighbours(pos, t, j.particle, after),
                 dark_at=after)
    # without images: the trajectory alone, 5.5 x 4.2 in, and no contact sheet
    only = gal.gallery(cat, pos, tmp_path / "t", seq=None, diameter_um=D)
    assert only.attrs["contact_sheet"] is None and sorted(p.name for p in (tmp_path / "t").iterdir()) == [
        "jump_t000002_p3.png"]
    rgb = read_rgb(tmp_path / "t" / "jump_t000002_p3.png")
    assert rgb.shape[:2] == (420, 550)
    (box,) = axes_boxes(rgb)
    _check_trajectory(rgb, box, pos, j, taps=(0, 1, 2))
    # no jump, no picture
    none = gal.gallery(cat.iloc[:0], pos, tmp_path / "n", seq=seq, diameter_um=D)
    assert len(none) == 0 and none.attrs["contact_sheet"] is None and not list((tmp_path / "n").iterdir())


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
    rgb = read_rgb(png)
    assert rgb.shape[:2] == (360, 1050)                   # 10.5 x 3.6 in at 100 dpi: one row
    boxes = axes_boxes(rgb)
    assert len(boxes) == 3 and len({b[0] for b in boxes}) == 1   # the section before and after, the trajectory
