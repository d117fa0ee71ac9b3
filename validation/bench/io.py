"""Memory and speed of reading a large zarr sequence tap by tap (peak RSS against the stack size)."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_MEASURE = r"""
import json, sys, time
import numpy as np
from tapjump import acquisition

def hwm():  # peak RSS of this process image (VmHWM; ru_maxrss would include the parent's, inherited at fork)
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")

seq = acquisition.open_sequence(sys.argv[1])
base = hwm()   # after import and open, before any tap
t0 = time.perf_counter()
total = 0.0
first = None
for i in range(len(seq)):      # one tap at a time; each image is released before the next is read
    total += float(seq[i].mean())
    if first is None:
        first = hwm()
dt = time.perf_counter() - t0
peak = hwm()
print(json.dumps({"n_taps": len(seq), "stack_bytes": seq.nbytes_per_tap, "baseline_rss": base,
                  "peak_rss": peak, "peak_rss_after_first": first, "seconds": dt}))
"""


def measure_read(path: str | os.PathLike) -> dict:
    """Read every tap of ``path`` in a fresh process; return peak-RSS figures (bytes) and time (s).

    The baseline is the peak resident memory after importing tapjump and opening
    the sequence, before any tap is read; the figure of merit is
    ``(peak_rss - baseline_rss) / stack_bytes``.
    """
    out = subprocess.run([sys.executable, "-c", _MEASURE, str(path)], capture_output=True, text=True, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["increase_stacks"] = (res["peak_rss"] - res["baseline_rss"]) / res["stack_bytes"]
    res["throughput_mb_s"] = res["n_taps"] * res["stack_bytes"] / 2**20 / res["seconds"]
    return res


def make_sequence(path: Path, *, n_taps: int, shape: tuple[int, int, int], seed: int = 0) -> Path:
    """Write a synthetic uint16 zarr sequence (noisy fluid with dark discs) tap by tap."""
    import numpy as np

    from tapjump.acquisition.writers import write_sequence

    rng = np.random.default_rng(seed)
    z, y, x = shape
    yy, xx = np.mgrid[:y, :x]
    mask = ((yy % 64 - 32) ** 2 + (xx % 64 - 32) ** 2) < 25**2

    def images():
        for t in range(n_taps):
            img = rng.poisson(100, size=shape).astype(np.uint16)
            img[:, mask] //= 10
            yield img

    return write_sequence(path, images(), taps=range(n_taps), voxel_um=(24.0, 12.0, 12.0), format="zarr")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--gb", type=float, default=2.0, help="uncompressed size of the sequence in GiB (default 2)")
    p.add_argument("--shape", default="128,512,512", help="stack shape Z,Y,X (default 128,512,512 uint16: 64 MiB)")
    p.add_argument("--dir", help="where to write the test sequence (default: a temporary folder)")
    p.add_argument("--repeat", type=int, default=3, help="measurements to take (median reported)")
    p.add_argument("--json", help="also save the figures to this JSON file")


def run(args) -> int:
    import platform
    import shutil
    import statistics

    shape = tuple(int(v) for v in args.shape.split(","))
    stack = 2 * shape[0] * shape[1] * shape[2]
    n_taps = max(1, round(args.gb * 2**30 / stack))
    tmp = Path(tempfile.mkdtemp(prefix="tapjump-bench-io-", dir=args.dir))
    try:
        t0 = time.perf_counter()
        path = make_sequence(tmp / "bench.zarr", n_taps=n_taps, shape=shape)
        t_write = time.perf_counter() - t0
        runs = [measure_read(path) for _ in range(args.repeat)]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    inc = statistics.median(r["increase_stacks"] for r in runs)
    thr = statistics.median(r["throughput_mb_s"] for r in runs)
    report = {
        "date": time.strftime("%Y-%m-%d"), "machine": f"{platform.node()} ({os.cpu_count()} cores)",
        "n_taps": n_taps, "stack_mib": stack / 2**20, "total_gib": n_taps * stack / 2**30,
        "write_seconds": t_write, "peak_rss_increase_stacks_median": inc,
        "peak_rss_increase_mib": [(r["peak_rss"] - r["baseline_rss"]) / 2**20 for r in runs],
        "read_mib_per_s_median": thr,
    }
    print(f"zarr sequence: {n_taps} taps x {shape} uint16 = {report['total_gib']:.2f} GiB "
          f"(written in {t_write:.1f} s)")
    print(f"reading tap by tap: peak RSS above the post-import baseline = {inc:.2f} stacks "
          f"(median of {len(runs)}; {', '.join(f'{v:.0f}' for v in report['peak_rss_increase_mib'])} MiB; "
          f"one stack = {stack / 2**20:.0f} MiB), {thr:.0f} MiB/s")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0
