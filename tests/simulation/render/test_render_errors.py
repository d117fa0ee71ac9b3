"""Bad input fails before rendering, with a message naming the parameter and the fix."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tapjump.errors import ParameterError, SequenceError
from tapjump.simulation.render import RenderParams, Window, load_positions, render_image, render_sequence

W = Window((0.0, 1200.0), (0.0, 1200.0), (0.0, 600.0))


def _table(rows):
    return pd.DataFrame(rows, columns=["tap", "particle", "x_um", "y_um", "z_um"])


def test_nan_position_is_refused(tmp_path):
    df = _table([[0, 0, 300.0, 300.0, 300.0], [0, 1, np.nan, 900.0, 300.0]])
    with pytest.raises(ParameterError, match="NaN"):
        render_sequence(df, tmp_path / "s", params=RenderParams.preset("ideal"), window=W)
    assert not (tmp_path / "s").exists()


def test_overlapping_beads_are_refused(tmp_path):
    df = _table([[0, 0, 300.0, 300.0, 300.0], [0, 7, 800.0, 300.0, 300.0]])
    with pytest.raises(ParameterError, match=r"beads 0 and 7 overlap by 0\.1667 D"):
        render_sequence(df, tmp_path / "s", params=RenderParams.preset("ideal"), window=W)
    with pytest.raises(ParameterError, match="overlap"):
        render_image(np.array([[300.0, 300, 300], [300, 300, 800]]), [300.0, 300.0],
                     RenderParams.preset("ideal"), W)
    # within the tolerance is fine
    render_image(np.array([[300.0, 300, 300], [300, 300, 895]]), [300.0, 300.0], RenderParams.preset("ideal"), W)


def test_empty_or_absurd_image_is_refused():
    with pytest.raises(ParameterError, match="empty image"):
        render_image(np.zeros((0, 3)), [], RenderParams.preset("ideal"), Window((0.0, 5.0), (0.0, 1200.0), (0, 600)))
    with pytest.raises(ParameterError, match="max_voxels"):
        render_image(np.zeros((0, 3)), [], RenderParams.preset("ideal", voxel_um=(0.1, 0.1, 0.1)), W)


@pytest.mark.parametrize("change, match", [
    (dict(voxel_um=(24.0, -1.0, 12.0)), "voxel_um"), (dict(photons=0.0), "photons"),
    (dict(dtype="int7"), "dtype"), (dict(bleach_per_image=1.5), "bleach"), (dict(quadrature=1), "quadrature"),
    (dict(psf_sigma_xy_um=float("nan")), "psf_sigma_xy_um"), (dict(nonsense=3), "unknown"),
])
def test_bad_parameters_are_refused(change, match):
    with pytest.raises(ParameterError, match=match):
        RenderParams.preset("ideal").replace(**change)


def test_unknown_preset_and_unreadable_sources(tmp_path):
    with pytest.raises(ParameterError, match="preset 'nope' is unknown"):
        RenderParams.preset("nope")
    with pytest.raises(SequenceError, match="not a simulation run directory"):
        load_positions(tmp_path)
    bad = tmp_path / "t.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(SequenceError, match="lacks columns"):
        load_positions(bad)


def test_presets_round_trip_through_json(tmp_path):
    for name in ("ideal", "realistic", "lowsnr", "section"):
        p = RenderParams.preset(name)
        p.save(tmp_path / f"{name}.json")
        assert RenderParams.load(tmp_path / f"{name}.json") == p
        assert RenderParams.preset(str(tmp_path / f"{name}.json")) == p
    r, low = RenderParams.preset("realistic"), RenderParams.preset("lowsnr")
    assert r.voxel_um == (24.0, 12.0, 12.0) and r.psf_sigma_xy_um == 12.0 and r.psf_sigma_z_um == 24.0
    assert r.photons == 100.0 and r.container_diameter_um == 6000.0 and r.dtype == "uint16"
    assert np.exp(-256 * 24.0 / r.attenuation_length_um) == pytest.approx(0.8, abs=1e-4)
    assert low.photons == 25.0 and low.bleach_per_image == 0.02
    s = RenderParams.preset("section")
    assert s.cue_level == 0.4 and s.cue_radius_fraction == 0.6 and s.section_z_um is not None
    i = RenderParams.preset("ideal")
    assert not i.noise and i.psf_sigma_xy_um == 0 and i.psf_sigma_z_um == 0
