"""Renderer speed: voxels per second end to end against a plain numpy/scipy reference."""

# ``tapjump bench render`` renders one stack of a jittered FCC packing that
# fills the preset's container (or the box), times the numba renderer end to
# end (including the uncompressed TIFF write) as the median of a few repeats,
# then runs a plain reference of the same image model: partial volumes with
# vectorised numpy over each bead's bounding box (Gauss-Legendre in z, no
# break points, no skipping of voxels wholly inside or outside),
# scipy.ndimage.gaussian_filter, numpy.random.Generator.poisson and normal,
# and the same writer.  It checks that both give the same image statistics.

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time

__all__ = ["add_arguments", "run", "fcc_packing", "reference_render"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``tapjump bench render``."""
    p.add_argument("--shape", type=int, nargs=3, default=(256, 512, 512), metavar=("Z", "Y", "X"),
                   help="stack shape (default 256 512 512)")
    p.add_argument("--diameter-px", type=float, default=50.0, help="bead diameter in lateral pixels (default 50)")
    p.add_argument("--anisotropy", type=float, default=2.0, help="dz / dx (default 2, as the realistic preset)")
    p.add_argument("--preset", default="realistic", help="render preset (default realistic)")
    p.add_argument("--phi", type=float, default=0.6, help="packing fraction of the test packing (default 0.6)")
    p.add_argument("--repeat", type=int, default=3, help="timed repeats of the fast renderer (median, default 3)")
    p.add_argument("--no-reference", action="store_true", help="skip the numpy/scipy reference")
    p.add_argument("--out", help="write the figures as JSON to this file")


def fcc_packing(box_zyx_um, diameter_um, phi=0.6, *, container=None, seed=0):
    """Jittered FCC spheres (non-overlapping) filling a box or a vertical cylinder.

    Parameters
    ----------
    box_zyx_um : tuple of 3 float
        Box extent (z, y, x) from the origin, micrometres; the floor is z = 0.
    diameter_um : float
        Sphere diameter, micrometres.
    phi : float
        Packing fraction of the lattice (<= 0.74); jitter keeps gaps.
    container : tuple (axis_y, axis_x, diameter) or None
        Keep only spheres wholly inside this cylinder.
    seed : int
        Jitter seed.

    Returns
    -------
    centres : numpy.ndarray (N, 3), (z, y, x) um
    """
    import numpy as np

    D = diameter_um
    a_nn = D * (0.7405 / phi) ** (1.0 / 3.0)
    a = a_nn * math.sqrt(2.0)
    n = [int(math.ceil(L / a)) + 1 for L in box_zyx_um]
    base = np.array([(0, 0, 0), (0.5, 0.5, 0), (0.5, 0, 0.5), (0, 0.5, 0.5)])
    g = np.stack(np.meshgrid(*[np.arange(m) for m in n], indexing="ij"), -1).reshape(-1, 1, 3)
    p = ((g + base[None]) * a).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    p += rng.uniform(-1, 1, p.shape) * 0.95 * (a_nn - D) / 2 / math.sqrt(3.0)
    p[:, 0] += D / 2 + 1.0
    p[:, 1:] += D / 2
    keep = np.all((p - D / 2 >= 0) & (p + D / 2 <= np.asarray(box_zyx_um)), axis=1)
    if container is not None:
        cy, cx, dc = container
        keep &= np.hypot(p[:, 1] - cy, p[:, 2] - cx) + D / 2 <= dc / 2
    return p[keep]


def _corner_np(x, y, r):
    import numpy as np

    s = np.sign(x) * np.sign(y)
    u = np.minimum(np.abs(x), r)
    v = np.minimum(np.abs(y), r)
    r2 = r * r
    t = np.sqrt(np.maximum(r2 - v * v, 0.0))
    w = np.sqrt(np.maximum(r2 - u * u, 0.0))
    out = 0.5 * (t * v + u * w + r2 * np.arctan2(u * v - w * t, w * v + u * t))
    return s * np.where(u * u + v * v <= r2, u * v, out)


def reference_coverage(centres, radii, shape, origin, spacing, nodes=8):
    """Partial volumes with plain vectorised numpy over each bead's bounding box (float32)."""
    import numpy as np

    P = np.zeros(shape, np.float32)
    dz, dy, dx = spacing
    x, w = np.polynomial.legendre.leggauss(nodes)
    for (zc, yc, xc), R in zip(centres, radii):
        lo = [max(0, int(math.floor((c - R - o) / d + 0.5))) for c, o, d in zip((zc, yc, xc), origin, spacing)]
        hi = [min(n, int(math.ceil((c + R - o) / d + 0.5)) + 1) for c, o, d, n in zip((zc, yc, xc), origin,
                                                                                      spacing, shape)]
        if any(h <= l for l, h in zip(lo, hi)):
            continue
        ye = origin[1] + (np.arange(lo[1], hi[1] + 1) - 0.5) * dy - yc
        xe = origin[2] + (np.arange(lo[2], hi[2] + 1) - 0.5) * dx - xc
        Y, X = np.meshgrid(ye, xe, indexing="ij")
        for k in range(lo[0], hi[0]):
            z0 = origin[0] + (k - 0.5) * dz - zc
            za, zb = max(z0, -R), min(z0 + dz, R)
            if zb <= za:
                continue
            acc = np.zeros((hi[1] - lo[1], hi[2] - lo[2]))
            for xq, wq in zip(x, w):
                z = 0.5 * (za + zb) + 0.5 * (zb - za) * xq
                r = math.sqrt(max(R * R - z * z, 0.0))
                G = _corner_np(X, Y, r)
                acc += wq * (G[1:, 1:] - G[1:, :-1] - G[:-1, 1:] + G[:-1, :-1])
            P[k, lo[1]:hi[1], lo[2]:hi[2]] += (0.5 * (zb - za) / (dx * dy * dz) * acc).astype(np.float32)
    np.clip(P, 0.0, 1.0, out=P)
    return P


def reference_render(centres, radii, params, window, *, seed=0):
    """The image model in plain numpy / scipy (same parameters as :func:`tapjump.simulation.render.render_image`)."""
    import numpy as np
    from scipy import ndimage

    from tapjump.simulation.render.model import _image_grid
    from tapjump.simulation.render.params import _DTYPES
    from tapjump.simulation.render.window import window_centre_yx

    shape, origin, spacing = _image_grid(params, window)
    P = reference_coverage(centres, radii, shape, origin, spacing)
    nz, ny, nx = shape
    yy = origin[1] + spacing[1] * np.arange(ny)
    xx = origin[2] + spacing[2] * np.arange(nx)
    if params.container_diameter_um is not None:
        cy, cx = params.container_axis_yx_um or window_centre_yx(window)
        ye = np.concatenate([yy - spacing[1] / 2, [yy[-1] + spacing[1] / 2]]) - cy
        xe = np.concatenate([xx - spacing[2] / 2, [xx[-1] + spacing[2] / 2]]) - cx
        Y, X = np.meshgrid(ye, xe, indexing="ij")
        G = _corner_np(X, Y, 0.5 * params.container_diameter_um)
        inside = (G[1:, 1:] - G[1:, :-1] - G[:-1, 1:] + G[:-1, :-1]) / (spacing[1] * spacing[2])
        P = np.minimum(P + (1.0 - inside).astype(np.float32)[None], 1.0)
    zc = origin[0] + spacing[0] * np.arange(nz)
    iz = np.ones(nz)
    if params.attenuation_length_um is not None:
        iz = np.exp(-(zc - params.floor_z_um) / params.attenuation_length_um)
    per = 2 * math.pi / params.lateral_period_um
    lat = 1 + params.lateral_amplitude * np.outer(np.cos(per * yy + params.lateral_phase[0]),
                                                  np.cos(per * xx + params.lateral_phase[1]))
    S = (iz[:, None, None] * lat[None]).astype(np.float32) * (1 - (1 - params.bead_level) * P)
    del P
    sxy, sz = params.psf_sigmas_um
    sig = (sz / spacing[0], sxy / spacing[1], sxy / spacing[2])
    if any(s > 0 for s in sig):
        S = ndimage.gaussian_filter(S, sig, mode="reflect", truncate=params.psf_truncate)
    lam = params.photons * (S + params.background)
    del S
    if params.noise:
        rng = np.random.default_rng(seed)
        n = rng.poisson(lam).astype(np.float32)
        if params.read_noise_e > 0:
            n += rng.normal(0.0, params.read_noise_e, size=lam.shape).astype(np.float32)
    else:
        n = lam
    v = params.offset_adu + params.gain * n
    if params.dtype != "float32":
        v = np.floor(v + 0.5)
    return np.clip(v, 0, params.vmax).astype(_DTYPES[params.dtype])


def _stats(img, mask=None):
    import numpy as np

    a = img.astype(np.float64) if mask is None else img[mask].astype(np.float64)
    return {"mean": float(a.mean()), "var": float(a.var())}


def _write(img, params, spacing, origin, tmp):
    from tapjump.acquisition.writers import write_sequence

    write_sequence(os.path.join(tmp, "seq"), [img], taps=[0], voxel_um=spacing, origin_um=origin,
                   diameter_um=params.diameter_um, compression=None)


def run(args) -> int:
    """Run the benchmark; prints the figures and returns 0."""
    import numba
    import numpy as np

    from tapjump.simulation.render import RenderParams, Window, render_image
    from tapjump.simulation.render.model import _image_grid

    Z, Y, X = args.shape
    base = RenderParams.preset(args.preset)
    dx = base.diameter_um / args.diameter_px
    params = base.replace(voxel_um=(dx * args.anisotropy, dx, dx))
    box = (Z * params.voxel_um[0], Y * dx, X * dx)
    window = Window((0.0, box[2]), (0.0, box[1]), (0.0, box[0]))
    container = None
    if params.container_diameter_um is not None:
        params = params.replace(container_axis_yx_um=(box[1] / 2, box[2] / 2))
        container = (box[1] / 2, box[2] / 2, params.container_diameter_um)
    centres = fcc_packing(box, params.diameter_um, args.phi, container=container)
    radii = np.full(len(centres), params.radius_um)
    shape, origin, spacing = _image_grid(params, window)
    nvox = int(np.prod(shape))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"tapjump bench render: {shape} voxels ({nvox / 1e6:.1f} M), voxel {spacing} um, D = {args.diameter_px:g} px,"
          f" {len(centres)} beads, preset {params.name}, {numba.get_num_threads()} threads, load {load:.2f}")

    # warm-up (compiles or loads the numba cache) on a small window
    small = Window((0.0, 40 * dx), (0.0, 40 * dx), (0.0, 8 * spacing[0]))
    t = time.perf_counter()
    render_image(centres, radii, params, small, check=False)
    warm = time.perf_counter() - t

    fast, cpu, stages = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(max(1, args.repeat)):
            tm = {}
            t, c = time.perf_counter(), time.process_time()
            img = render_image(centres, radii, params, window, timings=tm)
            t_w = time.perf_counter()
            _write(img, params, spacing, origin, tmp)
            tm["write"] = time.perf_counter() - t_w
            fast.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
            stages.append(tm)
        t_fast = float(np.median(fast))
        res = {"shape": list(shape), "voxels": nvox, "voxel_um": list(spacing), "diameter_px": args.diameter_px,
               "beads": int(len(centres)), "preset": params.name, "threads": numba.get_num_threads(),
               "loadavg_1min_before": load, "warmup_s": warm, "fast_s": fast, "fast_median_s": t_fast,
               "fast_voxels_per_s": nvox / t_fast, "fast_cpu_s": cpu,
               "fast_voxels_per_cpu_s": nvox / float(np.median(cpu)),
               "fast_stages_median_s": {k: float(np.median([s[k] for s in stages])) for k in stages[0]},
               "python": sys.version.split()[0], "machine": platform.machine(),
               "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
        print(f"  numba renderer: {t_fast:.2f} s median of {len(fast)} ({', '.join(f'{v:.2f}' for v in fast)}) "
              f"-> {nvox / t_fast / 1e6:.1f} M voxels/s ({nvox / float(np.median(cpu)) / 1e6:.1f} M per CPU-second, "
              f"CPU/wall {float(np.median(cpu)) / t_fast:.2f}); stages " +
              ", ".join(f"{k} {v:.2f} s" for k, v in res["fast_stages_median_s"].items()))
        if not args.no_reference:
            t, c = time.perf_counter(), time.process_time()
            ref = reference_render(centres, radii, params, window, seed=params.seed)
            _write(ref, params, spacing, origin, tmp)
            t_ref = time.perf_counter() - t
            res.update(reference_s=t_ref, reference_cpu_s=time.process_time() - c,
                       reference_voxels_per_s=nvox / t_ref, speedup=t_ref / t_fast)
            print(f"  numpy/scipy reference: {t_ref:.2f} s -> {nvox / t_ref / 1e6:.1f} M voxels/s; "
                  f"speed-up {t_ref / t_fast:.1f}x")
            # same statistics: whole image and the bright fluid (noise-free image above 0.9 of its maximum)
            clean = render_image(centres, radii, params.replace(noise=False, dtype="float32"), window, check=False)
            clean_ref = reference_render(centres, radii, params.replace(noise=False, dtype="float32"), window)
            fluid = clean > 0.9 * clean.max()
            res["noise_free_max_abs_diff_adu"] = float(np.abs(clean - clean_ref).max())
            res["noise_free_mean_rel_diff"] = float(abs(clean.mean() - clean_ref.mean()) / clean_ref.mean())
            res["stats_fast"] = {"all": _stats(img), "fluid": _stats(img, fluid)}
            res["stats_reference"] = {"all": _stats(ref), "fluid": _stats(ref, fluid)}
            ok = all(abs(res["stats_fast"][w][m] / res["stats_reference"][w][m] - 1) < 0.02
                     for w in ("all", "fluid") for m in ("mean", "var"))
            res["same_statistics"] = bool(ok)
            print(f"  noise-free images: max |diff| {res['noise_free_max_abs_diff_adu']:.3g} ADU "
                  f"(fluid {clean.max():.4g} ADU), mean rel. diff {res['noise_free_mean_rel_diff']:.2e}")
            for w in ("all", "fluid"):
                f, r = res["stats_fast"][w], res["stats_reference"][w]
                print(f"  {w:5s}: mean {f['mean']:.3f} vs {r['mean']:.3f}, variance {f['var']:.3f} vs {r['var']:.3f}")
            print(f"  same statistics (2%): {'yes' if ok else 'NO'}")
    target = res["fast_voxels_per_s"] >= 30e6 and res.get("speedup", math.inf) >= 3
    res["target_30M_and_3x_met"] = bool(target)
    print(f"  target (>= 30 M voxels/s and >= 3x the reference): {'met' if target else 'NOT met'}")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(res, fh, indent=2)
        print(f"  figures written to {args.out}")
    return 0
