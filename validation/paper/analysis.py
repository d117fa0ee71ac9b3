"""Per-run analysis of ``tapjump paper``: one pass over a run's stored positions, cached.

:func:`analyse_run` reads the unwrapped positions of every stored frame once
and returns (lengths in D, taps as in ``phi.csv``):

* ``msd``: <|r(t) - r(0)|^2> over all spheres (D^2), t = 0 .. T (the
  paper's definition; ``msd_bulk``: over the spheres that start in the bulk
  slab, away from the floor and the free surface);
* ``dx``: per-tap x displacements (D) of the beads whose pre-tap centre lies
  in the bulk slab (``bulk_lo_R`` .. ``bulk_hi_R`` of the previous tap's row),
  for taps ``hist_taps``;
* ``n_large``, ``n_large_down``: per-tap net displacements above 0.25 D over
  every tap and sphere, and how many of them have dz < 0;
* ``traj``: the unwrapped centre (D) of the fig. 3 bead over taps
  0 .. ``trajectory_taps`` (the largest recorded jump in that range, bulk
  beads preferred) and its sphere, tap and displacement;
* ``jump_regions``: the jumps (>= 0.25 D, dz < 0) by where they start
  (:meth:`tapjump.simulation.simulator.run.Run.jumps_by_region`: floor, near floor, bulk,
  surface = the top 6 R, top layer = the top 2 R), in taps 1 .. ``early_taps``
  and after, ``falls``: how many of them drop by at least 0.25 D, and
  ``mostly_down``: how many move farther down than sideways (read from the
  jumps table each time, not cached);
* ``msd_rw``, ``alpha_D``, ``phi_max``: the random-walk model of
  :mod:`tapjump.simulation.simulator.randomwalk` fed with the run's Phi(t), alpha fitted to its
  mean displacement, seed = the run's seed.

Results are cached in ``DIR/analysis/<run>.npz`` with the parameters they
depend on; a changed parameter or a longer run recomputes them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from tapjump.conventions import JUMP_D
from tapjump.files import atomic_path
from tapjump.outputs import fingerprint

__all__ = ["analyse_run", "trajectory_bead", "ANALYSIS_VERSION"]

#: Bumped whenever what :func:`analyse_run` computes changes (invalidates the caches).
ANALYSIS_VERSION = 2


def trajectory_bead(run, max_tap: int) -> dict | None:
    """The bead drawn in fig. 3: the largest recorded jump (>= 0.25 D) in taps 1 .. ``max_tap``.

    Beads whose pre-tap centre is in the bulk slab are preferred.  Returns
    ``{"sphere", "tap", "d_D", "dz_D"}`` or None when the range holds no jump.
    """
    j = run.jumps
    j = j[(j["d_D"] >= JUMP_D) & (j["tap"] >= 1) & (j["tap"] <= max_tap)]
    if not len(j):
        return None
    phi = run.phi.set_index("tap")
    if "bulk_lo_R" in phi:
        lo = phi.loc[j["tap"] - 1, "bulk_lo_R"].to_numpy()
        hi = phi.loc[j["tap"] - 1, "bulk_hi_R"].to_numpy()
        inb = (j["z_before"].to_numpy() >= lo) & (j["z_before"].to_numpy() <= hi)
        if inb.any():
            j = j[inb]
    r = j.sort_values(["d_D", "tap", "sphere"], ascending=[False, True, True]).iloc[0]
    return {"sphere": int(r["sphere"]), "tap": int(r["tap"]), "d_D": float(r["d_D"]), "dz_D": float(r["dz_D"])}


def _key(cfg, run, bead) -> dict:
    return {"version": ANALYSIS_VERSION, "taps": int(cfg.taps), "hist_taps": list(cfg.hist_taps),
            "trajectory_taps": int(cfg.trajectory_taps), "walkers": int(cfg.walkers), "bead": bead,
            "created_utc": run.meta.get("created_utc"), "phi_rows": int(len(run.phi)),
            "files": fingerprint(run.path / "phi.csv") | fingerprint(run.path / "run.json")}


def _jump_regions(run, T: int, early: int) -> dict:
    """Jumps by starting region, early (taps 1..early) and late, and the falls >= 0.25 D among them."""
    E = max(1, min(early, T))
    bins = ((1, E), (E + 1, T)) if T > E else ((1, E),)
    t = run.jumps_by_region(threshold_D=JUMP_D, bins=bins).set_index("taps")
    regions = {str(k): {c: int(v) for c, v in row.items()} for k, row in t.iterrows() if k != "all"}
    j = run.jumps
    j = j[(j["tap"] >= 1) & (j["tap"] <= T) & (j["d_D"] >= JUMP_D) & (j["dz_D"] < 0)]
    horizontal = np.sqrt(np.maximum(j["d_D"].to_numpy(float) ** 2 - j["dz_D"].to_numpy(float) ** 2, 0.0))
    return {"jump_regions": regions, "falls": int((j["dz_D"] <= -JUMP_D).sum()),
            "mostly_down": int((-j["dz_D"].to_numpy(float) > horizontal).sum())}


def analyse_run(cfg, path, cache_dir=None) -> dict:
    """Analyse one finished run (see the module docstring), using the cache when it is current.

    Parameters
    ----------
    cfg : PaperConfig
        ``taps``, ``hist_taps``, ``trajectory_taps``, ``walkers``.
    path : path-like
        Run directory holding at least ``cfg.taps`` taps, every frame stored.
    cache_dir : path-like, optional
        Where ``<run>.npz`` is kept.

    Returns
    -------
    dict
        See the module docstring; also ``phi`` (T + 1,), ``mean_disp_D``
        (T + 1,), ``jumps_025`` (T + 1,) from ``phi.csv``.
    """
    from tapjump.errors import SequenceError
    from tapjump.simulation.simulator.randomwalk import fit_alpha, random_walk
    from tapjump.simulation.simulator.run import load_run

    path = Path(path)
    run = load_run(path)
    T = int(cfg.taps)
    phi = run.phi.sort_values("tap")
    phi = phi[phi["tap"] <= T]
    if not np.array_equal(phi["tap"].to_numpy(), np.arange(T + 1)):
        raise SequenceError(path / "phi.csv", f"holds {len(phi)} of the {T + 1} taps 0..{T}",
                            "finish the run first (rerun tapjump paper)")
    bead = trajectory_bead(run, cfg.trajectory_taps)
    key = _key(cfg, run, bead)
    cache = Path(cache_dir) / f"{path.name}.npz" if cache_dir is not None else None
    base = {"phi": phi["phi_bulk"].to_numpy(float), "mean_disp_D": phi["mean_disp_D"].to_numpy(float),
            "jumps_025": phi["jumps_025"].to_numpy(float), "seed": int(run.config.seed),
            "inhibit": bool(run.config.inhibit_jumps), "bead": bead, "run": path.name,
            **_jump_regions(run, T, int(cfg.early_taps))}
    if cache is not None and cache.exists():
        try:
            with np.load(cache, allow_pickle=False) as z:
                if json.loads(str(z["key"])) == json.loads(json.dumps(key)):
                    out = {k: z[k] for k in ("msd", "msd_bulk", "dx", "traj", "msd_rw")}
                    out.update(json.loads(str(z["scalars"])))
                    out.update(base)
                    return out
        except (OSError, ValueError, KeyError):
            pass  # recompute
    out = _pass(run, phi, T, cfg, bead)
    p = base["phi"]
    alpha = fit_alpha(p[1:], base["mean_disp_D"][1:])
    k = max(1, int(round(0.01 * T)))
    phi_max = float(p[-(k + 1):].mean())
    out["msd_rw"] = random_walk(p, alpha, walkers=int(cfg.walkers), seed=int(run.config.seed), phi_max=phi_max)
    out["alpha_D"] = float(alpha)
    out["phi_max"] = phi_max
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        scalars = {k: out[k] for k in ("n_large", "n_large_down", "alpha_D", "phi_max", "n_dx_taps")}
        with atomic_path(cache) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, key=np.array(json.dumps(key)), scalars=np.array(json.dumps(scalars)),
                         msd=out["msd"], msd_bulk=out["msd_bulk"], dx=out["dx"], traj=out["traj"], msd_rw=out["msd_rw"])
    out.update(base)
    return out


def _pass(run, phi: pd.DataFrame, T: int, cfg, bead) -> dict:
    from tapjump.errors import SequenceError

    g = run._group()
    taps = g["taps"][:]
    if taps.size < T + 1 or not np.array_equal(taps[:T + 1], np.arange(T + 1)):
        raise SequenceError(run.path / "positions.zarr", "does not store every tap 0..T",
                            "the paper's MSD needs save_every = 1")
    L = run.L
    block = max(1, int(g["positions"].chunks[0]))
    lo = phi["bulk_lo_R"].to_numpy(float) if "bulk_lo_R" in phi else np.full(T + 1, -np.inf)
    hi = phi["bulk_hi_R"].to_numpy(float) if "bulk_hi_R" in phi else np.full(T + 1, np.inf)
    h0, h1 = cfg.hist_taps
    msd = np.zeros(T + 1)
    msd_bulk = np.zeros(T + 1)
    bulk0 = None
    dx_parts = []
    n_large = n_large_down = 0
    nt = min(int(cfg.trajectory_taps), T) + 1
    traj = np.full((nt, 3), np.nan)
    r0 = prev = None
    for f0 in range(0, T + 1, block):
        f1 = min(T + 1, f0 + block)
        p = g["positions"][f0:f1]
        p[..., :2] += L * g["images"][f0:f1]
        p *= 0.5  # R -> D
        for f in range(f0, f1):
            cur = p[f - f0]
            if r0 is None:
                r0 = cur.copy()
                bulk0 = (2.0 * r0[:, 2] >= lo[0]) & (2.0 * r0[:, 2] <= hi[0])
            else:
                d = cur - prev
                dd = np.einsum("ij,ij->i", d, d)
                big = dd > JUMP_D ** 2
                n_large += int(big.sum())
                n_large_down += int((big & (d[:, 2] < 0)).sum())
                if h0 <= f <= h1:
                    zb = 2.0 * prev[:, 2]  # pre-tap height in R
                    inb = (zb >= lo[f - 1]) & (zb <= hi[f - 1])
                    dx_parts.append(d[inb, 0].copy())
            dr = cur - r0
            d2 = np.einsum("ij,ij->i", dr, dr)
            msd[f] = float(d2.mean())
            msd_bulk[f] = float(d2[bulk0].mean()) if bulk0.any() else np.nan
            if bead is not None and f < nt:
                traj[f] = cur[bead["sphere"]]
            prev = cur
    dx = np.concatenate(dx_parts) if dx_parts else np.zeros(0)
    return {"msd": msd, "msd_bulk": msd_bulk, "dx": dx, "n_large": n_large, "n_large_down": n_large_down, "traj": traj,
            "n_dx_taps": int(max(0, min(h1, T) - h0 + 1))}
