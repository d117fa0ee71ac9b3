"""Single-section mode: height from apparent radius, sign from the cue, geometry and drift."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

import tapjump.acquisition as aq
from tapjump.simulation.render import RenderParams, Window, render_image
from tapjump.tracking import TrackConfig, track
from tapjump.tracking.section import resolve_signs
from tapjump.tracking.geometry import Geometry

R = 300.0


def _two_layers(rng, plane):
    pts = []
    for i in range(4):
        for j in range(4):
            pts.append([plane - rng.uniform(40, 260), 330 + i * 640 + rng.normal(0, 10), 330 + j * 640 + rng.normal(0, 10)])
            pts.append([plane + rng.uniform(40, 260), 650 + i * 640 + rng.normal(0, 10), 650 + j * 640 + rng.normal(0, 10)])
    c = np.array(pts)
    keep = []
    for k in range(len(c)):
        if all(np.linalg.norm(c[k] - c[m]) > 605 for m in keep):
            keep.append(k)
    return c[keep]


def _sequence(tmp_path, cue_level, n_taps=6, sink_um=4.0, seed=3):
    rng = np.random.default_rng(seed)
    P = RenderParams.preset("section").replace(container_diameter_um=None, cue_level=cue_level)
    plane = P.section_z_um
    traj = [_two_layers(rng, plane)]
    for _ in range(1, n_taps):
        nxt = traj[-1].copy()
        nxt[:, 0] -= sink_um                      # compaction: the packing sinks a little every tap
        traj.append(nxt + rng.normal(0, 1.0, nxt.shape))
    win = Window(x_um=(0, 2800), y_um=(0, 2800), z_um=(0, 1200))
    _, origin = win.grid(P.voxel_um)
    imgs = [render_image(x, np.full(len(x), R), P, win, tap=t, check=False) for t, x in enumerate(traj)]
    seq = aq.write_sequence(tmp_path / "sec", imgs, taps=range(n_taps), voxel_um=(np.nan, *P.voxel_um[1:]),
                            origin_um=(plane, origin[1], origin[2]), diameter_um=2 * R)
    return seq, traj, plane, P


def _check(pos, traj, plane):
    from scipy.spatial import cKDTree

    ok = tot = 0
    errs = []
    for t, x in enumerate(traj):
        g = pos[pos.tap == t]
        cut = x[np.abs(x[:, 0] - plane) < R]
        d, ii = cKDTree(cut[:, 1:]).query(g[["y_um", "x_um"]].to_numpy())
        assert len(g) == len(cut) and d.max() < 5.0
        ht = cut[ii, 0] - plane
        sel = (np.abs(ht) > 0.1 * R) & (np.abs(ht) < 0.9 * R)
        ok += int((np.sign(g.h_um.to_numpy()[sel]) == np.sign(ht[sel])).sum())
        tot += int(sel.sum())
        errs.append(g.h_um.to_numpy()[sel] - ht[sel])
    return ok / tot, float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))


@pytest.mark.parametrize("cue_level,source", [(0.4, "cue"), (0.0, "drift")])
def test_section_heights_and_signs(tmp_path, cue_level, source):
    seq, traj, plane, P = _sequence(tmp_path, cue_level)
    res = track(seq, tmp_path / "out", config=TrackConfig(psf_sigma_um=(P.psf_sigma_z_um, P.psf_sigma_xy_um)),
                progress=False)
    frac, rmse = _check(res.positions, traj, plane)
    assert frac >= 0.99 if cue_level else frac >= 0.95
    assert rmse <= 0.01 * 2 * R                       # height RMSE <= 0.01 D
    assert (res.positions.sign_from == source).mean() > 0.9
    assert np.allclose(res.positions.z_um, plane + res.positions.h_um)


def test_geometry_propagates_a_decided_sign():
    """Two beads whose discs nearly touch with similar |h| must be on opposite sides of the plane."""
    yx = np.array([[0.0, 0.0], [0.0, 400.0], [5000.0, 0.0]])
    h = np.array([150.0, 160.0, 100.0])
    cue = np.array([0.4, 0.3, 0.0])
    sd = np.array([0.01, 1.0, 1.0])                  # only bead 0 decided by its cue (below)
    sign, src = resolve_signs(h, yx, cue, sd, R)
    assert list(sign[:2]) == [-1, 1] and list(src[:2]) == ["cue", "geometry"]
    assert src[2] == "default"


def test_section_in_a_container_whose_glass_rings_the_field(tmp_path):
    """The glass outside a container slightly smaller than the field rings the whole section: filling every
    hole of the dark mask would make the field one disc (1 bead of 97 found), and glass corners false discs."""
    rng = np.random.default_rng(7)
    P = RenderParams.preset("section").replace(container_diameter_um=2000.0, container_axis_yx_um=(1230.0, 1230.0))
    plane = P.section_z_um
    c = _two_layers(rng, plane)
    c = c[np.hypot(c[:, 1] - 1230.0, c[:, 2] - 1230.0) + R < 995.0]        # inside the wall
    win = Window(x_um=(0, 2460), y_um=(0, 2460), z_um=(0, 1200))
    _, origin = win.grid(P.voxel_um)
    imgs = [render_image(c, np.full(len(c), R), P, win, tap=t, check=False) for t in range(2)]
    seq = aq.write_sequence(tmp_path / "sec", imgs, taps=range(2), voxel_um=(np.nan, *P.voxel_um[1:]),
                            origin_um=(plane, origin[1], origin[2]), diameter_um=2 * R)
    res = track(seq, tmp_path / "out", config=TrackConfig(psf_sigma_um=(P.psf_sigma_z_um, P.psf_sigma_xy_um)),
                progress=False)
    cont = res.run["scene"]["container"]
    assert cont is not None and abs(cont["diameter_um"] - 2000.0) < 10.0
    frac, rmse = _check(res.positions, [c, c], plane)   # every cut bead found, none in the glass
    assert frac >= 0.99 and rmse <= 0.01 * 2 * R


def _bilayer_rows(rng, plane, n_taps=4, err_um=0.2):
    """Linked rows of a hard-sphere bilayer cut by the plane, with the floor at plane - 550 um (R = 300 um).

    A floor layer on a square grid of pitch 620 um (centres at z_floor + R, h = -250 um) and a layer sitting
    in its pockets (in-plane distance 438 um to four floor beads, so at least 410 um higher: h from +160 to
    +290 um).  Each floor bead must be on the other side of the plane from its pocket neighbours; pocket
    beads higher than z_floor + R + 550 (|h| > 250 um) cannot be below the plane.
    """
    floor = plane - 550.0
    pts = []
    for i in range(4):
        for j in range(4):
            pts.append([floor + R, 620.0 * i, 620.0 * j])
    for i in range(3):
        for j in range(3):
            pts.append([floor + R + 410.0 + rng.uniform(0, 130), 620.0 * i + 310.0, 620.0 * j + 310.0])
    pts = np.array(pts)
    rows = []
    for t in range(n_taps):
        for k, (z, y, x) in enumerate(pts):
            h = z - plane
            rows.append({"tap": t, "particle": k, "y_um": y + rng.normal(0, err_um), "x_um": x + rng.normal(0, err_um),
                         "h_um": abs(h) + rng.normal(0, err_um), "true_h": h, "above": True, "sign_from": "default",
                         "sigma_x_um": err_um, "sigma_y_um": err_um, "sigma_z_um": err_um})
    return pd.DataFrame(rows), floor


def _noisy_edge(pos):
    """Floor beads 0 and 1 measured 2 um too close (598 um apart): by an all-or-nothing rule (|dh| below
    sqrt(4R^2 - s^2) - 1 um) they must differ, an odd cycle with the pocket bead they both touch."""
    pos = pos.copy()
    pos.loc[pos.particle == 1, "x_um"] -= 22.0
    b0, b1 = pos[(pos.particle == 0)].iloc[0], pos[(pos.particle == 1)].iloc[0]
    s = np.hypot(b0.y_um - b1.y_um, b0.x_um - b1.x_um)
    assert s < 600 and abs(b0.h_um - b1.h_um) < np.sqrt(4 * R**2 - s**2) - 1.0
    return pos


def test_track_signs_survive_a_noise_flipped_edge_and_the_floor_anchors_them():
    """An odd cycle from one wrong constraint does not hand its whole component to each bead's own drift vote
    (here pure noise: the beads do not move): the weakest constraint is given up, the floor fixes the
    global bit and every sign comes out right."""
    from tapjump.tracking.section import resolve_track_signs

    rng = np.random.default_rng(1)
    plane = 550.0
    pos, floor = _bilayer_rows(rng, plane)
    pos = _noisy_edge(pos)
    out = resolve_track_signs(pos, R, plane, z_floor_um=floor)
    assert (np.sign(out.h_um) == np.sign(out.true_h)).all()
    assert np.allclose(out.z_um, plane + out.h_um)
    anchored = out.true_h > 250 + 3.0                       # the floor says "above" for these directly
    assert anchored.any() and (out.sign_from[anchored] == "floor").all()
    assert set(out.sign_from[~anchored]) == {"geometry"}
    # without the floor nothing absolute is left: the signs are right up to one global bit
    free = resolve_track_signs(pos, R, plane)
    right = np.sign(free.h_um) == np.sign(free.true_h)
    assert right.all() or (~right).all()


def test_track_signs_split_at_a_jump_across_the_plane():
    """A pocket bead that jumps into a hole of the floor layer keeps its id (the linker follows it) but not its
    side of the plane: the trajectory is cut at the jump and each piece gets its own sign."""
    from tapjump.tracking.section import resolve_track_signs

    rng = np.random.default_rng(2)
    plane = 550.0
    pos, floor = _bilayer_rows(rng, plane, n_taps=6)
    pos = pos[pos.particle != 5]                               # a hole in the floor layer at (620, 620)
    k = 16                                                     # the pocket bead at (310, 310)
    late = (pos.particle == k) & (pos.tap >= 3)
    pos.loc[late, ["y_um", "x_um"]] = 620.0
    pos.loc[late, "true_h"] = floor + R - plane                # it now rests on the floor, below the plane
    pos.loc[late, "h_um"] = plane - floor - R
    out = resolve_track_signs(pos, R, plane, z_floor_um=floor)
    assert (np.sign(out.h_um) == np.sign(out.true_h)).all()
    mine = out[out.particle == k].sort_values("tap")
    assert list(mine.above) == [True] * 3 + [False] * 3


def test_resolve_track_signs_refuses_bad_input():
    from tapjump.tracking.section import resolve_track_signs

    pos, floor = _bilayer_rows(np.random.default_rng(0), 550.0, n_taps=1)
    with pytest.raises(ValueError, match="z_floor_um"):
        resolve_track_signs(pos, R, 550.0, z_floor_um=float("nan"))
    with pytest.raises(ValueError, match="radius_um"):
        resolve_track_signs(pos, -1.0, 550.0)
    with pytest.raises(ValueError, match="h_um"):
        resolve_track_signs(pos.drop(columns=["h_um"]), R, 550.0)
    with pytest.raises(aq.ParameterError, match="z_floor_um"):
        TrackConfig(z_floor_um=float("inf"))


def _rising_sequence(tmp_path, floor_below_um=200.0):
    """Two rendered layers, cue off, the packing rising 3 um a tap (the drift vote points the wrong way), the
    floor recorded in sequence.json ``floor_below_um`` below the plane's deepest possible centre (plane - R)."""
    rng = np.random.default_rng(5)
    P = RenderParams.preset("section").replace(container_diameter_um=None, cue_level=0.0)
    plane = P.section_z_um
    floor = plane - R - floor_below_um
    pts = []          # pitch 700 um, the layers offset by half a pitch: 495 um apart in the plane, so a lower
    for i in range(4):  # and an upper bead must be on opposite sides (and are, 350-470 um apart in height)
        for j in range(4):
            pts.append([plane - rng.uniform(140, 190), 350 + i * 700, 350 + j * 700])
            pts.append([plane + rng.uniform(210, 280), 700 + i * 700, 700 + j * 700])
    c = np.array(pts) + np.concatenate([np.zeros((len(pts), 1)), rng.normal(0, 3, (len(pts), 2))], axis=1)
    keep = [k for k in range(len(c)) if all(np.linalg.norm(c[k] - c[m]) > 605 for m in range(k))]
    traj = [c[keep]]
    for _ in range(1, 5):
        nxt = traj[-1].copy()
        nxt[:, 0] += 3.0
        traj.append(nxt + rng.normal(0, 1.0, nxt.shape))
    win = Window(x_um=(0, 3100), y_um=(0, 3100), z_um=(0, 1200))
    _, origin = win.grid(P.voxel_um)
    imgs = [render_image(x, np.full(len(x), R), P, win, tap=t, check=False) for t, x in enumerate(traj)]
    seq = aq.write_sequence(tmp_path / "sec", imgs, taps=range(len(traj)), voxel_um=(np.nan, *P.voxel_um[1:]),
                            origin_um=(plane, origin[1], origin[2]), diameter_um=2 * R, z_floor_um=floor)
    return seq, traj, plane, P, floor


