"""Numerical stability stress sweep of the tracker and the simulator (error or failure mode per case; table and plot).

Each case builds an extreme input, runs one stage on it and records what came
out: the centre error against the renderer's exact truth (and the Cramer-Rao
bound of the case), recall and precision, or the simulator's invariants, the
warnings raised, and the failure mode if there was one.  Tracker cases render
one stack with :func:`tapjump.simulation.render.render_image` and locate it with
:func:`tapjump.tracking.locate.locate_stack` (a cold tap, the PSF given, as
:func:`tapjump.tracking.track` does per tap); cases about what the user hands to the
command (a bead too small, an empty stack) go through :func:`tapjump.tracking.track`
on a written sequence.  Simulator cases run :func:`tapjump.simulation.simulator.tap.do_tap`.

Status of a case (``status`` column):

``ok``
    Ran, every number finite, accurate (recall and precision >= 0.9 and
    centre RMSE <= ``accuracy_tol_D``; simulator: invariants held).
``warned``
    Accuracy lost, and the stage said so with a warning (graceful; numpy's
    floating-point RuntimeWarnings do not count, they are listed apart).
``refused``
    A clear :class:`tapjump.errors.TapjumpError` (graceful for inputs the
    stage cannot handle).
``silent``
    Accuracy lost with no warning: a weakness to report.
``nan``
    NaN or infinite values in the output.
``crash``
    Any other exception.

``tapjump bench stress --out DIR`` writes ``stress.csv``, ``stress.md``,
``stress.png`` and ``stress.json`` (the :class:`StressConfig`); ``--quick``
runs a reduced sweep (also the one the tests run, see
``tests/validation/bench/test_stress.py``).
"""

from __future__ import annotations

import argparse
import json
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from tapjump.config import Config
from tapjump.conventions import DIAMETER_UM

__all__ = ["StressConfig", "Case", "cases", "run_case", "run_sweep", "write_outputs", "add_arguments",
           "run", "STATUSES"]

#: Status values, from graceful to not.
STATUSES = ("ok", "warned", "refused", "silent", "nan", "crash")

#: Columns of the sweep table.
COLUMNS = ["group", "case", "param", "value", "status", "rmse_um", "rmse_D", "crb_um", "rmse_over_crb", "recall",
           "precision", "sigma_ratio", "n_truth", "n_found", "n_warnings", "warnings", "failure", "detail", "seconds"]


@dataclass
class StressConfig(Config):
    """Parameters of a stress sweep (saved as ``stress.json`` beside the table).

    Attributes
    ----------
    quick : bool
        The reduced sweep (CI): fewer values per axis, small simulator runs.
    accuracy_tol_D : float
        Largest 3D centre RMSE, in bead diameters, still counted accurate
        (docs/tracking.md: per-tap errors must stay well below 0.001 D to see the cage).
    min_recall : float
        Smallest recall (and precision) still counted accurate.
    long_run_taps : int
        Taps of the long small-N simulator run (1e5 in the full sweep).
    crb : bool
        Compute the Cramer-Rao bound of every tracker case.
    only : str or None
        Run only the cases whose name contains this text.
    seed : int
        Seed of the noise and of the jitter of the scenes.
    """

    _what = "stress parameters"

    quick: bool = False
    accuracy_tol_D: float = 0.001
    min_recall: float = 0.9
    long_run_taps: int = 100_000
    crb: bool = True
    only: str | None = None
    seed: int = 0



@dataclass
class Case:
    """One stress case: ``fn(config) -> dict`` of measurements (see :func:`run_case`)."""

    group: str
    name: str
    param: str
    value: object
    fn: object
    quick: bool = True          # part of the quick sweep
    expect: str = "ok"          # what a graceful outcome is ("ok", or "refused" for impossible inputs)
    note: str = ""
    kwargs: dict = field(default_factory=dict)


# ============================================================================ scenes
D_UM = DIAMETER_UM
R_UM = 300.0


def _base_params(**changes):
    """The realistic preset without container (the scenes are small boxes), bleaching off."""
    from tapjump.simulation.render import RenderParams

    return RenderParams.preset("realistic", container_diameter_um=None, attenuation_length_um=None).replace(**changes)


def _cluster(seed, jitter=4.0):
    """Eight beads in two layers of 2 x 2 with gaps (each bead has neighbours in its fit region), z y x um."""
    import numpy as np

    rng = np.random.default_rng(seed)
    c = np.array([[330 + k * 640, 330 + i * 860, 330 + j * 860] for k in range(2) for i in range(2) for j in range(2)],
                 float)
    return c + rng.normal(0, jitter, c.shape), (1300.0, 1800.0, 1800.0)


