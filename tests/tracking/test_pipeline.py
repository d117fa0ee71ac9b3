"""The tracker end to end on model stacks with known positions: accuracy, links, a jump, resume, errors."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

import tapjump.acquisition as aq
from tapjump.errors import ParameterError
from tapjump.outputs import OutputError
from tapjump.tracking import TrackConfig, rerun_jumps, track
from tapjump.tracking.refine import model_image
from tapjump.tracking.geometry import Geometry

VOX = (24.0, 12.0, 12.0)
PSF = (24.0, 12.0)
R = 300.0
SHAPE = (54, 150, 150)


def _scene(seed=0, n_taps=4, jump_tap=2):
    """Eight beads in two layers, loosely packed; bead 5 jumps 0.35 D sideways-down at ``jump_tap``."""
    rng = np.random.default_rng(seed)
    base = np.array([[330 + k * 640, 330 + i * 860, 330 + j * 860] for k in range(2) for i in range(2) for j in range(2)],
                    float) + rng.normal(0, 5, (8, 3))
    traj = [base]
    for t in range(1, n_taps):
        step = traj[-1] + rng.normal(0, 1.8, base.shape)  # cage motion ~0.003 D
        if t == jump_tap:
            step[5] += np.array([-60.0, 130.0, 150.0])     # 0.35 D, into free space
        traj.append(step)
    return traj


def _write(tmp_path, traj, noise=True, seed=0):
    rng = np.random.default_rng(seed + 100)

    def images():
        for c in traj:
            f = np.clip(1 - model_image(SHAPE, c, np.full(len(c), R), Geometry(VOX, psf_sigma_um=PSF)), 0, 1)
            img = 100.0 + 200.0 * f
            if noise:
                img = img + rng.normal(0, 1, img.shape) * np.sqrt(16 + 400 * f)
            yield img.astype(np.float32)

    return aq.write_sequence(tmp_path / "seq", images(), taps=range(len(traj)), voxel_um=VOX, diameter_um=2 * R)


def _matched_errors(positions, traj):
    from scipy.spatial import cKDTree

    errs = []
    for t, c in enumerate(traj):
        got = positions[positions.tap == t][["z_um", "y_um", "x_um"]].to_numpy()
        d, idx = cKDTree(c).query(got)
        assert len(got) == len(c) and len(set(idx)) == len(c)
        errs.append(got - c[idx])
    return np.concatenate(errs)


# the bench's fast setting: fits on 2 x 4 x 4 block means, two cold sweeps, one warm sweep, no settling
FAST = dict(fit_bin=(2, 4, 4), n_sweeps=2, warm_sweeps=1, settle_sigma=0.0)


@pytest.mark.parametrize("fast", [False, True], ids=["default", "fast"])
def test_track_finds_links_and_catalogues_the_jump(tmp_path, fast):
    traj = _scene()
    seq = _write(tmp_path, traj)
    cfg = TrackConfig(psf_sigma_um=PSF, **(FAST if fast else {}))
    res = track(seq, tmp_path / "out", config=cfg, progress=False, csv=True)
    pos = res.positions
    assert set(pos.tap) == {0, 1, 2, 3} and pos.particle.nunique() == 8
    err = _matched_errors(pos, traj)
    assert np.sqrt((err**2).mean(axis=0)).max() < 0.6   # micrometres = 0.001 D
    assert np.isfinite(pos[["sigma_x_um", "sigma_y_um", "sigma_z_um"]].to_numpy()).all()
    # the trackpy columns are the positions in voxels
    np.testing.assert_allclose(pos.x, pos.x_um / VOX[2])
    np.testing.assert_allclose(pos.z, pos.z_um / VOX[0])
    j = res.jumps
    assert len(j) == 1 and int(j.tap[0]) == 2
    assert j.d_D[0] == pytest.approx(np.linalg.norm([-60, 130, 150]) / 600, abs=0.01)
    assert bool(j.downward[0]) and j.ratio[0] > 10
    jumper = pos[(pos.tap == 2) & np.isclose(pos.x_um, j.x_um[0])].particle.iloc[0]
    assert jumper == j.particle[0]
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    assert run["summary"]["n_jumps"] == 1 and run["summary"]["empty_catalogue_reason"] == ""
    assert [t["mode"] for t in run["taps"]] == ["cold", "warm", "warm", "warm"]
    assert run["input"]["hashes"] and run["units"]["length"] == "um"
    compiled = [t["compile_seconds"] for t in run["taps"]]      # 0 where the kernels came from numba's cache
    assert all(c >= 0 for c in compiled) and run["summary"]["compile_seconds"] >= sum(compiled)
    for name in ("positions.parquet", "jumps.parquet", "positions.csv", "jumps.csv"):
        assert (tmp_path / "out" / name).is_file()


def test_a_jump_longer_than_the_link_range_is_catalogued_under_one_identity(tmp_path):
    """Bead 5 drops from its corner into the free centre of the eight-bead cell: 1.15 D, beyond trackpy's 0.95 D."""
    traj = _scene(seed=4, jump_tap=99)
    move = np.array([650.0, 760.0, 760.0]) - traj[1][5]
    for t in (2, 3):
        traj[t][5] += move
    seq = _write(tmp_path, traj, seed=4)
    res = track(seq, tmp_path / "out", config=TrackConfig(psf_sigma_um=PSF), progress=False)
    assert res.positions.particle.nunique() == 8
    j = res.jumps
    assert len(j) == 1 and int(j.tap[0]) == 2 and bool(j.downward[0])
    assert j.d_D[0] == pytest.approx(np.linalg.norm(move) / 600, abs=0.01) and j.d_D[0] > 1.1