def test_section_floor_from_the_sidecar_decides_signs_without_the_cue(tmp_path):
    """Cue off and a drift vote pointing the wrong way: the floor recorded in sequence.json decides the beads
    too high above it to be below the plane, and geometry carries their signs to the others."""
    seq, traj, plane, P, floor = _rising_sequence(tmp_path)
    cfg = TrackConfig(psf_sigma_um=(P.psf_sigma_z_um, P.psf_sigma_xy_um))
    res = track(seq, tmp_path / "out", config=cfg, progress=False)
    assert res.run["scene"]["z_floor_um"] == pytest.approx(floor)
    frac, rmse = _check(res.positions, traj, plane)
    assert frac >= 0.99 and rmse <= 0.01 * 2 * R
    assert set(res.positions.sign_from) <= {"floor", "geometry"}
    # a floor given to the tracker wins over the sidecar's: one far below says nothing, the (wrong) drift decides
    low = track(seq, tmp_path / "out_low", config=cfg.replace(z_floor_um=floor - 5000.0), progress=False)
    assert low.run["config"]["z_floor_um"] == pytest.approx(floor - 5000.0)
    assert _check(low.positions, traj, plane)[0] <= 0.5


def _locate(centres, cue_level, seed=0, size=1800.0):
    from tapjump.tracking.section import locate_section

    P = RenderParams.preset("section").replace(container_diameter_um=None, cue_level=cue_level, seed=seed)
    plane = P.section_z_um
    c = np.array(centres, float) + [plane, 0.0, 0.0]
    win = Window(x_um=(0, size), y_um=(0, size), z_um=(0, 1200))
    _, origin = win.grid(P.voxel_um)
    img = np.asarray(render_image(c, np.full(len(c), R), P, win, tap=0, check=False), float).reshape(-1, int(round(size / 6)))
    geometry = Geometry((np.nan, *P.voxel_um[1:]), (plane, origin[1], origin[2]), R)
    res = locate_section(img, geometry, config=TrackConfig(psf_sigma_um=(P.psf_sigma_z_um, P.psf_sigma_xy_um)))
    return res.beads, c, plane