def _pair(seed):
    """Two touching beads side by side (z y x um) in a box of 1.6 D x 1.6 D x 2.6 D."""
    import numpy as np

    rng = np.random.default_rng(seed)
    off = rng.uniform(-3, 3, 3)
    c = np.array([[480.0, 480.0, 480.0], [480.0, 480.0, 1080.0]]) + off
    return c, (960.0, 960.0, 1560.0)


def _lattice(n=3, spacing=D_UM, margin=12.0):
    """A simple cubic lattice of touching beads filling a box (z y x um), its corner beads touching the faces."""
    import numpy as np

    k = np.arange(n)
    g = np.stack(np.meshgrid(k, k, k, indexing="ij"), -1).reshape(-1, 3).astype(float)
    c = margin + R_UM + spacing * g
    side = 2 * margin + 2 * R_UM + spacing * (n - 1)
    return c, (side, side, side)


def _faces(inside_um=0.0):
    """Six beads, each touching one face of a 3 D cube from inside (``inside_um`` > 0: cut by it)."""
    import numpy as np

    s = 3 * D_UM
    m = 1.5 * D_UM
    r = R_UM - inside_um
    c = np.array([[r, m, m], [s - r, m, m], [m, r, m], [m, s - r, m], [m, m, r], [m, m, s - r]], float)
    return c, (s, s, s)


def _render(c, radii, params, size_zyx, tap=0):
    """Image, voxel, origin and truth table of one stack with its lower corner at 0."""
    import numpy as np
    import pandas as pd

    from tapjump.simulation.render import Window, render_image, sphere_box_fraction

    win = Window((0.0, size_zyx[2]), (0.0, size_zyx[1]), (0.0, size_zyx[0]))
    img = render_image(c, radii, params, win, tap=tap)
    vox = tuple(float(v) for v in params.voxel_um)
    origin = tuple(0.5 * v for v in vox)
    hi = tuple(n * v for n, v in zip(img.shape, vox))
    vis = sphere_box_fraction(c, radii, (0.0, 0.0, 0.0), hi)
    truth = pd.DataFrame({"tap": 0, "particle": np.arange(len(c)), "x_um": c[:, 2], "y_um": c[:, 1],
                          "z_um": c[:, 0], "r_um": radii, "visible": vis, "d_D": np.nan, "jumped": False})
    return img, vox, origin, truth


def _locate(img, vox, origin, params, radius_um=R_UM, psf=None):
    """Cold locate of one stack with the PSF given (sigma_z, sigma_xy); returns the bead table."""
    from tapjump.tracking import TrackConfig
    from tapjump.tracking.geometry import Geometry
    from tapjump.tracking.locate import locate_stack

    sxy, sz = params.psf_sigmas_um
    cfg = TrackConfig(diameter_um=2 * radius_um, psf_sigma_um=psf if psf is not None else (sz, sxy))
    return locate_stack(img, Geometry(vox, origin, radius_um), config=cfg).beads


def _measure(beads, truth, vox, origin, params, config, diameter_um=D_UM):
    """Scores of a located stack against its truth, plus the CRB of the case."""
    import numpy as np

    from tapjump.validation.score import score

    out = {"n_truth": int((truth["visible"] >= 0.5).sum()), "n_found": int(len(beads))}
    cols = ["z_um", "y_um", "x_um", "sigma_z_um", "sigma_y_um", "sigma_x_um"]
    if len(beads):
        vals = beads[cols].to_numpy(float)
        out["nan"] = not np.isfinite(vals[:, :3]).all()
        out["nan_sigma"] = bool(np.isnan(vals[:, 3:]).any())
    found = beads.assign(tap=0, particle=np.arange(len(beads)))
    if out.get("nan"):
        found = found[np.isfinite(found[["z_um", "y_um", "x_um"]].to_numpy(float)).all(axis=1)]
    sc = score(found, truth, diameter_um=diameter_um, voxel_um=vox, origin_um=origin)
    rmse = math.sqrt(sum(sc.value(f"rmse_{a}") ** 2 for a in "xyz"))
    out.update(recall=sc.value("recall"), precision=sc.value("precision"), rmse_um=rmse, rmse_D=rmse / diameter_um)
    m = sc.matches[sc.matches["scored"]] if len(sc.matches) else sc.matches
    if len(m):
        s2 = np.nanmean(m[["sigma_x_um", "sigma_y_um", "sigma_z_um"]].to_numpy(float) ** 2, axis=0).sum()
        out["sigma_ratio"] = rmse / math.sqrt(s2) if s2 > 0 else math.nan
    if config.crb and params.noise:
        from tapjump.validation.crb import crb_centre

        crb = float(np.sqrt(np.sum(crb_centre(params.replace(diameter_um=diameter_um)) ** 2)))
        out["crb_um"] = crb
        out["rmse_over_crb"] = rmse / crb if crb > 0 and math.isfinite(rmse) else math.nan
    return out