@pytest.mark.parametrize("fast", [False, True], ids=["default", "fast"])
def test_track_resumes_finished_taps(tmp_path, fast):
    traj = _scene(seed=1, n_taps=3)
    seq = _write(tmp_path, traj, seed=1)
    cfg = TrackConfig(psf_sigma_um=PSF, **(FAST if fast else {}))
    first = track(seq, tmp_path / "out", config=cfg, progress=False)
    parts = sorted((tmp_path / "out" / "parts").glob("tap_*.parquet"))
    stamps = [p.stat().st_mtime_ns for p in parts]
    (parts[-1]).unlink()            # as if interrupted during the last tap
    (parts[-1].with_suffix(".json")).unlink()
    again = track(seq, tmp_path / "out", config=cfg, progress=False)
    assert [p.stat().st_mtime_ns for p in parts[:-1]] == stamps[:-1]   # finished taps were not redone
    np.testing.assert_allclose(again.positions[["x_um", "y_um", "z_um"]], first.positions[["x_um", "y_um", "z_um"]],
                               atol=1e-9)
    with pytest.raises(OutputError, match=r"other inputs or settings \(settings.config.jump_ratio: 10.0 -> 5.0\)"):
        track(seq, tmp_path / "out", config=cfg.replace(jump_ratio=5.0), progress=False)


def test_one_tap_gives_an_empty_catalogue_with_its_reason(tmp_path):
    seq = _write(tmp_path, _scene(n_taps=1), noise=False)
    res = track(seq, tmp_path / "out", config=TrackConfig(psf_sigma_um=PSF), progress=False)
    assert len(res.jumps) == 0 and "only one tap" in res.run["summary"]["empty_catalogue_reason"]
    assert len(res.positions) == 8
    res2 = rerun_jumps(tmp_path / "out", tmp_path / "rerun", jump_min_D=0.2)
    assert len(res2) == 0
    assert json.loads((tmp_path / "rerun" / "jumps.json").read_text())["thresholds"]["jump_min_D"] == 0.2


def test_bad_diameter_is_refused_before_work(tmp_path):
    seq = _write(tmp_path, _scene(n_taps=1), noise=False)
    with pytest.raises(ParameterError, match="only 2.0 voxels wide"):
        track(seq, None, config=TrackConfig(diameter_um=24.0), progress=False)
    with pytest.raises(ParameterError, match="fit_bin"):
        TrackConfig(fit_bin=(2, 4))
    assert TrackConfig.from_dict(TrackConfig(fit_bin=(2, 4, 4)).to_dict()).fit_bin == (2, 4, 4)
    with pytest.raises(ParameterError, match="diameter_um=-1"):
        TrackConfig(diameter_um=-1)