def _errors(found, c):
    from scipy.spatial import cKDTree

    d, ii = cKDTree(c[:, 1:]).query(found[["y_um", "x_um"]].to_numpy())
    return d, ii


def test_the_gap_between_three_touching_discs_is_not_a_bead():
    """Three equatorial beads whose discs touch enclose a concave gap; filled as if it were a cue it would seed a
    false bead that pulls the three by 5-8 um."""
    a = 601.0
    tri = np.array([[0.0, 0.0], [a, 0.0], [a / 2, a * np.sqrt(3) / 2]]) + [600.0, 600.0]
    centres = np.column_stack([[12.0, -20.0, 5.0], tri])
    for seed in range(2):
        found, c, _ = _locate(centres, 0.0, seed=seed)
        d, ii = _errors(found, c)
        assert len(found) == 3 and sorted(ii) == [0, 1, 2]
        assert d.max() < 1.5      # um; sigma ~0.07 um


def test_a_cap_beside_a_cue_bead_is_fitted_without_the_cue():
    """A small cap above the plane 280 um from a bead below it (whose disc carries the bright cue): each fit
    region reaches into the other's disc, and the cue, not in the model, would pull a fitted cap by ~7 um."""
    centres = [[-250.0, 900.0, 900.0], [282.0, 900.0, 1180.0]]
    for seed in range(2):
        found, c, _ = _locate(centres, 0.4, seed=seed)
        d, ii = _errors(found, c)
        assert len(found) == 2 and sorted(ii) == [0, 1]
        assert d[ii == 0][0] < 1.0 and d[ii == 1][0] < 1.5    # um; sigmas ~0.18 and ~0.45 um