def _tracker_case(scene="cluster", *, params=None, convert=None, psf=None, config=None, **_):
    """Render a scene, optionally convert the image, locate and score."""
    import numpy as np

    p = params or _base_params()
    if scene == "cluster":
        c, size = _cluster(config.seed)
    elif scene == "pair":
        c, size = _pair(config.seed)
    elif scene == "lattice":
        c, size = _lattice()
    elif scene == "faces":
        c, size = _faces()
    elif scene == "faces_cut":
        c, size = _faces(inside_um=0.4 * R_UM)
    elif scene == "filled":               # one bead touching all six faces
        c, size = np.array([[R_UM, R_UM, R_UM]]), (D_UM, D_UM, D_UM)
    else:
        raise ValueError(scene)
    radii = np.full(len(c), p.radius_um)
    scale = p.diameter_um / D_UM
    c = c * scale
    size = tuple(s * scale for s in size)
    img, vox, origin, truth = _render(c, radii, p, size)
    detail = {}
    if convert is not None:
        img, detail = convert(img)
    beads = _locate(img, vox, origin, p, radius_um=p.radius_um, psf=psf)
    out = _measure(beads, truth, vox, origin, p, config, diameter_um=p.diameter_um)
    sat = float(np.mean(img >= p.vmax)) if np.issubdtype(img.dtype, np.integer) or p.saturation_adu else 0.0
    detail.update(shape="x".join(map(str, img.shape)), saturated=f"{sat:.3f}")
    out["detail"] = detail
    return out


def _snr(p):
    """Bead-to-fluid contrast over the fluid's noise (one voxel, electrons)."""
    q = 1.0 / (12 * p.gain ** 2) if p.dtype != "float32" else 0.0
    return p.photons / math.sqrt(p.photons * (1 + p.background) + p.read_noise_e ** 2 + q)


def _photons_for_snr(snr, p):
    """Photons per fluid voxel giving this SNR under p's read noise."""
    a = snr ** 2 * (1 + p.background)
    b = snr ** 2 * (p.read_noise_e ** 2 + 1.0 / (12 * p.gain ** 2))
    return 0.5 * (a + math.sqrt(a * a + 4 * b))


def _case_snr(config, snr):
    p = _base_params()
    p = p.replace(photons=_photons_for_snr(snr, p), seed=config.seed)
    out = _tracker_case("cluster", params=p, config=config)
    out["detail"]["photons"] = f"{p.photons:.3g}"
    return out


def _case_psf(config, sigma_D):
    s = sigma_D * D_UM
    p = _base_params(psf_sigma_xy_um=s, psf_sigma_z_um=2 * s, seed=config.seed)
    return _tracker_case("cluster", params=p, config=config)


def _case_psf_estimated(config):
    """The realistic PSF left for the tracker to estimate (the path of a real stack)."""
    import numpy as np

    p = _base_params(seed=config.seed)
    c, size = _cluster(config.seed)
    img, vox, origin, truth = _render(c, np.full(len(c), R_UM), p, size)
    from tapjump.tracking import TrackConfig
    from tapjump.tracking.geometry import Geometry
    from tapjump.tracking.locate import locate_stack

    res = locate_stack(img, Geometry(vox, origin, R_UM), config=TrackConfig())
    out = _measure(res.beads, truth, vox, origin, p, config)
    sz, sxy = res.scene.psf_sigma_um
    out["detail"] = {"psf_found_um": f"{sz:.2f},{sxy:.2f}", "psf_true_um": f"{p.psf_sigma_z_um:.2f},"
                                                                             f"{p.psf_sigma_xy_um:.2f}"}
    return out


def _case_aniso(config, ratio):
    p = _base_params(voxel_um=(12.0 * ratio, 12.0, 12.0), seed=config.seed)
    return _tracker_case("cluster", params=p, config=config)


def _case_px(config, px):
    dx = D_UM / px
    p = _base_params(voxel_um=(2 * dx, dx, dx), psf_sigma_xy_um=dx, psf_sigma_z_um=2 * dx, seed=config.seed)
    return _tracker_case("pair" if px > 50 else "cluster", params=p, config=config)


def _case_px_refused(config, px):
    """A bead narrower than the tracker's 6 px through tapjump.tracking.track: a clear refusal is expected."""
    dx = D_UM / px
    p = _base_params(voxel_um=(2 * dx, dx, dx), psf_sigma_xy_um=dx, psf_sigma_z_um=2 * dx, seed=config.seed)
    import numpy as np

    c, size = _cluster(config.seed)
    img, vox, origin, truth = _render(c, np.full(len(c), R_UM), p, size)
    return _track_images([img], vox, truth, p, config)


