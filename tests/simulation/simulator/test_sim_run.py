"""Run directories: the file contract, exact resume, corrupted checkpoints, the CLI."""

import json
from pathlib import Path
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import zarr

import tapjump.simulation.simulator.run as runmod
from tapjump.errors import ParameterError, SequenceError
from tapjump.simulation.simulator.run import load_run, simulate
from tapjump.simulation.simulator.tap import SimConfig
from tapjump.cli import main

PHI_COLUMNS = ["tap", "phi_bulk", "mean_disp_D", "jumps_020", "jumps_025", "jumps_035", "sweeps",
               "capped", "min_gap_R"]
JUMP_COLUMNS = ["tap", "sphere", "x_before", "y_before", "z_before", "x_after", "y_after", "z_after",
                "d_D", "dz_D"]


def _cfg(**kw):
    base = dict(n=96, box=8.0, taps=6, eps=0.08, seed=4, checkpoint_every=2)
    base.update(kw)
    return SimConfig(**base)


def test_run_directory_contract(tmp_path):
    out = simulate(_cfg(), tmp_path / "run", progress=False)
    meta = json.loads((out / "run.json").read_text())
    assert meta["units"] == "R" and meta["radius"] == 1.0 and meta["L"] == 8.0 and meta["N"] == 96
    assert meta["seed"] == 4 and "version" in meta and "redeposition" in meta["model"]
    phi = pd.read_csv(out / "phi.csv")
    assert list(phi.columns[: len(PHI_COLUMNS)]) == PHI_COLUMNS
    assert phi["tap"].tolist() == list(range(7))
    assert phi["phi_bulk"].iloc[0] == meta["phi0_bulk"]
    g = zarr.open_group(str(out / "positions.zarr"), mode="r")
    assert g["positions"].shape == (7, 96, 3) and g["positions"].dtype == np.float64
    assert g["images"].shape == (7, 96, 2) and g["images"].dtype == np.int32
    assert g["taps"][:].tolist() == list(range(7))
    assert g.attrs["units"] == "R" and g.attrs["L"] == 8.0
    p = g["positions"][:]
    assert np.all((p[..., :2] >= 0) & (p[..., :2] < 8.0)) and np.all(p[..., 2] >= 1.0)
    jumps = pd.read_parquet(out / "jumps.parquet")
    assert list(jumps.columns) == JUMP_COLUMNS
    # every jump row matches the stored frames (unwrapped) and the thresholds
    run = load_run(out)
    for _, j in jumps.iterrows():
        f = run.frame_of_tap(int(j["tap"]))
        after = run.unwrapped(f)[int(j["sphere"])]
        before = run.unwrapped(f - 1)[int(j["sphere"])]
        np.testing.assert_allclose(after, [j["x_after"], j["y_after"], j["z_after"]])
        np.testing.assert_allclose(before, [j["x_before"], j["y_before"], j["z_before"]])
        assert j["d_D"] > 0.2 and j["dz_D"] < 0
    for thr, col in ((0.2, "jumps_020"), (0.25, "jumps_025"), (0.35, "jumps_035")):
        counts = jumps[jumps["d_D"] > thr].groupby("tap").size()
        assert phi.set_index("tap")[col].drop(0).sum() == counts.sum()
    z, prof = run.phi_profile(6, dz=1.0)
    assert np.all((prof >= 0) & (prof < 0.75))
    # the profile integrates to the total sphere volume
    assert prof.sum() * 1.0 * 64.0 == pytest.approx(96 * 4 / 3 * np.pi, rel=1e-9)
    # mean displacement column equals the stored frames
    d = np.linalg.norm(run.unwrapped(3) - run.unwrapped(2), axis=1).mean() / 2
    assert run.phi.loc[3, "mean_disp_D"] == pytest.approx(d, rel=1e-12)


def test_resume_after_interrupt_equals_uninterrupted(tmp_path, interrupted_run):
    simulate(_cfg(), tmp_path / "full", progress=False)
    interrupted_run(_cfg(), tmp_path / "cut", 3)
    assert load_run(tmp_path / "cut").phi["tap"].max() == 3
    simulate(None, tmp_path / "cut", resume=True, progress=False)
    a, b = load_run(tmp_path / "full"), load_run(tmp_path / "cut")
    pd.testing.assert_frame_equal(a.phi, b.phi)
    pd.testing.assert_frame_equal(a.jumps, b.jumps)
    for f in range(a.n_frames):
        np.testing.assert_array_equal(a.positions(f), b.positions(f))
        np.testing.assert_array_equal(a.unwrapped(f), b.unwrapped(f))
    assert b.taps.tolist() == list(range(7))


def test_an_interrupt_inside_a_tap_loses_no_row_on_resume(tmp_path, monkeypatch):
    """The interrupt lands after do_tap advanced the state but before its row was added (a checkpoint of that
    state would lose the tap's phi.csv row); the resumed run must still equal the uninterrupted one, every tap
    present."""
    simulate(_cfg(), tmp_path / "full", progress=False)
    real = runmod.do_tap

    def advance_then_die(cfg, state):
        res = real(cfg, state)
        if state.tap == 4:
            raise KeyboardInterrupt
        return res

    monkeypatch.setattr(runmod, "do_tap", advance_then_die)
    with pytest.raises(KeyboardInterrupt):
        simulate(_cfg(), tmp_path / "cut", progress=False)
    monkeypatch.setattr(runmod, "do_tap", real)
    simulate(None, tmp_path / "cut", resume=True, progress=False)
    a, b = load_run(tmp_path / "full"), load_run(tmp_path / "cut")
    assert b.phi["tap"].tolist() == list(range(7))
    pd.testing.assert_frame_equal(a.phi, b.phi)
    for f in range(a.n_frames):
        np.testing.assert_array_equal(a.positions(f), b.positions(f))


