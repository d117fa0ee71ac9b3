"""The rolling-speed option (SimConfig.roll): constant (default) vs proportional to |v*|."""

import json
import math

import numpy as np
import pytest

from tapjump.errors import ParameterError
from tapjump.simulation.simulator import _kernels as K
from tapjump.simulation.simulator.run import load_run, simulate
from tapjump.simulation.simulator.tap import SimConfig, cell_columns, do_tap, initial_packing, redeposit
from tapjump.cli import main


def _settled(cfg, state):
    gap, zgap = K.min_gap(state.pos, cfg.box, cell_columns(cfg))
    assert gap >= -2e-9, gap  # no pair closer than 2R (1 - 1e-9)
    assert zgap >= 0.0  # no centre below z = R
    assert K.unsupported(state.pos, cfg.box, cell_columns(cfg)) == 0  # every sphere supported


@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_proportional_rolling_settles_and_differs_from_constant(noise):
    out = {}
    for roll in ("constant", "proportional"):
        cfg = SimConfig(n=160, box=8.0, seed=3, eps=0.05, noise=noise, roll=roll)
        state, info = initial_packing(cfg)
        assert not info["capped"]
        _settled(cfg, state)
        rows = []
        for _ in range(4):
            r = do_tap(cfg, state)
            assert not r.row["capped"] and r.row["unsupported"] == 0
            _settled(cfg, state)
            rows.append(r.row)
        out[roll] = (state.pos.copy(), rows)
    assert not np.array_equal(out["constant"][0], out["proportional"][0])
    assert [r["sweeps"] for r in out["constant"][1]] != [r["sweeps"] for r in out["proportional"][1]]


def test_proportional_rolling_moves_by_step_times_sin_of_the_slope():
    # a sphere on one floor sphere, 30 degrees off its top: one sweep (max_sweeps 1) moves it by
    # s |v*| = s sin(30 deg) with the proportional rule, by s with the constant one (before any snap)
    a = math.radians(30.0)
    pos0 = np.array([[4.0, 4.0, 1.0], [4.0 + 2.0 * math.sin(a), 4.0, 1.0 + 2.0 * math.cos(a)]])
    moved = {}
    for roll, code in K.ROLL_CODES.items():
        p = pos0.copy()
        n = len(p)
        K.settle(p, np.zeros((n, 2), np.int32), 12.0, 3, 0.02, 0.0, np.uint64(0), 0, 1,
                 np.ones(n, np.uint8), np.zeros(n, np.uint8), p.copy(), np.full(n, np.inf), False, 0.0, code)
        moved[roll] = np.linalg.norm(p[1] - pos0[1])
        assert math.dist(p[0], p[1]) == pytest.approx(2.0, abs=1e-12)  # still on the sphere
    assert moved["constant"] == pytest.approx(0.02, rel=1e-3)
    assert moved["proportional"] == pytest.approx(0.02 * math.sin(a), rel=1e-3)


def test_free_fall_is_the_same_under_both_rules():
    for roll in ("constant", "proportional"):
        p, _, info = redeposit(np.array([[3.0, 4.0, 9.3]]), 8.0, roll=roll)
        np.testing.assert_allclose(p, [[3.0, 4.0, 1.0]])
        assert info["sweeps"] == math.ceil(8.3 / 0.02) + 1


def test_the_default_is_constant_and_old_configs_load_as_constant():
    assert SimConfig().roll == "constant"
    d = SimConfig().to_dict()
    assert d["roll"] == "constant"
    d.pop("roll")
    assert SimConfig.from_dict(d).roll == "constant"
    # the default call of the kernel is the constant rule
    gas, ok = K.random_gas(120, 8.0, 30.0, np.uint64(2))
    assert ok
    res = []
    for extra in ((), (K.ROLL_CONSTANT,)):
        p = gas.copy()
        n = len(p)
        r = K.settle(p, np.zeros((n, 2), np.int32), 8.0, 3, 0.02, 0.01, np.uint64(2), 0, 10 ** 6,
                     np.ones(n, np.uint8), np.zeros(n, np.uint8), p.copy(), np.full(n, np.inf), False, 0.0,
                     *extra)
        res.append((p, r))
    np.testing.assert_array_equal(res[0][0], res[1][0])
    assert res[0][1] == res[1][1]


@pytest.mark.parametrize("bad", ["Proportional", "linear", "", 1, None])
def test_bad_roll_is_a_clear_error_before_work(bad):
    with pytest.raises(ParameterError, match="roll = .*'constant', 'proportional'"):
        SimConfig(roll=bad).validate()
    with pytest.raises(ParameterError, match="roll"):
        initial_packing(SimConfig(n=64, box=8.0, roll=bad))


def test_run_json_records_roll_and_an_old_run_without_it_resumes_as_constant(tmp_path, interrupted_run):
    cfg = SimConfig(n=96, box=8.0, taps=4, eps=0.08, seed=4, checkpoint_every=2)
    simulate(cfg, tmp_path / "full", progress=False)
    assert json.loads((tmp_path / "full" / "run.json").read_text())["config"]["roll"] == "constant"
    # an old run: stopped at tap 2, run.json and checkpoint written before the option existed
    interrupted_run(cfg, tmp_path / "old", 2)
    meta = json.loads((tmp_path / "old" / "run.json").read_text())
    meta["config"].pop("roll")
    (tmp_path / "old" / "run.json").write_text(json.dumps(meta))
    ck = dict(np.load(tmp_path / "old" / "checkpoint.npz"))
    saved = json.loads(str(ck["config"]))
    saved.pop("roll")
    ck["config"] = np.array(json.dumps(saved, sort_keys=True))
    np.savez(tmp_path / "old" / "checkpoint.npz", **ck)
    assert load_run(tmp_path / "old").config.roll == "constant"
    simulate(None, tmp_path / "old", resume=True, progress=False)
    a, b = load_run(tmp_path / "full"), load_run(tmp_path / "old")
    import pandas as pd
    pd.testing.assert_frame_equal(a.phi, b.phi)
    np.testing.assert_array_equal(a.positions(a.n_frames - 1), b.positions(b.n_frames - 1))


def test_cli_roll_flag(tmp_path, capsys):
    out = tmp_path / "prop"
    assert main(["simulate", "--n", "64", "--box", "8", "--taps", "2", "--seed", "2", "--roll", "proportional",
                 "--out", str(out), "--no-progress"]) == 0
    assert load_run(out).config.roll == "proportional"
    assert json.loads((out / "run.json").read_text())["config"]["roll"] == "proportional"
    with pytest.raises(SystemExit) as e:
        main(["simulate", "--n", "64", "--roll", "fast", "--out", str(tmp_path / "bad")])
    assert e.value.code == 2
    assert "--roll" in capsys.readouterr().err and not (tmp_path / "bad").exists()
