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
* the MSD readings of the beads that start in the bulk slab (D^2, t = 0 .. T):
  ``msd_bulk`` raw; ``msd_bulk_affine`` with the collective settling removed
  as an affine compaction, z(t) compared with z(0) h(t)/h(0) (h the free
  surface height ``h_surface_R``); ``msd_bulk_layer`` with each layer's mean
  displacement removed (layers of 2 R by the height at t = 0, every sphere of
  the layer in its mean); ``msd_bulk_lateral`` x and y only; ``disp_bulk``
  their mean per-tap |dr| (D); ``disp2_all``, ``disp2_bulk``: the mean
  per-tap |dr|^2 (D^2) of all beads and of these (a walk of uncorrelated
  steps would have MSD(t) = their sum over taps 1..t);
* ``msd_rw``, ``alpha_D``, ``phi_max``: the random-walk model of
  :mod:`tapjump.simulation.simulator.randomwalk` fed with the run's Phi(t), alpha fitted to its
  mean displacement (``mean_disp_D``), seed = the run's seed; ``msd_rw_bulk``,
  ``msd_rw_bulk_lateral``, ``alpha_bulk_D``: the same walk (same seed) with
  alpha fitted to ``disp_bulk``, its 3D and lateral MSD;
* ``jumps_by_definition``: per-tap counts (t = 0 .. T) of every definition of
  :mod:`tapjump.jumpdefs` (read from the jumps table each time, not cached).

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

#: Layer thickness (R) of the per-layer settling removal.
LAYER_R = 2.0

#: The arrays of :func:`analyse_run` kept in its cache.
_ARRAYS = ("msd", "msd_bulk", "msd_bulk_affine", "msd_bulk_layer", "msd_bulk_lateral", "disp_bulk", "disp2_all",
           "disp2_bulk", "dx", "traj",
           "msd_rw", "msd_rw_bulk", "msd_rw_bulk_lateral")

#: Bumped whenever what :func:`analyse_run` computes changes (invalidates the caches).
ANALYSIS_VERSION = 4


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


def _jumps_by_definition(run, T: int) -> dict:
    from tapjump.jumpdefs import classify, count_per_tap

    phi = run.phi[run.phi["tap"] <= T]
    return {k: v.astype(float) for k, v in count_per_tap(classify(run.jumps, phi), T).items()}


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
            "jumps_by_definition": _jumps_by_definition(run, T),
            **_jump_regions(run, T, int(cfg.early_taps))}
    if cache is not None and cache.exists():
        try:
            with np.load(cache, allow_pickle=False) as z:
                if json.loads(str(z["key"])) == json.loads(json.dumps(key)):
                    out = {k: z[k] for k in _ARRAYS}
                    out.update(json.loads(str(z["scalars"])))
                    out.update(base)
                    return out
        except (OSError, ValueError, KeyError):
            pass  # recompute
    out = _pass(run, phi, T, cfg, bead)
    p = base["phi"]
    alpha = fit_alpha(p[1:], base["mean_disp_D"][1:])
    alpha_bulk = fit_alpha(p[1:], out["disp_bulk"][1:]) if np.isfinite(out["disp_bulk"][1:]).all() else np.nan
    k = max(1, int(round(0.01 * T)))
    phi_max = float(p[-(k + 1):].mean())
    # the walk is linear in alpha: one walk with alpha = 1, scaled by alpha^2 for each fit
    unit, unit_lat = random_walk(p, 1.0, walkers=int(cfg.walkers), seed=int(run.config.seed), phi_max=phi_max,
                                 lateral=True)
    out["msd_rw"] = alpha ** 2 * unit
    out["msd_rw_bulk"] = alpha_bulk ** 2 * unit
    out["msd_rw_bulk_lateral"] = alpha_bulk ** 2 * unit_lat
    out["alpha_D"] = float(alpha)
    out["alpha_bulk_D"] = float(alpha_bulk)
    out["phi_max"] = phi_max
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        scalars = {k: out[k] for k in ("n_large", "n_large_down", "alpha_D", "alpha_bulk_D", "phi_max",
                                       "n_dx_taps")}
        with atomic_path(cache) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, key=np.array(json.dumps(key)), scalars=np.array(json.dumps(scalars)),
                         **{k: out[k] for k in _ARRAYS})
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
    hs = phi["h_surface_R"].to_numpy(float) if "h_surface_R" in phi else np.full(T + 1, np.nan)
    msd = np.zeros(T + 1)
    readings = {k: np.full(T + 1, np.nan) for k in ("msd_bulk", "msd_bulk_affine", "msd_bulk_layer",
                                                    "msd_bulk_lateral", "disp_bulk", "disp2_all", "disp2_bulk")}
    bulk0 = layer0 = None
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
                layer0 = np.floor(2.0 * r0[:, 2] / LAYER_R).astype(np.int64)
                n_layer = np.bincount(layer0)
            else:
                d = cur - prev
                dd = np.einsum("ij,ij->i", d, d)
                readings["disp2_all"][f] = float(dd.mean())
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
            if bulk0.any():
                b = dr[bulk0]
                readings["msd_bulk"][f] = float(d2[bulk0].mean())
                lat = b[:, 0] ** 2 + b[:, 1] ** 2
                readings["msd_bulk_lateral"][f] = float(lat.mean())
                # affine settling: z -> z h(t)/h(0) (z from the floor, D)
                dz_aff = cur[bulk0, 2] - r0[bulk0, 2] * (hs[f] / hs[0])
                readings["msd_bulk_affine"][f] = float((lat + dz_aff ** 2).mean())
                # each layer's mean displacement (every sphere of the layer)
                mean_l = np.stack([np.bincount(layer0, weights=dr[:, c], minlength=n_layer.size)
                                   for c in range(3)], axis=1) / np.maximum(n_layer, 1)[:, None]
                rel = b - mean_l[layer0[bulk0]]
                readings["msd_bulk_layer"][f] = float(np.einsum("ij,ij->i", rel, rel).mean())
                if prev is not None:
                    step = cur[bulk0] - prev[bulk0]
                    s2 = np.einsum("ij,ij->i", step, step)
                    readings["disp_bulk"][f] = float(np.sqrt(s2).mean())
                    readings["disp2_bulk"][f] = float(s2.mean())
                else:
                    readings["disp_bulk"][f] = readings["disp2_bulk"][f] = readings["disp2_all"][f] = 0.0
            if bead is not None and f < nt:
                traj[f] = cur[bead["sphere"]]
            prev = cur
    dx = np.concatenate(dx_parts) if dx_parts else np.zeros(0)
    return {"msd": msd, **readings, "dx": dx, "n_large": n_large, "n_large_down": n_large_down, "traj": traj,
            "n_dx_taps": int(max(0, min(h1, T) - h0 + 1))}