def _track_images(images, vox, truth, p, config, diameter_um=D_UM):
    """Write a sequence, run tapjump.tracking.track on it and score its positions."""
    import tempfile

    import tapjump.acquisition as aq
    from tapjump.tracking import TrackConfig, track

    sxy, sz = p.psf_sigmas_um
    with tempfile.TemporaryDirectory(prefix="tapjump-stress-") as tmp:
        path = aq.write_sequence(Path(tmp) / "seq", iter(images), taps=range(len(images)), voxel_um=vox,
                                 diameter_um=diameter_um)
        res = track(path, config=TrackConfig(psf_sigma_um=(sz, sxy)), progress=False)
    pos = res.positions
    if truth is None:
        import numpy as np

        vals = pos[["x_um", "y_um", "z_um"]].to_numpy(float) if len(pos) else np.zeros((0, 3))
        return {"n_truth": 0, "n_found": int(len(pos)), "nan": not np.isfinite(vals).all(),
                "detail": {"n_jumps": len(res.jumps), "reason": res.run["summary"]["empty_catalogue_reason"]}}
    return _measure(pos[pos["tap"] == 0], truth, vox, tuple(0.5 * v for v in vox), p, config, diameter_um)


def _case_dtype(config, dtype):
    """The same scene as uint8 (gain and offset fitted to 8 bits), uint16, float32, float32 in [0, 1], float64."""
    import numpy as np

    if dtype == "uint8":
        p = _base_params(dtype="uint8", gain=0.6, offset_adu=20.0, seed=config.seed)
        return _tracker_case("cluster", params=p, config=config)
    if dtype in ("uint16", "float32"):
        return _tracker_case("cluster", params=_base_params(dtype=dtype, seed=config.seed), config=config)
    p = _base_params(dtype="float32", seed=config.seed)
    if dtype == "float32 [0,1]":
        def conv(img):
            return ((img - img.min()) / (img.max() - img.min())).astype(np.float32), {"range": "0-1"}
    elif dtype == "float64":
        def conv(img):
            return img.astype(np.float64), {}
    else:
        raise ValueError(dtype)
    return _tracker_case("cluster", params=p, convert=conv, config=config)


def _case_saturated(config, fraction):
    """Detector saturating at ``fraction`` of the fluid's mean level above the offset (1.5: a few hot voxels)."""
    p = _base_params(seed=config.seed)
    sat = p.offset_adu + p.gain * p.photons * (1 + p.background) * fraction
    return _tracker_case("cluster", params=p.replace(saturation_adu=sat), config=config)


def _case_uint8_clipped(config):
    """Realistic gain and offset written as uint8: the fluid level (~300 ADU) saturates at 255."""
    return _tracker_case("cluster", params=_base_params(dtype="uint8", seed=config.seed), config=config)


def _case_scene(config, scene):
    return _tracker_case(scene, params=_base_params(seed=config.seed), config=config)


def _case_empty(config, kind):
    """A stack with no bead through tapjump.tracking.track: expected no beads and no NaN."""
    import numpy as np

    p = _base_params(seed=config.seed)
    size = (600.0, 1200.0, 1200.0)
    if kind == "fluid + noise":
        img, vox, _, _ = _render(np.zeros((0, 3)), np.zeros(0), p, size)
    else:
        vox = tuple(p.voxel_um)
        shape = tuple(int(round(s / v)) for s, v in zip(size, vox))
        value = {"zeros": 0, "constant": 300, "dark (offset only)": 100}[kind]
        img = np.full(shape, value, np.uint16)
    return _track_images([img, img], vox, None, p, config)


# ---------------------------------------------------------------------------- simulator
#: Smallest periodic box the simulator accepts (tapjump.simulation.simulator.tap.MIN_BOX_R; below it settling overlapped spheres), R.
SIM_MIN_BOX = 8.0


def _sim_box(n):
    """Box side (R) keeping the pile about as tall as the paper's (N 4096 in 32 R), at least SIM_MIN_BOX."""
    return max(SIM_MIN_BOX, 32.0 * math.sqrt(n / 4096.0))


