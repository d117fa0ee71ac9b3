"""The parameters of ``tapjump paper`` and the state of its run directories."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tapjump.config import Config
from tapjump.errors import ParameterError, SequenceError
from tapjump.simulation.simulator.tap import SimConfig

__all__ = ["PaperConfig", "MODES", "run_dir", "run_status"]

#: Simulation modes: the PRL's model as is, and with its jump inhibition.
MODES = ("jumps", "inhibit")


@dataclass
class PaperConfig(Config):
    """Every parameter of ``tapjump paper`` (saved as ``DIR/paper.json``).

    Parameters
    ----------
    n : int
        Spheres per simulation (paper: 4096).
    box : float
        Floor side L, in R (paper: 32).
    taps : int
        Taps per simulation (paper: 10^4).
    eps : float
        Dilation parameter (paper: 0.05).
    seeds : int
        Runs per mode, seeds 0 .. seeds - 1 (at least 1; the standard errors
        need 2).
    walkers : int
        Walkers of the random-walk model (paper: 4096).
    final_fraction : float
        The final Phi of a run is its mean over the last ``final_fraction``
        of the taps (paper: taps 9900-10000, 0.01).
    hist_taps : tuple of 2 int
        Taps (inclusive) whose per-tap x displacements of bulk beads build the
        simulated histogram (fig. 2).
    trajectory_taps : int
        The bead of fig. 3 jumps within the first ``trajectory_taps`` taps,
        and its trajectory is drawn over them (paper: 100).
    early_taps : int
        "The first taps" of the paper's jump statement (250).
    render_preset : str
        Renderer preset for the imaged segment.
    render_taps : int
        Images in the segment (the jump's tap in the middle).
    render_container_D : float
        Container diameter of the imaged segment, in D.
    render_height_D : float
        Height of the imaged slab around the jump, in D.
    render_search_taps : int
        The segment's jump is looked for among taps 2 .. this.
    compaction_seeds : int
        Paired runs per mode for the early-compaction table: seeds 0 ..
        ``compaction_seeds`` - 1.  Seeds below ``seeds`` are the full runs (their
        first ``compaction_taps`` taps); the others run ``compaction_taps`` taps
        only.  The inhibited run of a seed starts from the same initial
        packing as its run with jumps.
    compaction_taps : int
        Length of the early-compaction runs (paper: the first 1000 taps).
    compaction_at : tuple of int
        Taps of the early-compaction table.
    compaction_window : int
        Phi "at tap t" is the mean of ``phi_bulk`` over taps t - w + 1 .. t
        (w clipped to t), which averages the per-tap fluctuation.
    quick : bool
        The small CI version (see :meth:`quick_config`).
    """

    _what = "paper parameters"
    _tuple_fields = ("hist_taps", "compaction_at")


    n: int = 4096
    box: float = 32.0
    taps: int = 10000
    eps: float = 0.05
    seeds: int = 3
    walkers: int = 4096
    final_fraction: float = 0.01
    hist_taps: tuple = (1, 250)
    trajectory_taps: int = 100
    early_taps: int = 250
    render_preset: str = "realistic"
    render_taps: int = 5
    render_container_D: float = 7.0
    render_height_D: float = 4.0
    render_search_taps: int = 250
    compaction_seeds: int = 8
    compaction_taps: int = 1000
    compaction_at: tuple = (50, 100, 250, 1000)
    compaction_window: int = 10
    quick: bool = False

    @classmethod
    def quick_config(cls, **overrides) -> "PaperConfig":
        """The CI-sized version: N = 256 on an 8 R floor (same pile height), 40 taps, 2 seeds (3 of 20 taps paired)."""
        kw = dict(n=256, box=8.0, taps=40, seeds=2, walkers=512, hist_taps=(1, 40), trajectory_taps=40,
                  early_taps=10, render_taps=3, render_container_D=3.5, render_height_D=3.0,
                  render_search_taps=40, compaction_seeds=3, compaction_taps=20, compaction_at=(5, 10, 20),
                  compaction_window=3, quick=True)
        kw.update(overrides)
        return cls(**kw)

    def validate(self) -> None:
        """Raise :class:`~tapjump.errors.ParameterError` for values that cannot work."""
        if not isinstance(self.seeds, (int, np.integer)) or self.seeds < 1:
            raise ParameterError(f"seeds = {self.seeds!r}: need at least 1 run per mode; give e.g. --seeds 3")
        if self.taps < 2:
            raise ParameterError(f"taps = {self.taps}: need at least 2 taps")
        if not (0 < self.final_fraction <= 1):
            raise ParameterError(f"final_fraction = {self.final_fraction}: must be in (0, 1]")
        a, b = self.hist_taps
        if not (1 <= a <= b <= self.taps):
            raise ParameterError(f"hist_taps = {self.hist_taps}: need 1 <= first <= last <= taps = {self.taps}")
        if self.render_taps < 2:
            raise ParameterError(f"render_taps = {self.render_taps}: need at least 2 images")
        if self.walkers < 1:
            raise ParameterError(f"walkers = {self.walkers}: must be >= 1")
        for name in ("render_container_D", "render_height_D"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"{name} = {getattr(self, name)}: must be > 0")
        if not isinstance(self.compaction_seeds, (int, np.integer)) or self.compaction_seeds < 1:
            raise ParameterError(f"compaction_seeds = {self.compaction_seeds!r}: need at least 1 paired run; "
                                 "give e.g. --compaction-seeds 8")
        if not (1 <= self.compaction_taps <= self.taps):
            raise ParameterError(f"compaction_taps = {self.compaction_taps}: need 1 <= compaction_taps <= taps = "
                                 f"{self.taps}")
        at = tuple(self.compaction_at)
        if not at or any(not (1 <= int(t) <= self.compaction_taps) for t in at):
            raise ParameterError(f"compaction_at = {at}: need taps in 1 .. compaction_taps = {self.compaction_taps}")
        if self.compaction_window < 1:
            raise ParameterError(f"compaction_window = {self.compaction_window}: must be >= 1 tap")
        for mode in MODES:
            self.sim_config(mode, 0).validate()

    @property
    def all_seeds(self) -> int:
        """Seeds simulated per mode: the full runs and the early-compaction runs."""
        return max(int(self.seeds), int(self.compaction_seeds))

    def run_taps(self, seed: int) -> int:
        """Taps of run ``seed``: ``taps`` for the full runs, ``compaction_taps`` for the others."""
        return int(self.taps) if int(seed) < int(self.seeds) else int(self.compaction_taps)

    def sim_config(self, mode: str, seed: int):
        """The :class:`~tapjump.simulation.simulator.tap.SimConfig` of run ``mode``, ``seed`` (other parameters: defaults)."""
        if mode not in MODES:
            raise ParameterError(f"mode = {mode!r}: one of {MODES}")
        return SimConfig(n=int(self.n), box=float(self.box), taps=self.run_taps(seed), eps=float(self.eps),
                         seed=int(seed), inhibit_jumps=(mode == "inhibit"))



# ---------------------------------------------------------------------------------------------- statistics


def run_dir(out, mode: str, seed: int) -> Path:
    """``DIR/runs/<mode>_seed<k>``."""
    return Path(out) / "runs" / f"{mode}_seed{int(seed)}"


def _checkpoint_tap(path: Path) -> int:
    with np.load(path / "checkpoint.npz", allow_pickle=False) as z:
        return int(z["tap"])


def run_status(path, sim_cfg) -> tuple[str, int]:
    """State of one run directory against the configuration it should hold.

    Parameters
    ----------
    path : path-like
        Run directory.
    sim_cfg : SimConfig
        What the run must have been started with.

    Returns
    -------
    (status, taps_done) : tuple
        ``"missing"`` (nothing there), ``"partial"`` (a checkpoint before the
        last tap) or ``"done"``.

    Raises
    ------
    ParameterError
        The directory holds a run with other parameters.
    """
    path = Path(path)
    if not (path / "run.json").exists():
        if path.exists() and any(path.iterdir()):
            raise ParameterError(f"{path}: holds files but no run.json; move it away so the run can start")
        return "missing", 0
    try:
        saved = SimConfig.from_dict(json.loads((path / "run.json").read_text())["config"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SequenceError(path / "run.json", f"cannot read the run parameters ({exc})",
                            "delete the run directory so it is simulated again") from None
    want = dataclasses.replace(sim_cfg, taps=saved.taps)
    if saved != want:
        diff = {k: (v, getattr(sim_cfg, k)) for k, v in saved.to_dict().items()
                if k != "taps" and v != sim_cfg.to_dict()[k]}
        raise ParameterError(f"{path}: holds a run with other parameters (saved, wanted: {diff}); "
                             "use another --out or move the run away")
    if not (path / "checkpoint.npz").exists():
        return "partial", 0
    try:
        tap = _checkpoint_tap(path)
    except (OSError, ValueError, KeyError) as exc:
        raise SequenceError(path / "checkpoint.npz", f"the checkpoint cannot be read ({exc})",
                            "delete the run directory so it is simulated again") from None
    return ("done" if tap >= sim_cfg.taps else "partial"), tap