def test_parallel_blocks_on_a_local_dask_cluster_match_serial(tmp_path):
    """Two blocks of taps on a real dask LocalCluster (processes): same beads, links and jump as one process."""
    traj = _scene(seed=2)
    seq = _write(tmp_path, traj, seed=2)
    serial = track(seq, tmp_path / "serial", config=TrackConfig(psf_sigma_um=PSF), progress=False)
    par = track(seq, tmp_path / "par", config=TrackConfig(psf_sigma_um=PSF, workers=2), progress=False)
    run = json.loads((tmp_path / "par" / "run.json").read_text())
    assert [t["mode"] for t in run["taps"]] == ["cold", "warm", "cold", "warm"]  # block 2 starts cold
    a = serial.positions.sort_values(["tap", "x_um"])[["x_um", "y_um", "z_um"]].to_numpy()
    b = par.positions.sort_values(["tap", "x_um"])[["x_um", "y_um", "z_um"]].to_numpy()
    np.testing.assert_allclose(a, b, atol=0.1)   # micrometres: cold and warm fits meet at the same optimum
    assert par.positions.particle.nunique() == 8
    assert list(par.jumps.tap) == list(serial.jumps.tap) == [2]


@pytest.fixture
def dask_scheduler(tmp_path):
    """A ``dask scheduler`` and a ``dask worker`` of two single-thread processes, started as a user would."""
    import subprocess
    import sys
    import time

    from dask.distributed import Client

    info = tmp_path / "scheduler.json"
    common = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--scheduler-file", str(info),
                               "--port", "0", "--no-dashboard"], **common)]
    try:
        t0 = time.monotonic()
        while not info.is_file() and time.monotonic() - t0 < 60:
            time.sleep(0.2)
        assert info.is_file(), "the dask scheduler did not start within 60 s"
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", "--scheduler-file", str(info),
                                       "--nworkers", "2", "--nthreads", "1", "--no-dashboard",
                                       "--local-directory", str(tmp_path / "dask-worker")], **common))
        address = json.loads(info.read_text())["address"]
        with Client(address) as client:
            client.wait_for_workers(2, timeout=120)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def test_a_separately_started_dask_scheduler_reproduces_the_in_process_run(tmp_path, dask_scheduler):
    """``track(..., scheduler=ADDRESS)`` on a scheduler and workers started apart from tapjump gives positions,
    particle ids and jumps identical to the same two blocks of taps run in this process
    (``scheduler="synchronous"``), and within 0.1 um of the single-block serial run."""
    traj = _scene(seed=2)
    seq = _write(tmp_path, traj, seed=2)
    cfg = TrackConfig(psf_sigma_um=PSF)
    far = track(seq, tmp_path / "far", config=cfg, progress=False, scheduler=dask_scheduler)
    here = track(seq, tmp_path / "here", config=cfg, progress=False, scheduler="synchronous")
    run = json.loads((tmp_path / "far" / "run.json").read_text())
    assert [t["mode"] for t in run["taps"]] == ["cold", "warm", "cold", "warm"]
    pd.testing.assert_frame_equal(far.positions, here.positions)
    pd.testing.assert_frame_equal(far.jumps, here.jumps)
    assert list(far.jumps.tap) == [2]
    serial = track(seq, None, config=cfg, progress=False)
    a = serial.positions.sort_values(["tap", "x_um"])[["x_um", "y_um", "z_um"]].to_numpy()
    b = far.positions.sort_values(["tap", "x_um"])[["x_um", "y_um", "z_um"]].to_numpy()
    np.testing.assert_allclose(a, b, atol=0.1)
    # the block split is part of the output's identity: a serial rerun into the same folder does not reuse it
    with pytest.raises(OutputError, match="blocks"):
        track(seq, tmp_path / "far", config=cfg, progress=False)


@pytest.mark.parametrize("psf", [(24.0, 12.0), (40.0, 20.0)])
def test_estimate_psf_recovers_the_widths_of_a_model_stack(psf):
    """The fitted (sigma_z, sigma_xy) of a noisy model stack lie within 4 % of the widths it was made with,
    starting from the voxel size (the default start), from beads 5 um off their true centres."""
    from tapjump.tracking.locate import estimate_psf

    rng = np.random.default_rng(3)
    c = _scene()[0]
    f = np.clip(1 - model_image(SHAPE, c, np.full(len(c), R), Geometry(VOX, psf_sigma_um=psf)), 0, 1)
    img = 100.0 + 200.0 * f + rng.normal(0, 1, SHAPE) * np.sqrt(16 + 400 * f)
    start = c + rng.normal(0, 5.0, c.shape)
    sz, sxy = estimate_psf(img, start, np.full(len(c), R + 4.0), Geometry(VOX, (0.0, 0.0, 0.0)), noise=(16.0, 2.0))
    assert sz == pytest.approx(psf[0], rel=0.04) and sxy == pytest.approx(psf[1], rel=0.04)


