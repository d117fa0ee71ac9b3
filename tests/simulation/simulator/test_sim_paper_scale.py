"""Paper-scale stability (N = 4096, 32R floor): slow, run with ``-m slow``."""

import numpy as np
import pytest

from tapjump.simulation.simulator import _kernels as K
from tapjump.simulation.simulator.tap import SimConfig, cell_columns, do_tap, initial_packing


@pytest.mark.slow
def test_paper_scale_taps_are_stable():
    cfg = SimConfig(n=4096, box=32.0, eps=0.05, seed=0)
    state, info = initial_packing(cfg)
    assert not info["capped"]
    capped = 0
    for _ in range(40):
        r = do_tap(cfg, state)
        capped += r.row["capped"]
        assert r.row["min_gap_R"] >= -2e-9
        assert r.row["min_z_R"] >= 0.0
        assert 0.5 < r.row["phi_bulk"] < 0.645
    assert capped == 0
    assert K.unsupported(state.pos, cfg.box, cell_columns(cfg)) == 0
    assert np.all((state.pos[:, :2] >= 0) & (state.pos[:, :2] < cfg.box))
