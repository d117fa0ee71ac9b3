"""The napari plugin in a real window (under Xvfb, started by pytest-xvfb) and the TrackMate export.

These tests need the ``view`` extra (napari with PyQt5) and a display server (``xvfb``); the
README's test command installs both, so nothing here is skipped.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import tifffile

from tapjump.cli import main
from tapjump.tracking import TrackConfig, track
from tapjump.tracking.geometry import Geometry
from tapjump.tracking.refine import model_image

# napari's dependencies warn of their own deprecations; those are not tapjump's to fix
pytestmark = [pytest.mark.filterwarnings("ignore::DeprecationWarning"),
              pytest.mark.filterwarnings("ignore::PendingDeprecationWarning"),
              pytest.mark.filterwarnings("ignore::FutureWarning"),
              pytest.mark.filterwarnings("ignore:System theme detection:UserWarning")]

VOX = (24.0, 12.0, 12.0)
SHAPE = (54, 150, 150)
R = 300.0


def _centres():
    base = np.array([[330 + k * 640, 330 + i * 860, 330 + j * 860] for k in range(2) for i in range(2)
                     for j in range(2)], float)
    rng = np.random.default_rng(5)
    traj = [base]
    for t in range(1, 3):
        step = traj[-1] + rng.normal(0, 1.8, base.shape)
        if t == 2:
            step[5] += np.array([-60.0, 130.0, 150.0])      # a 0.35 D jump
        traj.append(step)
    return traj


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    root = tmp_path_factory.mktemp("napari")
    seq = root / "seq"
    seq.mkdir()
    rng = np.random.default_rng(0)
    for t, c in enumerate(_centres()):
        f = np.clip(1 - model_image(SHAPE, c, np.full(len(c), R), Geometry(VOX, psf_sigma_um=(24.0, 12.0))), 0, 1)
        img = 1000.0 + 2000.0 * f + rng.normal(0, 1, SHAPE) * np.sqrt(100 + 4000 * f)
        tifffile.imwrite(seq / f"tap_{t}.tif", np.round(img).astype(np.uint16))
    truth = pd.DataFrame([{"tap": t, "particle": k, "z_um": c[k, 0], "y_um": c[k, 1], "x_um": c[k, 2], "r_um": R}
                          for t, c in enumerate(_centres()) for k in range(len(c))])
    truth.to_parquet(seq / "truth.parquet")          # as a rendered sequence carries it
    (seq / "sequence.json").write_text('{"voxel_um": [24.0, 12.0, 12.0], "diameter_um": 600}')
    out = root / "trk"
    import tapjump.acquisition as aq

    res = track(aq.open_sequence(seq, voxel_um=VOX), out, config=TrackConfig(diameter_um=600.0,
                                                                                psf_sigma_um=(24.0, 12.0)),
                progress=False)
    assert len(res.jumps) >= 1
    return out


def test_trackmate_file_reads_back_with_an_independent_reader(tracked, tmp_path):
    from pytrackmate import trackmate_peak_import

    xml, csv = tmp_path / "tracks.xml", tmp_path / "tracks.csv"
    assert main(["export", str(tracked), "--trackmate", str(xml), "--csv", str(csv)]) == 0
    pos = pd.read_parquet(tracked / "positions.parquet").sort_values(["tap", "particle"]).reset_index(drop=True)
    got = trackmate_peak_import(xml, get_tracks=True)
    assert len(got) == len(pos)
    got = got.sort_values(["t_stamp", "spot_id"]).reset_index(drop=True)
    np.testing.assert_allclose(got[["x", "y", "z"]].to_numpy(), pos[["x_um", "y_um", "z_um"]].to_numpy(), atol=1e-6)
    np.testing.assert_array_equal(got["t"].to_numpy(), pos["tap"].to_numpy())
    # the links: each TrackMate track is exactly one trackpy particle
    pairs = set(zip(got["label"].astype(int), pos["particle"].astype(int)))
    assert len(pairs) == got["label"].nunique() == pos["particle"].nunique()
    np.testing.assert_allclose(got["w"].to_numpy(), 2 * pos["r_um"].to_numpy(), rtol=1e-12)
    table = pd.read_csv(csv)
    np.testing.assert_allclose(table[["x_um", "y_um", "z_um"]].to_numpy(), pos[["x_um", "y_um", "z_um"]].to_numpy())
    assert main(["export", str(tracked), "--trackmate", str(xml)]) == 2                   # not replaced silently
    assert main(["export", str(tracked), "--trackmate", str(xml), "--overwrite"]) == 0    # its own file
    assert main(["export", str(tracked), "--csv", str(csv), "--overwrite"]) == 2          # a CSV is never replaced


@pytest.fixture
def viewer():
    import napari

    v = napari.Viewer(show=True)
    yield v
    v.close()


def _screenshot(v):
    """The canvas once drawing has settled (two screenshots alike): on a busy machine layers draw late."""
    import time

    from qtpy.QtWidgets import QApplication

    last = None
    for _ in range(50):
        QApplication.processEvents()
        shot = v.screenshot(canvas_only=True, flash=False)[..., :3].astype(int)
        if last is not None and shot.shape == last.shape and np.array_equal(shot, last):
            return shot
        last = shot
        time.sleep(0.05)
    return last


def test_the_plugin_opens_a_tracked_folder_in_a_window(tracked, viewer):
    layers = viewer.open(str(tracked), plugin="tapjump")
    names = {lyr.name: type(lyr).__name__ for lyr in viewer.layers}
    assert names == {"images": "Image", "beads": "Points", "tracks": "Tracks", "truth": "Points",
                     "jumps": "Vectors"}, names
    assert len(layers) == 5
    truth = pd.read_parquet(tracked.parent / "seq" / "truth.parquet")
    np.testing.assert_allclose(np.sort(viewer.layers["truth"].data[:, 2]), np.sort(truth["y_um"]))
    img = viewer.layers["images"]
    np.testing.assert_allclose(img.scale, (1.0,) + VOX)                    # µm on every axis
    pos = pd.read_parquet(tracked / "positions.parquet")
    beads = viewer.layers["beads"]
    order = np.lexsort((pos["particle"], pos["tap"]))
    got = beads.data[np.lexsort((beads.features["particle"], beads.features["tap"]))]
    np.testing.assert_allclose(got[:, 1:], pos[["z_um", "y_um", "x_um"]].to_numpy()[order])
    np.testing.assert_allclose(beads.features["r_um"].to_numpy()[np.lexsort((beads.features["particle"],
                                                                             beads.features["tap"]))],
                               pos["r_um"].to_numpy()[order])
    jumps = pd.read_parquet(tracked / "jumps.parquet")
    vec = viewer.layers["jumps"].data
    assert len(vec) == len(jumps)
    np.testing.assert_allclose(vec[:, 0, 1:], jumps[["z_before_um", "y_before_um", "x_before_um"]].to_numpy())
    np.testing.assert_allclose(vec[:, 0, 1:] + vec[:, 1, 1:], jumps[["z_um", "y_um", "x_um"]].to_numpy())


def test_the_window_shows_dark_beads_ringed_by_their_sections(tracked, viewer):
    from tapjump.analysis.napari_plugin import JumpWidget

    viewer.open(str(tracked), plugin="tapjump")
    w = JumpWidget(viewer)
    # a slice through the lower layer of beads at the first tap: dark circles in bright fluid, yellow rings
    viewer.layers["beads"].visible = False
    viewer.dims.point = (0.0, 330.0, viewer.dims.point[2], viewer.dims.point[3])
    viewer.reset_view()
    shot = _screenshot(viewer)
    lum = shot.mean(axis=2)
    assert shot.std() > 20                                                  # not blank
    rows, cols = np.nonzero(lum > 40)                                       # the image: bright noisy fluid
    box = lum[rows.min():rows.max() + 1, cols.min():cols.max() + 1]
    r, g, b = shot[..., 0], shot[..., 1], shot[..., 2]
    yellow = (r > 90) & (g > 90) & (b < 0.5 * np.minimum(r, g))           # yellow, also where antialiased
    from scipy import ndimage

    discs, n = ndimage.label(box < 15)
    sizes = ndimage.sum(np.ones_like(box), discs, index=np.arange(1, n + 1))
    big = np.flatnonzero(sizes > 0.01 * box.size) + 1
    assert len(big) == 4                                                    # the four beads of the lower layer
    sub = yellow[rows.min():rows.max() + 1, cols.min():cols.max() + 1]
    for k in big:                                                           # each dark disc ringed in yellow
        ring = ndimage.binary_dilation(discs == k, iterations=4) & ~(discs == k)
        assert sub[ring].mean() > 0.15
    assert sub.sum() < 0.6 * sum(ndimage.binary_dilation(discs == k, iterations=4).sum() for k in big)
    # the rings are the sections: diameter 2 sqrt(R^2 - h^2) of each bead the slice cuts
    pos = pd.read_parquet(tracked / "positions.parquet")
    first = pos[pos.tap == 0]
    h = first["z_um"].to_numpy() - viewer.dims.point[1]
    cut = np.abs(h) < first["r_um"].to_numpy()
    np.testing.assert_allclose(np.sort(w.sections_size), np.sort(2 * np.sqrt(first["r_um"].to_numpy()[cut] ** 2
                                                                             - h[cut] ** 2)))


def test_the_jump_widget_goes_to_a_jump_and_shows_its_row(tracked, viewer):
    from tapjump.analysis.napari_plugin import JumpWidget

    viewer.open(str(tracked), plugin="tapjump")
    w = JumpWidget(viewer)
    jumps = pd.read_parquet(tracked / "jumps.parquet")
    assert w.list.count() == len(jumps)
    w.list.setCurrentRow(0)
    row = jumps.iloc[0]
    assert viewer.dims.point[0] == pytest.approx(2.0)                      # the image of the jump's tap
    assert viewer.dims.point[1] == pytest.approx(row["z_um"], abs=VOX[0])     # the slice through its new place
    assert f"particle = {int(row['particle'])}" in w.label.text() and "d_D" in w.label.text()


def test_tapjump_view_opens_the_same_window_with_the_jump_list(tracked):
    from tapjump.analysis.napari_plugin import view

    v = view(tracked, block=False)
    try:
        assert [lyr.name for lyr in v.layers] == ["images", "beads", "tracks", "truth", "jumps", "sections"]
        assert "jumps" in v.window._dock_widgets
    finally:
        v.close()


def test_napari_offers_the_reader_for_a_folder(tracked, viewer):
    """``napari DIR`` with no plugin named: napari's own reader also takes folders, so napari asks which
    (a dialog in the window); tapjump is among the choices.  ``napari DIR --plugin tapjump`` picks it."""
    from napari.errors import MultipleReaderError

    with pytest.raises(MultipleReaderError) as err:
        viewer.open(str(tracked), plugin=None)
    assert "tapjump" in str(err.value)
    viewer.open(str(tracked), plugin="tapjump")
    assert [lyr.name for lyr in viewer.layers] == ["images", "beads", "tracks", "truth", "jumps"]


def test_the_reader_opens_a_rendered_sequence_and_a_simulation_run(tracked, tmp_path, viewer):
    from tapjump.analysis.napari_plugin import get_reader
    from tapjump.simulation import SimConfig, simulate

    seq = tracked.parent / "seq"
    assert get_reader(str(seq)) is not None and get_reader(str(tmp_path)) is None
    viewer.open(str(seq), plugin="tapjump")                 # the images and their truth as the beads
    assert [lyr.name for lyr in viewer.layers] == ["images", "beads", "tracks"]
    assert len(viewer.layers["beads"].data) == sum(len(c) for c in _centres())
    run = simulate(SimConfig(n=32, box=8.0, taps=2, eps=0.08, seed=1, checkpoint_every=100), tmp_path / "run",
                   progress=False)
    viewer.layers.clear()
    viewer.open(str(run), plugin="tapjump")                 # a simulation run: beads and tracks, no images
    assert [lyr.name for lyr in viewer.layers] == ["beads", "tracks"]
    assert len(viewer.layers["beads"].data) == 3 * 32