def _sim_case(config, *, n, eps, taps, inhibit=False, box=None, progress=False, seed=None):
    import numpy as np

    from tapjump.simulation.simulator.tap import SimConfig, do_tap, initial_packing

    cfg = SimConfig(n=n, taps=taps, eps=eps, seed=config.seed + 1 if seed is None else seed,
                    box=box or _sim_box(n), inhibit_jumps=inhibit)
    t0 = time.perf_counter()
    state, info = initial_packing(cfg)
    t_init = time.perf_counter() - t0
    start = state.unwrapped(cfg.box).copy()
    rows = []
    it = range(taps)
    if progress and taps >= 1000:
        from tqdm.auto import tqdm

        it = tqdm(it, desc=f"simulate N={n}", unit="tap", leave=False)
    t1 = time.perf_counter()
    for _ in it:
        rows.append(do_tap(cfg, state).row)
    t_taps = time.perf_counter() - t1
    pos = state.unwrapped(cfg.box)
    phi = np.array([r["phi_bulk"] for r in rows]) if rows else np.zeros(0)
    disp = np.array([r["mean_disp_D"] for r in rows]) if rows else np.zeros(0)
    gaps = np.array([r["min_gap_R"] for r in rows]) if rows else np.zeros(0)
    capped = int(sum(bool(r["capped"]) for r in rows))
    nan = (not np.isfinite(pos).all()) or (not np.isfinite(phi).all()) or (not np.isfinite(disp).all())
    detail = {"phi_first": f"{phi[0]:.4f}" if len(phi) else "", "phi_last": f"{phi[-1]:.4f}" if len(phi) else "",
              "mean_disp_D": f"{np.nanmean(disp):.3g}" if len(disp) else "",
              "min_gap_R": f"{np.min(gaps):.2e}" if len(gaps) and np.isfinite(gaps).any() else "",
              "capped_taps": capped, "init_s": f"{t_init:.2f}", "s_per_tap": f"{t_taps / max(taps, 1):.2e}",
              "net_drift_R": f"{float(np.abs((pos - start)[:, 2]).max()):.3g}" if n else ""}
    bad = []
    if len(gaps) and np.nanmin(gaps) < -2e-9:
        bad.append("overlap")
    if n and (pos[:, 2] < 1.0 - 1e-9).any():
        bad.append("below floor")
    if eps == 0 and len(disp) and np.nanmax(disp) > 1e-12:
        bad.append("moves at eps = 0")
    if capped:
        bad.append(f"{capped} taps hit the sweep cap")
    sim = {"phi_first": float(phi[0]) if len(phi) else math.nan, "phi_last": float(phi[-1]) if len(phi) else math.nan,
           "max_mean_disp_D": float(np.nanmax(disp)) if len(disp) else math.nan,
           "min_gap_R": float(np.nanmin(gaps)) if len(gaps) and np.isfinite(gaps).any() else math.nan,
           "capped_taps": capped, "lowest_centre_R": float(pos[:, 2].min()) if n else math.nan}
    return {"nan": nan, "sim_bad": bad, "detail": detail, "sim": sim, "n_truth": n, "n_found": n}


