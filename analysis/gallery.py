"""The jump gallery: slices through each jumping bead before and after its tap, and its trajectory.

One PNG per catalogued jump (the paper's figs. 1 and 3 side by side):

* left, two by two: horizontal slices at the bead's height before the jump (top) and after it
  (bottom), in the image before the tap (left) and after it (right) (for single-section sequences,
  one row: the section before and after); the jumping bead's section
  circle in red (solid where it is in that image, dashed where it was or will be), its neighbours'
  (beads within 1.6 D) in cyan, an arrow from the old to the new centre;
* right: its x, y, z relative to the position before the jump, in D, over ``gallery_taps`` taps on
  each side, the jump tap marked.

Plus a contact sheet with one thumbnail per jump (the slice at the height after the jump in the
image after the tap).  Without images (a simulation run) only the trajectory panels are drawn.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["jump_figure", "gallery", "contact_sheet", "crop_slice"]

_NEIGHBOUR_D = 1.6
_HALF_D = 1.6       # half width of the slice crops, D


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


class _Images:
    """The two images around each jump, read lazily, a few kept."""

    def __init__(self, seq):
        self.seq = seq
        self.cache: dict[int, np.ndarray] = {}

    def get(self, tap: int):
        if self.seq is None:
            return None
        if tap not in self.cache:
            try:
                img = self.seq.tap(int(tap))
            except KeyError:
                return None
            if len(self.cache) >= 4:
                self.cache.pop(next(iter(self.cache)))
            self.cache[tap] = np.asarray(img)
        return self.cache[tap]


def _slice(seq, img, z_um):
    """(2D slice, its height µm) of a stack at the height nearest ``z_um``; sections are returned whole."""
    if img.ndim == 2:
        return img, float(seq.origin_um[0])
    dz, oz = seq.voxel_um[0], seq.origin_um[0]
    k = int(np.clip(round((z_um - oz) / dz), 0, img.shape[0] - 1))
    return img[k], oz + k * dz


def crop_slice(seq, img, z_um, centre_xy, half_um):
    """The horizontal slice nearest ``z_um`` cropped to ``centre_xy ± half_um``.

    Parameters
    ----------
    seq : tapjump.acquisition.TapSequence
        For the voxel size and origin.
    img : numpy.ndarray
        One image (Z, Y, X), or a section (Y, X).
    z_um : float
        Height, µm (ignored for sections).
    centre_xy : (float, float)
        Centre of the crop (x, y), µm.
    half_um : float
        Half width of the crop, µm (clipped at the image border).

    Returns
    -------
    (numpy.ndarray, tuple, float)
        The crop (Y, X), its matplotlib extent (x0, x1, y1, y0) µm, and the slice height, µm.
    """
    sl, zs = _slice(seq, img, z_um)
    _, dy, dx = seq.voxel_um
    _, oy, ox = seq.origin_um
    cx, cy = centre_xy
    i0 = int(np.clip(math.floor((cx - half_um - ox) / dx), 0, sl.shape[1] - 1))
    i1 = int(np.clip(math.ceil((cx + half_um - ox) / dx) + 1, i0 + 1, sl.shape[1]))
    j0 = int(np.clip(math.floor((cy - half_um - oy) / dy), 0, sl.shape[0] - 1))
    j1 = int(np.clip(math.ceil((cy + half_um - oy) / dy) + 1, j0 + 1, sl.shape[0]))
    ext = (ox + (i0 - 0.5) * dx, ox + (i1 - 0.5) * dx, oy + (j1 - 0.5) * dy, oy + (j0 - 0.5) * dy)
    return sl[j0:j1, i0:i1], ext, zs


def _draw_slice(ax, seq, img, z_um, centre_xy, beads, jumper, *, R, title, thumb=False):
    from matplotlib.patches import Circle

    crop, ext, zs = crop_slice(seq, img, z_um, centre_xy, _HALF_D * 2 * R)
    crop = crop.astype(float)
    lo, hi = np.percentile(crop, [1, 99.5]) if crop.size else (0, 1)
    ax.imshow(crop, cmap="gray", vmin=lo, vmax=hi if hi > lo else lo + 1, extent=ext, interpolation="nearest")

    def circle(x, y, z, **kw):
        h = zs - z
        if abs(h) < R:
            ax.add_patch(Circle((x, y), math.sqrt(R * R - h * h), fill=False, **kw))

    for b in beads.itertuples():
        circle(b.x_um, b.y_um, b.z_um, color="tab:cyan", lw=0.6 if thumb else 0.9)
    (xb, yb, zb), (xa, ya, za), present = jumper
    circle(xb, yb, zb, color="tab:red", lw=1.4, ls="-" if present == "before" else "--")
    circle(xa, ya, za, color="tab:red", lw=1.4, ls="-" if present == "after" else "--")
    ax.annotate("", xy=(xa, ya), xytext=(xb, yb),
                arrowprops=dict(arrowstyle="->", color="yellow", lw=1.2 if thumb else 1.5))
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.set_title(title if thumb else f"{title}\nslice z = {zs:.0f} µm", fontsize=7 if thumb else 8)
    if thumb:
        ax.set_xticks([])
        ax.set_yticks([])
    else:
        ax.tick_params(labelsize=6)
        ax.set_xlabel("x (µm)", fontsize=7)
        ax.set_ylabel("y (µm)", fontsize=7)


def _neighbours(positions_tap: pd.DataFrame, particle, xyz, R):
    p = positions_tap
    d = np.sqrt((p["x_um"] - xyz[0]) ** 2 + (p["y_um"] - xyz[1]) ** 2 + (p["z_um"] - xyz[2]) ** 2)
    return p[(d < _NEIGHBOUR_D * 2 * R) & (p["particle"] != particle)]


def _trajectory(ax, positions: pd.DataFrame, j, *, D, taps_around):
    t = int(j.tap)
    tr = positions[(positions["particle"] == j.particle) & (positions["tap"] >= t - 1 - taps_around)
                   & (positions["tap"] <= t + taps_around)].sort_values("tap")
    ref = np.array([j.x_before_um, j.y_before_um, j.z_before_um])
    for c, col, name in zip(("tab:blue", "tab:orange", "tab:green"), ("x_um", "y_um", "z_um"), "xyz"):
        ax.plot(tr["tap"], (tr[col] - ref["xyz".index(name)]) / D, ".-", color=c, ms=3, lw=1, label=name)
    ax.axvline(t - 0.5, color="tab:red", lw=0.8, ls=":")
    ax.set_xlabel("tap", fontsize=8)
    ax.set_ylabel("position - position before the jump (D)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7, loc="best")
    if len(tr):
        ax.set_title(f"trajectory, taps {int(tr['tap'].min())}..{int(tr['tap'].max())}", fontsize=8)


def jump_figure(j, positions: pd.DataFrame, *, seq=None, images=None, diameter_um: float, taps_around: int = 10,
                path) -> Path:
    """Draw one jump (slices before/after and trajectory) and save it as a PNG, atomically.

    Parameters
    ----------
    j : namedtuple or pandas.Series
        Catalogue row: ``tap, particle, x_um, y_um, z_um, x_before_um, y_before_um, z_before_um, d_D``.
    positions : pandas.DataFrame
        Every bead's positions (``tap, particle, x_um, y_um, z_um``, µm).
    seq : tapjump.acquisition.TapSequence, optional
        The images; None draws the trajectory only.
    images : object, optional
        Image cache shared between jumps (internal).
    diameter_um : float
        Bead diameter D, µm.
    taps_around : int
        Taps drawn on each side of the jump.
    path : path-like
        PNG to write.

    Returns
    -------
    pathlib.Path
    """
    from tapjump.files import atomic_path

    plt = _mpl()
    R = 0.5 * diameter_um
    t = int(j.tap)
    before = np.array([j.x_before_um, j.y_before_um, j.z_before_um], float)
    after = np.array([j.x_um, j.y_um, j.z_um], float)
    images = images if images is not None else _Images(seq)
    img0, img1 = images.get(t - 1), images.get(t)
    have = img0 is not None and img1 is not None
    if have:
        section = img0.ndim == 2          # one horizontal section per tap: one row
        heights = (("", before[2]),) if section else (("before", before[2]), ("after", after[2]))
        fig = plt.figure(figsize=(10.5, 3.6 if section else 6.2))
        gs = fig.add_gridspec(len(heights), 3, width_ratios=(1, 1, 1.25))
        pt = {tt: positions[positions["tap"] == tt] for tt in (t - 1, t)}
        centre = 0.5 * (before[:2] + after[:2])
        for r, (zname, z) in enumerate(heights):
            for c, (tt, img, present) in enumerate(((t - 1, img0, "before"), (t, img1, "after"))):
                ax = fig.add_subplot(gs[r, c])
                nb = _neighbours(pt[tt], j.particle, before if present == "before" else after, R)
                _draw_slice(ax, seq, img, z, centre, nb, (before, after, present), R=R,
                            title=f"image {tt} ({'before' if present == 'before' else 'after'} tap {t})"
                                  + ("" if section else f", at height {zname}"))
        tax = fig.add_subplot(gs[:, 2])
    else:
        fig, tax = plt.subplots(figsize=(5.5, 4.2))
    _trajectory(tax, positions, j, D=diameter_um, taps_around=taps_around)
    dz = (after[2] - before[2]) / diameter_um
    note = "" if have else " (no images: trajectory only)"
    fig.suptitle(f"jump of particle {int(j.particle)} at tap {t}: {float(j.d_D):.3f} D, dz = {dz:+.3f} D{note}",
                 fontsize=10)
    if have:   # a fixed layout: tight_layout took half the time of a gallery
        fig.subplots_adjust(left=0.07, right=0.98, bottom=0.16 if section else 0.08, top=0.8 if section else 0.87,
                            wspace=0.4, hspace=0.5)
    else:
        fig.subplots_adjust(left=0.15, right=0.97, bottom=0.12, top=0.85)
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    return path


def contact_sheet(catalogue: pd.DataFrame, positions: pd.DataFrame, *, seq, diameter_um: float, path,
                  images=None, cols: int = 6, max_thumbs: int = 60) -> Path | None:
    """All jumps on one page: the slice at the height after each jump, image after its tap.

    Parameters
    ----------
    catalogue : pandas.DataFrame
        Jumps to draw (catalogue columns).
    positions : pandas.DataFrame
        Every bead's positions, µm.
    seq : tapjump.acquisition.TapSequence or None
        The images (None: no sheet, returns None).
    diameter_um : float
        Bead diameter D, µm.
    path : path-like
        PNG to write.
    images : object, optional
        Image cache (internal).
    cols : int
        Thumbnails per row.
    max_thumbs : int
        At most this many thumbnails (the first ones of ``catalogue``; the title says how many of how many).

    Returns
    -------
    pathlib.Path or None
    """
    from tapjump.files import atomic_path

    if seq is None or len(catalogue) == 0:
        return None
    plt = _mpl()
    R = 0.5 * diameter_um
    images = images if images is not None else _Images(seq)
    n_all = len(catalogue)
    catalogue = catalogue.iloc[:max_thumbs]
    n = len(catalogue)
    cols = min(cols, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.1 * cols, 2.3 * rows), squeeze=False)
    for ax, j in zip(axes.ravel(), catalogue.itertuples()):
        t = int(j.tap)
        img = images.get(t)
        before = np.array([j.x_before_um, j.y_before_um, j.z_before_um], float)
        after = np.array([j.x_um, j.y_um, j.z_um], float)
        if img is None:
            ax.text(0.5, 0.5, f"tap {t}: no image", ha="center", va="center", fontsize=7)
            ax.axis("off")
            continue
        nb = _neighbours(positions[positions["tap"] == t], j.particle, after, R)
        _draw_slice(ax, seq, img, after[2], 0.5 * (before[:2] + after[:2]), nb, (before, after, "after"), R=R,
                    title=f"t{t} p{int(j.particle)} {float(j.d_D):.2f} D", thumb=True)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    shown = f"{n} jumps" if n == n_all else f"the first {n} of {n_all} jumps"
    fig.suptitle(f"{shown}: slice at the new height, image after the tap (red dashed: before, solid: after)",
                 fontsize=9)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    return path


def gallery(catalogue: pd.DataFrame, positions: pd.DataFrame, out_dir, *, seq=None, diameter_um: float,
            taps_around: int = 10, max_jumps: int | None = None, progress: bool = False) -> pd.DataFrame:
    """One PNG per jump and a contact sheet, in ``out_dir``.

    Parameters
    ----------
    catalogue : pandas.DataFrame
        Jumps (``tap, particle, x_um, y_um, z_um, x_before_um, y_before_um, z_before_um, d_D``;
        ordered by ``score`` where it has one, else by ``d_D``, largest first).
    positions : pandas.DataFrame
        Every bead's positions, µm.
    out_dir : path-like
        Folder of the PNGs (created).
    seq : tapjump.acquisition.TapSequence, optional
        The images (None: trajectories only, no contact sheet).
    diameter_um : float
        Bead diameter D, µm.
    taps_around : int
        Taps on each side in the trajectory panels.
    max_jumps : int, optional
        Draw at most this many.
    progress : bool
        Progress bar over jumps.

    Returns
    -------
    pandas.DataFrame
        ``tap, particle, x_um, y_um, z_um, d_D, png`` (file name in ``out_dir``), and the contact
        sheet as ``attrs["contact_sheet"]`` (None without images).
    """
    from tqdm.auto import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    key = "score" if "score" in catalogue.columns else "d_D"
    cat = catalogue.sort_values(key, ascending=False).reset_index(drop=True)
    if max_jumps is not None:
        cat = cat.iloc[:max_jumps]
    images = _Images(seq)
    rows = []
    for j in tqdm(list(cat.itertuples()), desc="gallery", unit="jump", disable=not progress):
        name = f"jump_t{int(j.tap):06d}_p{int(j.particle)}.png"
        jump_figure(j, positions, seq=seq, images=images, diameter_um=diameter_um, taps_around=taps_around,
                    path=out_dir / name)
        rows.append((int(j.tap), int(j.particle), j.x_um, j.y_um, j.z_um, float(j.d_D), name))
    res = pd.DataFrame(rows, columns=["tap", "particle", "x_um", "y_um", "z_um", "d_D", "png"])
    sheet = contact_sheet(cat, positions, seq=seq, diameter_um=diameter_um, path=out_dir / "contact_sheet.png",
                          images=images)
    res.attrs["contact_sheet"] = None if sheet is None else sheet.name
    return res
