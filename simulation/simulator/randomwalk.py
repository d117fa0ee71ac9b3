"""The PRL's modified 3D random walk of cage motion, fed with a simulated Phi(t).

Each of W walkers takes one step per tap t = 1..T:

* length d(t) = alpha (1/Phi(t) - 1)^(1/3), the same for every walker;
* azimuth theta(t) uniform in [0, 2 pi);
* polar angle phi(t) = pi - phi(t-1) + eta(t), eta Gaussian with mean 0 and
  **variance** sigma^2(t) = pi (Phi_max - Phi(t)) / (Phi_max - Phi_0) (clipped
  at 0 where Phi(t) > Phi_max), folded back into [0, pi] after each step;
  phi(0) isotropic (cos phi(0) uniform in [-1, 1]);
* displacement d (sin phi cos theta, sin phi sin theta, cos phi).

Phi is the run's ``phi_bulk``; Phi_0 = Phi(0) and Phi_max the mean of Phi over
the last 1% of the taps (t in [9900, 10000] for 10^4 taps, as in the PRL).
alpha is fitted so that the walk's mean displacement per tap equals the
simulation's (``mean_disp_D`` of phi.csv, averaged over taps 1..T):
alpha = <d_sim>_t / <(1/Phi - 1)^(1/3)>_t.  Lengths in D.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from tapjump.errors import ParameterError

from .run import Run, load_run

__all__ = ["random_walk", "fit_alpha", "random_walk_from_run", "msd_from_run"]


def fit_alpha(phi: np.ndarray, mean_disp: np.ndarray) -> float:
    """alpha (D) such that the walk's mean step equals the simulated mean displacement.

    Parameters
    ----------
    phi : ndarray
        Phi(t) for t = 1..T.
    mean_disp : ndarray, D
        Simulated mean per-tap displacement for t = 1..T.
    """
    g = (1.0 / np.asarray(phi, float) - 1.0) ** (1.0 / 3.0)
    return float(np.mean(mean_disp) / np.mean(g))


def random_walk(phi: np.ndarray, alpha: float, *, walkers: int = 4096, seed: int = 0,
                phi_max: float | None = None, return_paths: bool = False, lateral: bool = False):
    """Run the modified random walk.

    Parameters
    ----------
    phi : ndarray, shape (T + 1,)
        Packing fraction Phi(t) for t = 0..T (t = 0 the initial packing).
    alpha : float, D
        Step prefactor.
    walkers : int
        Number of walkers.
    seed : int
        Seed of numpy's default generator.
    phi_max : float, optional
        Default: mean of Phi over the last 1% of taps (at least one).
    return_paths : bool
        Also return the positions (T + 1, walkers, 3).
    lateral : bool
        Also return the lateral MSD <(x(t) - x(0))^2 + (y(t) - y(0))^2>.

    Returns
    -------
    msd : ndarray, shape (T + 1,), D^2
        <|r(t) - r(0)|^2> over walkers.
    msd_lateral : ndarray, shape (T + 1,), D^2, optional
        With ``lateral``.
    paths : ndarray, optional
        With ``return_paths`` (last).

    Notes
    -----
    The walk is linear in alpha: the same seed with alpha' gives paths scaled
    by alpha'/alpha, so one walk with alpha = 1 serves every alpha (MSD times
    alpha^2).
    """
    phi = np.asarray(phi, dtype=float)
    if phi.ndim != 1 or phi.size < 2:
        raise ParameterError("phi: need Phi(t) for at least t = 0 and 1; give a run with taps >= 1")
    if walkers <= 0:
        raise ParameterError(f"walkers = {walkers}: must be a positive integer")
    if not np.all((phi > 0) & (phi < 1)):
        raise ParameterError("phi: packing fractions must lie in (0, 1)")
    T = phi.size - 1
    phi0 = phi[0]
    if phi_max is None:
        k = max(1, int(round(0.01 * T)))
        phi_max = float(phi[-(k + 1):].mean())
    span = phi_max - phi0
    rng = np.random.default_rng(seed)
    pol = np.arccos(rng.uniform(-1.0, 1.0, walkers))
    r = np.zeros((walkers, 3))
    msd = np.zeros(T + 1)
    msd_lat = np.zeros(T + 1)
    paths = np.zeros((T + 1, walkers, 3)) if return_paths else None
    for t in range(1, T + 1):
        var = np.pi * (phi_max - phi[t]) / span if span != 0 else 0.0
        var = max(var, 0.0)
        eta = rng.normal(0.0, np.sqrt(var), walkers) if var > 0 else np.zeros(walkers)
        pol = np.pi - pol + eta
        theta = rng.uniform(0.0, 2.0 * np.pi, walkers)
        d = alpha * (1.0 / phi[t] - 1.0) ** (1.0 / 3.0)
        sp = np.sin(pol)
        r[:, 0] += d * sp * np.cos(theta)
        r[:, 1] += d * sp * np.sin(theta)
        r[:, 2] += d * np.cos(pol)
        pol = np.mod(pol, 2.0 * np.pi)
        pol = np.where(pol > np.pi, 2.0 * np.pi - pol, pol)
        msd[t] = np.mean((r ** 2).sum(axis=1))
        if lateral:
            msd_lat[t] = np.mean(r[:, 0] ** 2 + r[:, 1] ** 2)
        if return_paths:
            paths[t] = r
    out = (msd,) + ((msd_lat,) if lateral else ()) + ((paths,) if return_paths else ())
    return out if len(out) > 1 else msd


def msd_from_run(run, stride: int = 1) -> pd.DataFrame:
    """Simulated MSD <|r(t) - r(0)|^2> (D^2) from a run's stored frames (unwrapped).

    Parameters
    ----------
    run : Run or path-like
        A run directory or :func:`tapjump.simulation.simulator.run.load_run` result.
    stride : int
        Use every ``stride``-th stored frame.
    """
    if not isinstance(run, Run):
        run = load_run(run)
    g = run._group()
    taps = g["taps"][:]
    L = run.L
    block = max(1, int(g["positions"].chunks[0]))
    r0 = None
    rows = []
    for f0 in range(0, taps.size, block):
        f1 = min(taps.size, f0 + block)
        p = g["positions"][f0:f1]
        p[..., :2] += L * g["images"][f0:f1]
        if r0 is None:
            r0 = p[0].copy()
        for f in range(f0, f1):
            if f % stride == 0:
                dr = (p[f - f0] - r0) / 2.0
                rows.append((int(taps[f]), float(np.mean((dr ** 2).sum(axis=1)))))
    return pd.DataFrame(rows, columns=["tap", "msd_sim_D2"])


def random_walk_from_run(path, *, walkers: int = 4096, seed: int = 0,
                         alpha_D: float | None = None, with_sim: bool = True) -> pd.DataFrame:
    """Random walk fed with the Phi(t) of the run in ``path``.

    Returns
    -------
    DataFrame
        ``tap, phi, msd_rw_D2`` (and ``msd_sim_D2`` where the run stored every
        frame); ``attrs``: alpha_D, alpha_fit, phi0, phi_max.
    """
    run = load_run(path)
    phi = run.phi.sort_values("tap")
    if phi["tap"].iloc[0] != 0 or not np.array_equal(phi["tap"].to_numpy(), np.arange(len(phi))):
        raise ParameterError(f"{path}: phi.csv must hold every tap from 0; the run looks incomplete")
    p = phi["phi_bulk"].to_numpy()
    if alpha_D is None:
        alpha_D = fit_alpha(p[1:], phi["mean_disp_D"].to_numpy()[1:])
        how = "alpha = <mean_disp_D>_t / <(1/Phi - 1)^(1/3)>_t over taps 1..T"
    else:
        how = "given"
    T = p.size - 1
    k = max(1, int(round(0.01 * T)))
    phi_max = float(p[-(k + 1):].mean())
    msd = random_walk(p, alpha_D, walkers=walkers, seed=seed, phi_max=phi_max)
    df = pd.DataFrame({"tap": np.arange(T + 1), "phi": p, "msd_rw_D2": msd})
    if with_sim and run.config.save_every == 1 and run.n_frames == T + 1:
        df = df.merge(msd_from_run(run), on="tap", how="left")
    df.attrs.update({"alpha_D": alpha_D, "alpha_fit": how, "phi0": float(p[0]), "phi_max": phi_max})
    return df
