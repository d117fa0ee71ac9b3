"""Compile the tracker's numba kernels ahead of use: ``python -m tapjump.tracking.warmup``.

A first run of the tracker spends most of its time compiling (the kernels are cached on disk
afterwards).  :func:`warm_up` tracks a tiny made-up sequence of dark spheres, three taps of
uint16 stacks, with the default settings, which compiles the kernels a uint16 sequence needs
and writes them to numba's cache.  ``tapjump demo`` runs it in a background process while it
simulates and renders, so the tracking stage finds the kernels compiled.
"""

from __future__ import annotations

import time

__all__ = ["warm_up", "start_background"]


def _stacks(n_taps: int = 3, seed: int = 0):
    """Three uint16 stacks (24 x 64 x 64 voxels of 24 x 12 x 12 um) of two dark 300 um spheres in bright fluid."""
    import numpy as np
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    vox = np.array([24.0, 12.0, 12.0])
    z, y, x = np.meshgrid(*[(np.arange(n) + 0.5) * v for n, v in zip((24, 64, 64), vox)], indexing="ij")
    base = np.array([[200.0, 230.0, 200.0], [330.0, 500.0, 560.0]])
    for t in range(n_taps):
        c = base + rng.normal(0.0, 1.5, base.shape)
        dark = np.zeros(z.shape)
        for cz, cy, cx in c:
            dark = np.maximum(dark, ((z - cz) ** 2 + (y - cy) ** 2 + (x - cx) ** 2 < 150.0**2).astype(float))
        img = 100.0 + 800.0 * (1.0 - gaussian_filter(dark, (1.0, 1.0, 1.0)))
        yield np.clip(rng.poisson(img), 0, 65535).astype(np.uint16)


def warm_up() -> float:
    """Track a tiny made-up uint16 sequence with the default settings; return the seconds it took.

    Nothing is left behind: the sequence and the output live in a temporary folder.
    """
    import tempfile
    import warnings
    from pathlib import Path

    from tapjump.acquisition import write_sequence
    from tapjump.tracking import TrackConfig, track

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="tapjump-warmup-") as d, warnings.catch_warnings():
        warnings.simplefilter("ignore")   # the tiny scene's accuracy warnings are of no interest
        seq = write_sequence(Path(d) / "seq", _stacks(), taps=range(3), voxel_um=(24.0, 12.0, 12.0),
                             diameter_um=300.0)
        track(seq, None, config=TrackConfig(), progress=False)
    return time.perf_counter() - t0


def start_background():
    """Start :func:`warm_up` in a background process (its output discarded); return the process, or None."""
    import subprocess
    import sys

    try:
        return subprocess.Popen([sys.executable, "-m", "tapjump.tracking.warmup"], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
    except OSError:
        return None


if __name__ == "__main__":
    print(f"tracker kernels ready ({warm_up():.1f} s)")