# ============================================================================ the registry
def cases(config: StressConfig) -> list[Case]:
    """The cases of a sweep (quick: the subset marked quick)."""
    q = config.quick
    out: list[Case] = []
    add = out.append
    for snr in (40.0, 10.0, 5.0, 3.0, 2.0, 1.2):
        add(Case("photons", f"SNR {snr:g}", "snr", snr, _case_snr, quick=snr in (10.0, 2.0), kwargs={"snr": snr}))
    for s in (0.0, 0.02, 0.1, 0.2, 0.3):
        add(Case("psf", f"PSF sigma_xy {s:g} D", "psf_sigma_xy_D", s, _case_psf, quick=s in (0.1,),
                 kwargs={"sigma_D": s}, note="sigma_z = 2 sigma_xy"))
    add(Case("psf", "PSF estimated by the tracker", "psf_sigma_xy_D", 0.02, _case_psf_estimated, quick=False))
    for r in (1.0, 2.0, 3.0, 4.0):
        add(Case("anisotropy", f"voxel dz/dx {r:g}", "dz_over_dx", r, _case_aniso, quick=r in (4.0,),
                 kwargs={"ratio": r}))
    for px in (8, 12, 25, 50, 100):
        add(Case("bead size", f"bead {px} px", "px_per_D", px, _case_px, quick=px in (8,), kwargs={"px": px},
                 note="dx = D / px, dz = 2 dx, PSF sigma = 1 voxel"))
    add(Case("bead size", "bead 5 px (below the tracker's 6)", "px_per_D", 5, _case_px_refused, quick=True,
             expect="refused", kwargs={"px": 5}))
    for dt in ("uint8", "uint16", "float32", "float32 [0,1]", "float64"):
        add(Case("dtype", f"input {dt}", "dtype", dt, _case_dtype, quick=dt in ("uint8", "float32 [0,1]"),
                 kwargs={"dtype": dt}))
    add(Case("saturation", "uint8 with the realistic gain (fluid clipped at 255)", "saturation_of_fluid",
             255 / 300, _case_uint8_clipped, quick=False))
    for f in (1.5, 1.1, 0.9, 0.6):
        add(Case("saturation", f"saturation at {f:g} x fluid", "saturation_of_fluid", f, _case_saturated,
                 quick=f in (0.9,), kwargs={"fraction": f}))
    add(Case("geometry", "one bead touching all six faces", "scene", "filled", _case_scene, kwargs={"scene": "filled"}))
    add(Case("geometry", "six beads each touching one face", "scene", "faces", _case_scene, quick=False,
             kwargs={"scene": "faces"}))
    add(Case("geometry", "six beads cut by the faces (0.4 R outside)", "scene", "faces_cut", _case_scene,
             quick=False, kwargs={"scene": "faces_cut"}))
    add(Case("geometry", "simple cubic lattice of touching beads (27)", "scene", "lattice", _case_scene,
             quick=True, kwargs={"scene": "lattice"}))
    for kind in ("fluid + noise", "zeros", "constant", "dark (offset only)"):
        add(Case("empty", f"empty stack: {kind}", "stack", kind, _case_empty, quick=kind in ("fluid + noise", "zeros"),
                 kwargs={"kind": kind}))
    # simulator
    for eps in (0.0, 0.01, 0.05, 0.2, 0.5):
        add(Case("sim eps", f"eps {eps:g}", "eps", eps, _sim_case, quick=eps in (0.0, 0.5),
                 kwargs={"n": 256, "eps": eps, "taps": 10 if q else 50}))
    add(Case("sim eps", "eps 0.5 with jump inhibition", "eps", 0.5, _sim_case, quick=False,
             kwargs={"n": 256, "eps": 0.5, "taps": 50, "inhibit": True}))
    for n in (1, 2, 16, 256, 4096, 16384):
        add(Case("sim N", f"N {n}", "N", n, _sim_case, quick=n in (1, 2, 16),
                 kwargs={"n": n, "eps": 0.05, "taps": 5 if n > 4096 else (10 if q or n > 256 else 50)}))
    add(Case("sim N", "N 64 in the smallest accepted box (8 R)", "N", 64, _sim_case,
             kwargs={"n": 64, "eps": 0.05, "taps": 5, "box": SIM_MIN_BOX, "seed": 1}))
    long_taps = 2000 if q else int(config.long_run_taps)
    add(Case("sim long", f"{long_taps} taps at N 64 (box 8 R, ~3 layers)", "taps", long_taps, _sim_case,
             kwargs={"n": 64, "eps": 0.05, "taps": long_taps, "box": 8.0, "progress": True}))
    if q:
        out = [c for c in out if c.quick]
    if config.only:   # an exact case name, else every case whose name or group contains the text
        exact = [c for c in out if c.name == config.only]
        out = exact or [c for c in out if config.only.lower() in c.name.lower() or config.only.lower() in c.group.lower()]
    return out


# ============================================================================ running
#: Warnings that do not tell the user about accuracy (numpy floating-point noise, API deprecations).
_NOT_ACCURACY = (RuntimeWarning, DeprecationWarning, PendingDeprecationWarning, FutureWarning)


def _classify(res: dict, case: Case, config: StressConfig) -> tuple[str, str]:
    """Status and failure text of a finished case."""
    if res.get("nan"):
        return "nan", "NaN or infinite values in the output"
    warned = res.get("n_accuracy_warnings", 0) > 0
    if case.group.startswith("sim"):
        bad = res.get("sim_bad") or []
        if bad:
            return ("warned" if warned else "silent"), "; ".join(bad)
        return "ok", ""
    if case.group == "empty":
        if res.get("n_found", 0) > 0:
            return ("warned" if warned else "silent"), f"{res['n_found']} beads found in an empty stack"
        return "ok", ""
    problems = []
    rec, prec, err = res.get("recall", math.nan), res.get("precision", math.nan), res.get("rmse_D", math.nan)
    if not rec >= config.min_recall:
        problems.append(f"recall {rec:.2f}")
    if not prec >= config.min_recall:
        problems.append(f"precision {prec:.2f}")
    if not err <= config.accuracy_tol_D:
        problems.append(f"RMSE {err:.2g} D")
    if res.get("nan_sigma"):
        problems.append("NaN uncertainties")
    if problems:
        crb = res.get("crb_um", math.nan)
        if math.isfinite(crb):
            problems.append(f"CRB {crb / D_UM:.2g} D")
        return ("warned" if warned else "silent"), ", ".join(problems)
    return "ok", ""


