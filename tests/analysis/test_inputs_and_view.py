"""The real one-tap stack, the other inputs (simulation run), bad inputs, atomic output, the viewer's layers."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pandas as pd
import pytest
from analysis_helpers import D, random_walk, table

from tapjump.errors import ParameterError, SequenceError
from tapjump.analysis import AnalysisConfig, analyze, layer_data, load_experiment
from tapjump.analysis import plots as plots_mod
from tapjump.cli import main


def test_real_one_tap_stack_is_analysed_and_says_what_needs_more_taps(peri_stack, tmp_path, capsys):
    # PERI's demo stack: voxel about 1 µm, spheres about 10 voxels; the PSF widths are the ones the tracker
    # fits on it (given here to skip the 30 s PSF fit: tests/tracking/test_real_stack.py runs that)
    trk = tmp_path / "trk"
    with warnings.catch_warnings():
        # the tracker may warn about this stack's accuracy (10 px per D): its business, not the analysis'
        warnings.simplefilter("ignore", UserWarning)
        assert main(["track", str(peri_stack), "--out", str(trk), "--voxel-um", "1,1,1", "--diameter-um", "10",
                     "-q", "--psf-um", "3.0,2.33"]) == 0
    capsys.readouterr()
    assert main(["analyze", str(trk), "-q"]) == 0
    text = capsys.readouterr().out
    assert "only one image" in text and "need at least two consecutive taps" in text
    out = trk / "analysis"
    side = json.loads((out / "analysis.json").read_text())
    assert side["summary"]["n_images"] == 1 and side["summary"]["jumps"]["n_jumps"] == 0
    import hashlib
    assert side["input"]["hashes"]["positions.parquet"] == \
        "sha256:" + hashlib.sha256((trk / "positions.parquet").read_bytes()).hexdigest()
    assert set(side["input"]["hashes"]) == {"positions.parquet", "jumps.parquet", "run.json"}
    assert any("only one image" in n for n in side["notes"])
    # what one tap allows is tried: the Voronoi packing fraction of the interior cells; this stack holds
    # about 36 beads in a volume a few D thick, where every cell reaches the hull, and the report says so
    cells = pd.read_parquet(out / "voronoi_cells.parquet")
    if len(cells):
        assert cells["phi_local"].between(0.3, 0.8).all()
    else:
        assert any("no interior Voronoi cell" in n for n in side["notes"])
    assert side["summary"]["n_particles"] >= 25
    assert pd.read_parquet(out / "msd.parquet").empty and pd.read_parquet(out / "jumps_per_tap.parquet").empty
    report = (out / "report.md").read_text()
    assert "## What could not be computed" in report and "MSD needs" not in report
    for png in ("msd.png", "vanhove.png", "jumps.png", "voronoi.png"):
        assert (out / png).stat().st_size > 5_000


def test_simulation_run_directory_is_read_in_micrometres(tmp_path):
    from tapjump.simulation.simulator.run import load_run, simulate
    from tapjump.simulation.simulator.tap import SimConfig

    run = simulate(SimConfig(n=64, box=8.0, taps=3, eps=0.08, seed=1, checkpoint_every=100), tmp_path / "run",
                   progress=False)
    exp = load_experiment(run)
    r = load_run(run)
    assert exp.kind == "simulation" and list(exp.taps) == [0, 1, 2, 3] and exp.sequence_path is None
    p3 = exp.positions[exp.positions.tap == 3].sort_values("particle")
    np.testing.assert_allclose(p3[["x_um", "y_um", "z_um"]].to_numpy(), r.unwrapped(3) * D / 2)
    res = analyze(run, tmp_path / "an", config=AnalysisConfig(bootstrap=10, jump_D=0.05, ambiguous_D=0.03), progress=False)
    assert len(res.tables["jumps"]) > 0 and any("trajectories only" in n for n in res.notes)
    assert not (tmp_path / "an" / "gallery" / "contact_sheet.png").exists()
    assert len(list((tmp_path / "an" / "gallery").glob("jump_*.png"))) == len(res.tables["jumps"])


def test_bad_inputs_name_the_file_the_problem_and_the_fix(tmp_path):
    with pytest.raises(SequenceError, match=r"nowhere: does not exist\. Fix: give the output folder"):
        load_experiment(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SequenceError, match="holds no positions.parquet.*Fix: run `tapjump track"):
        load_experiment(tmp_path / "empty")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "positions.parquet").write_bytes(b"PAR1 truncated")
    with pytest.raises(SequenceError, match=r"positions.parquet: cannot read the table"):
        load_experiment(bad)
    pos = table(random_walk(n=5, taps=3))
    pos.drop(columns="z_um").to_parquet(bad / "positions.parquet")
    with pytest.raises(SequenceError, match=r"lacks columns \['z_um'\]"):
        load_experiment(bad)
    pos.assign(x_um=np.where(pos.index == 4, np.nan, pos.x_um)).to_parquet(bad / "positions.parquet")
    with pytest.raises(SequenceError, match="row 4 .* NaN or infinite position"):
        load_experiment(bad)
    pd.concat([pos, pos.iloc[:1]]).to_parquet(bad / "positions.parquet")
    with pytest.raises(SequenceError, match="particle 0 appears twice at tap 0"):
        load_experiment(bad)
    pos.to_parquet(bad / "positions.parquet")
    (bad / "run.json").write_text("{truncated")
    with pytest.raises(SequenceError, match=r"run.json: cannot read the JSON sidecar"):
        load_experiment(bad)
    (bad / "run.json").unlink()
    with pytest.raises(SequenceError, match="accelerometer log does not exist"):
        analyze(bad, taplog=tmp_path / "no.csv", progress=False)
    with pytest.raises(ParameterError, match="msd_origin"):
        AnalysisConfig(msd_origin="middle")
    with pytest.raises(ParameterError, match="unknown analysis parameters"):
        AnalysisConfig.from_dict({"bogus": 1})
    with pytest.raises(ParameterError, match="fit_ranges"):
        AnalysisConfig(fit_ranges=((5, 2),))
    assert main(["analyze", str(tmp_path / "empty"), "-q"]) == 2


def test_a_failure_leaves_no_partial_output(tmp_path, monkeypatch):
    src = tmp_path / "trk"
    src.mkdir()
    table(random_walk(n=60, taps=4)).to_parquet(src / "positions.parquet")
    ok = analyze(src, tmp_path / "an", config=AnalysisConfig(bootstrap=5), progress=False)
    stamp = (ok.out / "report.md").read_text()

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(plots_mod, "plot_voronoi", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        analyze(src, tmp_path / "an", config=AnalysisConfig(bootstrap=5), progress=False)
    assert (tmp_path / "an" / "report.md").read_text() == stamp          # the old output is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["an", "trk"]   # and no temporary folder is left
    with pytest.raises(RuntimeError):
        analyze(src, tmp_path / "new", config=AnalysisConfig(bootstrap=5), progress=False)
    assert not (tmp_path / "new").exists()


def test_view_layers_are_built_without_a_window(tmp_path):
    import tapjump.acquisition as aq

    xyz = random_walk(n=6, taps=3, sigma_um=2.0, box_um=1000.0)
    pos = table(xyz, taps=[10, 11, 12]).iloc[1:]          # particle 0 is missing at tap 10
    imgs = [np.zeros((4, 8, 8), np.float32) for _ in range(3)]
    seq = aq.write_sequence(tmp_path / "seq", iter(imgs), taps=[10, 11, 12], voxel_um=(24.0, 12.0, 12.0),
                            origin_um=(5.0, 6.0, 7.0), diameter_um=D)
    seq = aq.open_sequence(seq)
    cat = pd.DataFrame({"tap": [11], "particle": [3], "x_um": [1.0], "y_um": [2.0], "z_um": [3.0],
                        "x_before_um": [101.0], "y_before_um": [52.0], "z_before_um": [33.0], "d_D": [0.2]})
    layers = layer_data(pos, seq=seq, catalogue=cat, diameter_um=D)
    kinds = [(kw["name"], kind) for _, kw, kind in layers]
    assert kinds == [("images", "image"), ("beads", "points"), ("tracks", "tracks"), ("jumps", "vectors")]
    img, ikw, _ = layers[0]
    assert img.shape == (3, 4, 8, 8) and ikw["scale"] == (1.0, 24.0, 12.0, 12.0)
    assert ikw["translate"] == (0.0, 5.0, 6.0, 7.0)
    pts, pkw, _ = layers[1]
    assert pts.shape == (len(pos), 4)
    row = pos[(pos.tap == 12) & (pos.particle == 4)].iloc[0]
    k = np.flatnonzero((pkw["features"]["tap"] == 12) & (pkw["features"]["particle"] == 4))[0]
    np.testing.assert_allclose(pts[k], [2, row.z_um, row.y_um, row.x_um])      # t = image index, then z, y, x µm
    tracks = layers[2][0]
    assert tracks.shape == (len(pos), 5)
    key = tracks[:, 0] * 100 + tracks[:, 1]
    assert np.all(np.diff(key) > 0)                        # sorted by track, then time, as napari requires
    assert list(tracks[tracks[:, 0] == 0][:, 1]) == [1, 2]
    # the jump: from its place before, along the step to its place after, at the jump's image (t = 1)
    np.testing.assert_allclose(layers[3][0], [[[1, 33.0, 52.0, 101.0], [0, -30.0, -50.0, -100.0]]])
    assert layers[3][1]["metadata"]["catalogue"][0]["frame"] == 1
    np.testing.assert_allclose(pkw["features"]["r_um"], D / 2)       # no r_um in the table: D / 2 each


def test_sections_are_the_discs_a_slice_cuts_from_each_bead():
    from tapjump.analysis.view import section_points

    centres = np.array([[0, 300.0, 10, 10], [0, 480.0, 20, 20], [0, 700.0, 30, 30], [1, 300.0, 40, 40]])
    pts, d = section_points(centres, np.full(4, 300.0), t=0, z=300.0)
    np.testing.assert_allclose(pts[:, 2], [10, 20])                        # the third is 400 µm away, the fourth later
    np.testing.assert_allclose(d, [600.0, 2 * np.sqrt(300.0**2 - 180.0**2)])
    assert np.all(pts[:, 1] == 300.0)
    assert section_points(centres[:, 1:], np.full(4, 300.0), 0, 300.0)[0].shape == (0, 4)   # sections: no z


def test_view_without_napari_says_how_to_install_it(tmp_path, monkeypatch):
    import builtins

    real = builtins.__import__

    def no_napari(name, *a, **k):
        if name == "napari" or name.startswith("napari."):
            raise ImportError("No module named 'napari'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_napari)
    with pytest.raises(ParameterError, match=r"needs napari.*pip install -e '\.\[view\]'"):
        from tapjump.analysis.napari_plugin import view
        view(tmp_path)
    assert main(["view", str(tmp_path)]) == 2


def test_gamma_from_the_sequence_metadata_drives_the_rate_and_voronoi_can_skip_taps(tmp_path):
    import tapjump.acquisition as aq

    taps = list(range(6))
    imgs = [np.zeros((4, 8, 8), np.float32) for _ in taps]
    seq = aq.write_sequence(tmp_path / "seq", iter(imgs), taps=taps, voxel_um=(24.0, 12.0, 12.0), diameter_um=D,
                            gamma=[None, 3.0, 0.8, 4.0, 5.0, 1.0])
    xyz = random_walk(n=300, taps=6, sigma_um=1.0, seed=7, box_um=5000.0)
    xyz[3:, 5, 2] -= 0.4 * D                        # one jump at tap 3
    trk = tmp_path / "trk"
    trk.mkdir()
    table(xyz).to_parquet(trk / "positions.parquet")
    (trk / "run.json").write_text(json.dumps({"diameter_um": D, "input": {"path": str(seq)}}))
    exp = load_experiment(trk)
    assert list(exp.gamma["tap"]) == [1, 2, 3, 4, 5] and exp.sequence_path == seq
    # a run.json naming images that moved: said, and --seq finds them
    (trk / "run.json").write_text(json.dumps({"diameter_um": D, "input": {"path": str(tmp_path / "moved")}}))
    moved = load_experiment(trk)
    assert moved.sequence_path is None and moved.missing_sequence == str(tmp_path / "moved")
    assert load_experiment(trk, sequence=seq).sequence_path == seq
    with pytest.raises(SequenceError, match="image sequence does not exist"):
        load_experiment(trk, sequence=tmp_path / "nope")
    r = analyze(trk, tmp_path / "m", config=AnalysisConfig(bootstrap=0), progress=False)
    assert any("are not there" in n and "--seq" in n for n in r.notes)
    (trk / "run.json").write_text(json.dumps({"diameter_um": D, "input": {"path": "../seq"}}))   # relative
    assert load_experiment(trk).sequence_path == seq        # an older run.json: relative to the tracked folder
    res = analyze(trk, config=AnalysisConfig(bootstrap=0, voronoi_every=2, gamma_bins=2), progress=False,
                  gallery=False)
    note = res.summary["jump_gamma_note"]
    assert note["excluded_taps"] == [2, 5] and note["source"] == "sequence metadata"
    g = res.tables["jump_gamma"]
    assert g["n_taps"].sum() == 3 and g["n_jumps"].sum() == 1 and g["bead_taps"].sum() == 900
    assert set(res.tables["voronoi_cells"]["tap"]) <= {0, 2, 4}
    assert len(res.tables["cage_tap"]) == 5
