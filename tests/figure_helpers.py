"""Reading tapjump's figures back: PNG pixels, panel frames, colours and marker positions.

Shared by the tests that check what a figure shows (detections.png, validation.png, the jump gallery):
the size in pixels, the panels found from their spines, and data drawn at the pixel positions computed
from the axis limits the producing code sets.
"""

from __future__ import annotations

import numpy as np


def read_rgb(path):
    """The PNG's RGB pixels, floats in [0, 1], (rows, columns, 3)."""
    import matplotlib.image as mpimg

    return np.asarray(mpimg.imread(path), float)[..., :3]


def hue_mask(rgb, name, dh=0.03):
    """Pixels of the hue of matplotlib colour ``name`` (antialiased onto white, black or grey: same hue)."""
    from matplotlib.colors import rgb_to_hsv, to_rgb

    hsv, want = rgb_to_hsv(np.clip(rgb, 0, 1)), rgb_to_hsv(np.array(to_rgb(name)))
    d = np.abs(hsv[..., 0] - want[0])
    return (np.minimum(d, 1 - d) < dh) & (hsv[..., 1] > 0.35) & (hsv[..., 2] > 0.2)


def axes_boxes(rgb, min_px=40):
    """(top, bottom, left, right) pixel rows/columns of every axes frame (its four dark 1-px spines), row-major.

    A spine is a dark vertical run with white figure background beside it on the outside; two spines of the
    same height joined by dark rows at top and bottom make a frame (tick marks and data do not).
    """
    dark = rgb.max(axis=2) < 0.35
    white = rgb.min(axis=2) > 0.99
    pad = np.zeros((1, dark.shape[1]), np.int8)
    edges = np.diff(np.vstack([pad, dark.astype(np.int8), pad]), axis=0)
    runs = []
    for c in range(1, dark.shape[1] - 1):
        for a, b in zip(np.flatnonzero(edges[:, c] == 1), np.flatnonzero(edges[:, c] == -1) - 1):
            if b - a >= min_px:
                runs.append((c, a, b))
    lefts = [(c, a, b) for c, a, b in runs if white[a:b + 1, max(c - 2, 0):c].any(axis=1).mean() > 0.8]
    rights = [(c, a, b) for c, a, b in runs if white[a:b + 1, c + 1:c + 3].any(axis=1).mean() > 0.8]
    boxes = set()
    for l, t1, b1 in lefts:
        for r, t2, b2 in rights:
            if r - l >= min_px and abs(t1 - t2) <= 6 and abs(b1 - b2) <= 6:
                rows = [k for k in range(min(t1, t2), max(b1, b2) + 1) if dark[k, l:r + 1].mean() > 0.95]
                if rows and rows[-1] - rows[0] >= min_px:
                    boxes.add((rows[0], rows[-1], l, r))
    return sorted(boxes, key=lambda x: (x[0] // 20, x[2]))


def to_px(box, xlim, ylim, x, y):
    """(row, column) of data point (x, y) in an axes frame with these limits (linear axes)."""
    top, bottom, left, right = box
    col = left + (x - xlim[0]) / (xlim[1] - xlim[0]) * (right - left)
    row = bottom + (y - ylim[0]) / (ylim[1] - ylim[0]) * (top - bottom)
    return row, col


def near(mask, row, col, tol=2):
    """True where ``mask`` has a pixel within ``tol`` pixels of (row, col)."""
    r, c = int(np.rint(row)), int(np.rint(col))
    return bool(mask[max(r - tol, 0):r + tol + 1, max(c - tol, 0):c + tol + 1].any())


def on_circle(mask, box, xlim, ylim, x, y, radius, n=24, tol=1):
    """Fraction of ``n`` points on the data circle (x, y, radius), those inside the frame, with a ``mask`` pixel
    within ``tol`` px."""
    top, bottom, left, right = box
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = [to_px(box, xlim, ylim, x + radius * np.cos(t), y + radius * np.sin(t)) for t in a]
    pts = [(i, j) for i, j in pts if top + 2 < i < bottom - 2 and left + 2 < j < right - 2]
    return np.mean([near(mask, i, j, tol) for i, j in pts]) if len(pts) >= n // 3 else 1.0


def check_detections(path, shape, beads, *, voxel_um, origin_um, n_slices=6, dpi=110):
    """detections.png (tracking/plots.py overlay_slices) shows each found bead where it is, on a dark disc.

    Panels: ``n_slices`` evenly spaced inner slices of the stack, three per row, 4 x 4 in each at ``dpi``,
    the slice drawn over its own extent (x right, y down).  In the panel of slice k, every bead the slice
    cuts (|z_k - z| < r) has a yellow + at its (x, y), a section circle of radius sqrt(r^2 - h^2) (red where
    its centre is below the slice, cyan above) and, where the slice is near its middle, dark image pixels
    inside; no + is drawn anywhere else.  Returns the index labels of the beads found marked.
    """
    import math

    rgb = read_rgb(path)
    ks = np.unique(np.linspace(0, shape[0] - 1, n_slices + 2).round().astype(int)[1:-1])
    cols = min(3, len(ks))
    rows = math.ceil(len(ks) / cols)
    assert rgb.shape[:2] == (4 * rows * dpi, 4 * cols * dpi)
    assert rgb.std() > 0.1                                           # not blank
    boxes = axes_boxes(rgb)
    assert len(boxes) == len(ks)                                     # one panel per slice
    (dz, dy, dx), (oz, oy, ox) = voxel_um, origin_um
    xlim = (ox - dx / 2, ox + dx * (shape[2] - 0.5))
    ylim = (oy + dy * (shape[1] - 0.5), oy - dy / 2)                 # y down, as the image
    yellow, below, above = hue_mask(rgb, "yellow"), hue_mask(rgb, "tab:red"), hue_mask(rgb, "tab:cyan")
    grey = np.ptp(rgb, axis=2) < 0.03
    level = rgb.mean(axis=2)
    marked = set()
    for box, k in zip(boxes, ks):
        top, bottom, left, right = box
        px = (right - left) / (xlim[1] - xlim[0])                    # pixels per micrometre
        z = oz + k * dz
        inner = grey[top + 2:bottom - 1, left + 2:right - 1]
        fluid = np.percentile(level[top + 2:bottom - 1, left + 2:right - 1][inner], 90)
        marks = []
        for b in beads.itertuples():
            h = z - b.z_um
            if abs(h) >= b.r_um:
                continue
            row, col = to_px(box, xlim, ylim, b.x_um, b.y_um)
            if not (top + 4 < row < bottom - 4 and left + 4 < col < right - 4):
                continue                                            # centre outside the picture: clipped
            marks.append((row, col))
            marked.add(b.Index)
            assert near(yellow, row, col), (k, b)
            r = math.sqrt(b.r_um**2 - h * h)
            if r * px > 6:
                assert on_circle(below if h > 0 else above, box, xlim, ylim, b.x_um, b.y_um, r) > 0.8, (k, b)
            if abs(h) < 0.5 * b.r_um:                                # the image is dark where the bead is
                a = np.linspace(0, 2 * np.pi, 12, endpoint=False)
                ring = [to_px(box, xlim, ylim, b.x_um + 0.5 * r * np.cos(t), b.y_um + 0.5 * r * np.sin(t)) for t in a]
                vals = [level[int(np.rint(i)), int(np.rint(j))] for i, j in ring if grey[int(np.rint(i)), int(np.rint(j))]]
                assert len(vals) >= 6 and np.median(vals) < 0.5 * fluid, (k, b)
        ys, xs = np.nonzero(yellow[top + 1:bottom, left + 1:right])
        for i, j in zip(ys + top + 1, xs + left + 1):               # no + where no bead was found
            assert marks and min(math.hypot(i - r0, j - c0) for r0, c0 in marks) < 6, (k, i, j)
    return marked
