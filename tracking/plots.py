"""Pictures of what the tracker found: detections drawn over slices."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["overlay_slices"]


def overlay_slices(image, beads, *, voxel_um, origin_um, path, n_slices: int = 6, title: str = "") -> Path:
    """Draw each bead's section circle, radius sqrt(R^2 - (z - z0)^2), over evenly spaced slices.

    Parameters
    ----------
    image : ndarray (Z, Y, X) or (Y, X)
        One tap (a single section is drawn in one panel).
    beads : DataFrame
        ``x_um, y_um, z_um, r_um`` (positions table rows of that tap).
    voxel_um, origin_um : tuple of 3 float
        Grid geometry, micrometres.
    path : path-like
        PNG to write (atomically).
    n_slices : int
        Number of slices shown.

    Returns
    -------
    pathlib.Path
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    from tapjump.files import atomic_path

    img = np.asarray(image)
    section = img.ndim == 2
    if section:      # a single section at z = origin_um[0]: one panel
        img = img[None]
    ks = np.unique(np.linspace(0, img.shape[0] - 1, n_slices + 2).round().astype(int)[1:-1])
    dz, dy, dx = voxel_um
    oz, oy, ox = origin_um
    if section:
        dz, ks = 0.0, np.array([0])
    cols = min(3, len(ks))
    rows = math.ceil(len(ks) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4 * rows), squeeze=False)
    extent = (ox - dx / 2, ox + dx * (img.shape[2] - 0.5), oy + dy * (img.shape[1] - 0.5), oy - dy / 2)
    for ax, k in zip(axes.ravel(), ks):
        z = oz + k * dz
        ax.imshow(img[k], cmap="gray", extent=extent, interpolation="nearest")
        n_cut = 0
        for b in beads.itertuples():
            h = z - b.z_um
            if abs(h) < b.r_um:
                r = math.sqrt(b.r_um**2 - h * h)
                ax.add_patch(Circle((b.x_um, b.y_um), r, fill=False, color="tab:red" if h > 0 else "tab:cyan", lw=1.0))
                ax.plot(b.x_um, b.y_um, "+", color="yellow", ms=4)
                n_cut += 1
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_title(f"slice {k} (z = {z:.1f} µm): {n_cut} beads", fontsize=9)
        ax.set_xlabel("x (µm)")
        ax.set_ylabel("y (µm)")
    for ax in axes.ravel()[len(ks):]:
        ax.axis("off")
    fig.suptitle(title or "tapjump detections (red: centre below the slice, cyan: above)", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path