def test_a_bead_that_did_not_move_keeps_its_first_sweep(tmp_path):
    """Taps 0-2 image the same packing (fresh noise), then bead 0 moves 3 um: on the still taps every bead
    stays within the noise in the first warm sweep and is not swept again; on tap 3 seven beads are still
    (bead 0 and the bead within 2.2 R of it, above it, get the second sweep).  Every centre stays within 5
    of its reported standard errors of the truth, and near the fit that sweeps every bead twice."""
    base = _scene(seed=4, n_taps=1)[0]
    moved = base.copy()
    moved[0] += np.array([0.0, 3.0, 0.0])
    traj = [base, base, base, moved]
    seq = _write(tmp_path, traj, seed=4)
    res = track(seq, None, config=TrackConfig(psf_sigma_um=PSF), progress=False)
    taps = res.run["taps"]
    assert [t["n_still"] for t in taps] == [0, 8, 8, 7]
    from scipy.spatial import cKDTree

    pos = res.positions.sort_values(["tap", "particle"])
    for t, c in enumerate(traj):
        got = pos[pos.tap == t]
        xyz = got[["z_um", "y_um", "x_um"]].to_numpy()
        sig = got[["sigma_z_um", "sigma_y_um", "sigma_x_um"]].to_numpy()
        _, idx = cKDTree(c).query(xyz)
        assert len(set(idx)) == 8 and np.all(np.abs(xyz - c[idx]) < 5 * sig)
    full = track(seq, None, config=TrackConfig(psf_sigma_um=PSF, still_sigma=0.0), progress=False)
    assert [t["n_still"] for t in full.run["taps"]] == [0, 0, 0, 0]
    a = pos[["x_um", "y_um", "z_um"]].to_numpy()
    b = full.positions.sort_values(["tap", "particle"])[["x_um", "y_um", "z_um"]].to_numpy()
    assert np.max(np.abs(a - b)) < 0.5   # um: within a few standard errors of the fully swept fit


def test_a_stage_shift_is_registered_and_the_beads_followed(tmp_path):
    """The whole field moves 96 um in y and 84 um in x before tap 2 (8 and 7 voxels): the registration (on
    block means) measures it, the warm start carries the beads along, links and positions stay right."""
    traj = _scene(seed=3, jump_tap=99)
    shift = np.array([0.0, 96.0, 84.0])
    traj = [c + (shift if t >= 2 else 0.0) for t, c in enumerate(traj)]
    seq = _write(tmp_path, traj, seed=3)
    res = track(seq, tmp_path / "out", config=TrackConfig(psf_sigma_um=PSF), progress=False)
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    got = np.array([[t[f"shift_{a}_um"] for a in "zyx"] for t in run["taps"]])
    np.testing.assert_allclose(got[2], shift, atol=6.0)             # within half a voxel
    assert np.abs(got[[1, 3]]).max() < 6.0                          # no shift where there was none
    pos = res.positions
    assert pos.particle.nunique() == 8 and (pos.groupby("particle").tap.nunique() == 4).all()
    err = _matched_errors(pos, traj)
    assert np.sqrt((err**2).mean(axis=0)).max() < 0.6
    assert len(res.jumps) == 0


def test_track_cli_fast_preset_records_its_settings(tmp_path, capsys):
    from tapjump.cli import main

    seq = _write(tmp_path, _scene(n_taps=2))
    assert main(["track", str(seq), "--out", str(tmp_path / "out"), "--fast", "--psf-um", "24,12", "-q"]) == 0
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    cfg = run["config"]
    # fit_bin 'coarse', resolved on the first tap: blocks of at most R/6 = 50 um on 24 x 12 x 12 um voxels
    assert cfg["fit_bin"] == "coarse" and run["scene"]["fit_bin"] == [2, 4, 4]
    assert cfg["warm_sweeps"] == 1 and cfg["n_sweeps"] == 2
    assert cfg["settle_sigma"] == 0.0
    assert "16 positions of 8 beads" in capsys.readouterr().out
