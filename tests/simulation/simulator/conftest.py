"""Simulation test helpers."""

from __future__ import annotations

import pytest


@pytest.fixture
def interrupted_run(monkeypatch):
    """``run(cfg, out, at_tap)``: simulate into ``out`` as if Ctrl-C came before tap ``at_tap`` (checkpoints kept)."""
    import tapjump.simulation.simulator.run as runmod

    def run(cfg, out, at_tap):
        real = runmod.do_tap

        def stop(c, state):
            if state.tap == at_tap:
                raise KeyboardInterrupt
            return real(c, state)

        monkeypatch.setattr(runmod, "do_tap", stop)
        try:
            with pytest.raises(KeyboardInterrupt):
                runmod.simulate(cfg, out, progress=False)
        finally:
            monkeypatch.setattr(runmod, "do_tap", real)

    return run
