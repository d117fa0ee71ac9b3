"""From a folder of per-tap TIFF stacks to a jump catalogue and a figure.

Usage::

    python examples/track_folder.py TAPS_DIR OUT_DIR [--voxel-um DZ,DY,DX] [--diameter-um D]

``TAPS_DIR`` is a folder with one TIFF stack per tap (``tap_0000.tif``, ``tap_0001.tif``, ...;
image 0 is the packing before the first tap).  Any folder ``tapjump demo`` or ``tapjump render``
wrote works too (``tapjump-demo/seq`` after ``tapjump demo``).  The voxel size and the bead
diameter come from the files' metadata or a ``sequence.json`` beside them; give them on the command
line where the files lack them.

The script

1. opens the folder lazily (:func:`tapjump.acquisition.open_sequence`),
2. tracks every bead through every tap (:func:`tapjump.tracking.track`, which writes
   ``OUT_DIR/positions.parquet``, ``OUT_DIR/jumps.parquet`` and ``OUT_DIR/run.json``),
3. prints the jump catalogue, and
4. draws every bead's displacement per tap, with the catalogued jumps marked, into
   ``OUT_DIR/displacements.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402 - after choosing the file backend
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

import tapjump.acquisition  # noqa: E402
import tapjump.tracking  # noqa: E402


def displacements(positions: pd.DataFrame, diameter_um: float) -> pd.DataFrame:
    """Each bead's displacement between consecutive taps, in micrometres and in diameters D."""
    p = positions.sort_values(["particle", "tap"])
    step = p.groupby("particle")[["tap", "x_um", "y_um", "z_um"]].diff()
    ok = step["tap"] == 1
    d = pd.DataFrame({"tap": p["tap"][ok], "particle": p["particle"][ok],
                      "d_um": np.sqrt((step.loc[ok, ["x_um", "y_um", "z_um"]] ** 2).sum(axis=1))})
    d["d_D"] = d["d_um"] / diameter_um
    return d


def plot_displacements(disp: pd.DataFrame, jumps: pd.DataFrame, path: Path) -> Path:
    """Displacement per tap of every bead (log scale), catalogued jumps in red."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.scatter(disp["tap"], disp["d_D"].clip(lower=1e-5), s=4, color="0.4", label="every bead, every tap")
    if len(jumps):
        ax.scatter(jumps["tap"], jumps["d_D"], s=40, color="tab:red", label="catalogued jumps")
    ax.set_yscale("log")
    ax.set_xlabel("tap")
    ax.set_ylabel("displacement since the previous tap (D)")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("taps", type=Path, help="folder of per-tap TIFF stacks")
    parser.add_argument("out", type=Path, help="output folder (created; rerun to resume)")
    parser.add_argument("--voxel-um", help="voxel size DZ,DY,DX in micrometres, where the files lack it")
    parser.add_argument("--diameter-um", type=float, help="bead diameter in micrometres, where the files lack it")
    args = parser.parse_args(argv)

    voxel = tuple(float(v) for v in args.voxel_um.split(",")) if args.voxel_um else None
    seq = tapjump.acquisition.open_sequence(args.taps, voxel_um=voxel, diameter_um=args.diameter_um)
    print(f"{len(seq)} taps of {seq.shape} voxels, voxel {seq.voxel_um} um, beads of {seq.diameter_um} um")

    result = tapjump.tracking.track(seq, args.out, progress=False)
    jumps = result.jumps
    print(f"{result.positions['particle'].nunique()} beads tracked; {len(jumps)} jumps catalogued")
    for row in jumps.itertuples():
        print(f"  tap {row.tap}, bead {row.particle}: {row.d_D:.2f} D, dz {row.dz_um:+.0f} um")

    disp = displacements(result.positions, result.run["diameter_um"])
    figure = plot_displacements(disp, jumps, args.out / "displacements.png")
    print(f"wrote {args.out / 'jumps.parquet'} and {figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