def run_case(case: Case, config: StressConfig) -> dict:
    """Run one case; never raises (the failure is the result)."""
    import numpy as np

    from tapjump.errors import TapjumpError

    row = {k: math.nan for k in COLUMNS}
    row.update(group=case.group, case=case.name, param=case.param, value=case.value, warnings="", failure="",
               detail=case.note)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            with np.errstate(all="warn", under="ignore"):
                res = case.fn(config, **case.kwargs)
        except TapjumpError as exc:
            res = {"refused": str(exc)}
        except Exception as exc:  # noqa: BLE001 - a crash is what this sweep records
            res = {"crash": f"{type(exc).__name__}: {exc}"}
    row["seconds"] = time.perf_counter() - t0
    msgs = sorted({f"{w.category.__name__}: {str(w.message).splitlines()[0][:120]}" for w in caught})
    res["n_warnings"] = len(caught)
    res["n_accuracy_warnings"] = sum(not issubclass(w.category, _NOT_ACCURACY) for w in caught)
    row["n_warnings"] = len(caught)
    row["warnings"] = " | ".join(msgs)
    if "refused" in res:
        row["status"], row["failure"] = "refused", res["refused"].splitlines()[0][:300]
    elif "crash" in res:
        row["status"], row["failure"] = "crash", res["crash"].splitlines()[0][:300]
    else:
        row["status"], row["failure"] = _classify(res, case, config)
        for k in ("rmse_um", "rmse_D", "crb_um", "rmse_over_crb", "recall", "precision", "sigma_ratio", "n_truth",
                  "n_found"):
            if k in res:
                row[k] = res[k]
        det = res.get("detail") or {}
        text = ", ".join(f"{k}={v}" for k, v in det.items())
        row["detail"] = "; ".join(t for t in (case.note, text) if t)
    if case.expect == "refused" and row["status"] != "refused":
        row["failure"] = ("expected a clear refusal; " + row["failure"]).strip("; ")
        if row["status"] == "ok":
            row["status"] = "silent"
    return row


def run_sweep(config: StressConfig, progress: bool = True):
    """Run every case of ``config``; returns the table (one row per case)."""
    import pandas as pd

    todo = cases(config)
    rows = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(todo), desc="stress", unit="case")
    for case in todo:
        if bar is not None:
            bar.set_postfix_str(case.name[:40])
        rows.append(run_case(case, config))
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return pd.DataFrame(rows, columns=COLUMNS)


# ============================================================================ outputs
def _fmt(v) -> str:
    if isinstance(v, float):
        if math.isnan(v):
            return ""
        return f"{v:.3g}"
    return str(v).replace("|", "/")