def test_resume_cuts_outputs_written_after_the_checkpoint(tmp_path):
    out = simulate(_cfg(taps=4), tmp_path / "r", progress=False)
    ck = (out / "checkpoint.npz").read_bytes()
    simulate(None, out, resume=True, progress=False, taps=6)
    ref = load_run(out)
    (out / "checkpoint.npz").write_bytes(ck)  # as if killed after writing frames 5-6 only
    simulate(None, out, resume=True, progress=False)
    again = load_run(out)
    pd.testing.assert_frame_equal(ref.phi, again.phi)
    assert again.taps.tolist() == list(range(7))
    np.testing.assert_array_equal(ref.positions(6), again.positions(6))


def test_corrupted_checkpoint_is_a_clear_error(tmp_path):
    out = simulate(_cfg(taps=2), tmp_path / "r", progress=False)
    (out / "checkpoint.npz").write_bytes(b"not a checkpoint")
    with pytest.raises(SequenceError, match="checkpoint cannot be read"):
        simulate(None, out, resume=True, progress=False)


def test_existing_run_is_not_overwritten(tmp_path):
    simulate(_cfg(taps=1), tmp_path / "r", progress=False)
    with pytest.raises(ParameterError, match="already holds a run"):
        simulate(_cfg(taps=1), tmp_path / "r", progress=False)


def test_cli_simulate_and_randomwalk(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["simulate", "--n", "64", "--box", "8", "--taps", "5", "--eps", "0.05", "--seed", "2",
               "--out", str(out), "--no-progress"])
    assert rc == 0
    assert load_run(out).phi["tap"].max() == 5
    assert main(["randomwalk", str(out), "--walkers", "256"]) == 0
    msd = pd.read_csv(out / "randomwalk_msd.csv")
    assert {"tap", "phi", "msd_rw_D2", "msd_sim_D2"} <= set(msd.columns)
    assert msd["msd_rw_D2"].iloc[0] == 0 and (msd["msd_rw_D2"].iloc[1:] > 0).all()
    assert main(["simulate", "--n", "0", "--out", str(tmp_path / "bad")]) == 2
    assert "n = 0" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_cli_modules_import_only_the_standard_library():
    code = ("import sys, tapjump.simulation.simulator._cli, tapjump.validation.bench.sim; "
            "print(any(m in sys.modules for m in ('numpy', 'numba', 'pandas', 'dask', 'zarr')))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "False"


def test_sweep_runs_independent_tasks_and_summarizes(tmp_path):
    pytest.importorskip("dask.distributed")
    from tapjump.simulation.simulator.sweep import run_sweep
    cfgs = [SimConfig(n=48, box=8.0, taps=2, eps=e, seed=s) for e in (0.02, 0.05) for s in (0, 1)]
    df = run_sweep(cfgs, tmp_path / "sw", workers=2)
    assert len(df) == 4 and set(df["eps"]) == {0.02, 0.05}
    assert (tmp_path / "sw" / "summary.csv").exists()
    for c in cfgs:
        single = simulate(c, tmp_path / f"single_{c.eps}_{c.seed}", progress=False)
        row = df[(df["eps"] == c.eps) & (df["seed"] == c.seed)].iloc[0]
        assert row["phi_final"] == pytest.approx(load_run(single).phi["phi_bulk"].iloc[-1])


def test_jumps_by_region_uses_the_previous_taps_surface_and_slab():
    import pandas as pd

    from tapjump.simulation.simulator.run import Run
    from tapjump.simulation.simulator.tap import SimConfig

    phi = pd.DataFrame({"tap": [0, 1, 2, 3], "h_surface_R": [30.0, 29.0, 28.0, 27.0], "bulk_lo_R": 4.0})
    # before tap 2 the surface stood at 29 R (tap 1's row): 22.5 R is bulk, 23.9 R surface, 27.5 R its top layer
    jumps = pd.DataFrame({"tap": [1, 2, 2, 2, 3, 3, 3], "sphere": range(7),
                          "z_before": [2.0, 22.5, 23.9, 27.5, 3.5, 10.0, 10.0],
                          "d_D": [0.3, 0.3, 0.3, 0.3, 0.3, 0.3, 0.2], "dz_D": [-0.1, -0.1, -0.1, -0.1, -0.1, 0.1, -0.1]})
    run = Run(Path("."), {}, SimConfig(n=8, box=8.0), phi, jumps)
    t = run.jumps_by_region(bins=((1, 2), (3, 3))).set_index("taps")
    assert t.loc["1-2", ["floor", "near floor", "bulk", "surface", "top layer", "all"]].tolist() == [1, 0, 1, 2, 1, 4]
    # tap 3: one near the floor; the upward move and the 0.2 D move are no jumps
    assert t.loc["3-3", ["near floor", "all"]].tolist() == [1, 1]
    assert t.loc["all", "all"] == 5


def test_a_run_without_the_quarter_diameter_threshold_counts_its_own(tmp_path):
    """jump_thresholds_D without 0.25 D: phi.csv carries the columns asked for, and the run finishes."""
    cfg = SimConfig(n=64, box=8.0, taps=3, seed=2, jump_thresholds_D=(0.2, 0.35))
    simulate(cfg, tmp_path / "run", progress=True)
    phi = pd.read_csv(tmp_path / "run" / "phi.csv")
    assert {"jumps_020", "jumps_035"} <= set(phi.columns) and "jumps_025" not in phi.columns
    assert phi["tap"].tolist() == [0, 1, 2, 3]
