"""Single-section mode: height from apparent radius, sign from the cue, geometry and drift."""

from __future__ import annotations

import numpy as np
import pytest

import acquisition as aq
from simulation.render import RenderParams, Window, render_image
from tracking import TrackConfig, track
from tracking.section import resolve_signs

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
    hole of the dark mask made the field one disc (1 bead of 97 found), and glass corners gave false discs."""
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