def markdown(table, *, full: bool = False) -> str:
    """The sweep as a markdown table (summary columns, or every column with ``full``)."""
    cols = COLUMNS if full else ["group", "case", "status", "rmse_D", "rmse_over_crb", "recall", "precision",
                                 "sigma_ratio", "n_warnings", "failure", "seconds"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in table[cols].itertuples(index=False):
        lines.append("| " + " | ".join(_fmt(v) for v in r) + " |")
    counts = table["status"].value_counts()
    summary = ", ".join(f"{s}: {int(counts[s])}" for s in STATUSES if s in counts)
    return "\n".join(lines) + f"\n\n{len(table)} cases; {summary}.\n"


def plot(table, path) -> None:
    """Error against each swept parameter (with the CRB), and the status of every case."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    colours = {"ok": "tab:green", "warned": "tab:olive", "refused": "tab:blue", "silent": "tab:orange",
               "nan": "tab:red", "crash": "black"}
    sweeps = [("photons", "SNR (contrast / fluid noise)"), ("psf", "PSF sigma_xy (D)"),
              ("anisotropy", "voxel dz / dx"), ("bead size", "bead diameter (px)")]
    fig, axes = plt.subplots(2, 3, figsize=(14, 8.5))
    def positive(v):
        v = np.asarray(v, float)
        return bool(np.any(np.isfinite(v) & (v > 0)))

    for ax, (group, label) in zip(axes.ravel()[:4], sweeps):
        g = table[(table["group"] == group) & table["value"].map(lambda v: isinstance(v, (int, float)))]
        g = g[g["case"] != "PSF estimated by the tracker"] if group == "psf" else g
        ax.set_xlabel(label)
        ax.set_ylabel("3D centre RMSE (D)")
        ax.set_title(group)
        if not len(g):
            ax.text(0.5, 0.5, "not in this sweep", ha="center", va="center", transform=ax.transAxes)
            continue
        x = g["value"].astype(float).to_numpy()
        err = g["rmse_D"].astype(float).to_numpy()
        ax.plot(x, err, "-", color="0.6", lw=1)
        for s, gg in g.groupby("status"):
            ax.scatter(gg["value"].astype(float), gg["rmse_D"].astype(float), color=colours.get(s, "k"), label=s,
                       zorder=3)
        crb = g["crb_um"].astype(float).to_numpy() / D_UM
        if positive(crb):
            ax.plot(x, crb, ":", color="k", label="CRB (isolated bead)")
        lost = ~np.isfinite(err)
        if lost.any():   # nothing matched: no error to draw, a cross above the curves instead
            vals = np.r_[err[~lost], crb[np.isfinite(crb)]]
            top = 3.0 * float(np.max(vals[vals > 0])) if positive(vals) else 1.0
            refused = lost & (g["status"].to_numpy() == "refused")
            for sel, colour, label in ((lost & ~refused, "tab:red", "no bead matched"),
                                       (refused, "tab:blue", "refused (clear error)")):
                if sel.any():
                    ax.scatter(x[sel], np.full(sel.sum(), top), marker="X", s=70, color=colour, zorder=4, label=label)
        if positive(err) or positive(crb):
            ax.set_yscale("log")
        if group in ("photons", "bead size") and positive(x):
            from matplotlib.ticker import NullFormatter, ScalarFormatter

            ax.set_xscale("log")
            ax.xaxis.set_major_formatter(ScalarFormatter())
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    # categorical cases: one row each, coloured by status
    ax = axes.ravel()[4]
    cat = table[~table["group"].isin([s for s, _ in sweeps]) & ~table["group"].str.startswith("sim")]
    y = np.arange(len(cat))
    ax.barh(y, np.nan_to_num(cat["rmse_D"].astype(float).to_numpy(), nan=0.0) + 1e-6,
            color=[colours.get(s, "k") for s in cat["status"]])
    ax.set_yticks(y, [c[:42] for c in cat["case"]], fontsize=7)
    if len(cat):
        ax.set_xscale("log")
    ax.set_xlabel("3D centre RMSE (D); colour = status")
    ax.invert_yaxis()
    ax.set_title("input types, saturation, geometry, empty stacks")
    ax = axes.ravel()[5]
    sim = table[table["group"].str.startswith("sim")]
    y = np.arange(len(sim))
    ax.barh(y, sim["seconds"].astype(float), color=[colours.get(s, "k") for s in sim["status"]])
    ax.set_yticks(y, [c[:42] for c in sim["case"]], fontsize=7)
    if positive(sim["seconds"]):
        ax.set_xscale("log")
    ax.set_xlabel("seconds (colour = status)")
    ax.invert_yaxis()
    ax.set_title("simulator")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in colours.values()]
    fig.legend(handles, list(colours), loc="lower center", ncol=6, fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    from tapjump.files import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def write_outputs(table, out, config: StressConfig) -> dict:
    """Write ``stress.csv``, ``stress.md``, ``stress.png`` and ``stress.json`` atomically; returns their paths."""
    from tapjump.files import atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {k: out / f"stress.{k}" for k in ("csv", "md", "png", "json")}
    atomic_write_text(paths["csv"], table.to_csv(index=False))
    atomic_write_text(paths["md"], "# tapjump stress sweep\n\n" + markdown(table) + "\n## Every column\n\n"
                      + markdown(table, full=True))
    plot(table, paths["png"])
    atomic_write_text(paths["json"], json.dumps({"schema": "tapjump.stress/1", "config": config.to_dict(),
                                                 "statuses": list(STATUSES)}, indent=2) + "\n")
    return paths


# ============================================================================ command line
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="bench-stress", help="folder for stress.csv, stress.md, stress.png, stress.json")
    p.add_argument("--quick", action="store_true", help="the reduced sweep (about a minute; what CI runs)")
    p.add_argument("--only", help="run only this case (exact name) or the cases whose name or group contains this text")
    p.add_argument("--long-taps", type=int, default=100_000, help="taps of the long small-N simulator run")
    p.add_argument("--no-crb", action="store_true", help="skip the Cramer-Rao bound of each tracker case")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise and scene jitter")


def run(args) -> int:
    from tapjump.errors import ParameterError

    if args.long_taps < 1:
        raise ParameterError(f"--long-taps {args.long_taps}: give a positive number of taps (e.g. 100000)")
    config = StressConfig(quick=bool(args.quick), long_run_taps=int(args.long_taps), crb=not args.no_crb,
                          only=args.only, seed=int(args.seed))
    if not cases(config):
        raise ParameterError(f"--only {args.only!r} matches no case; see the case names in a stress.md")
    table = run_sweep(config, progress=True)
    paths = write_outputs(table, args.out, config)
    print(markdown(table))
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0
