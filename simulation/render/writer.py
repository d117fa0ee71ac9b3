"""A rendered sequence on disk: per-tap images, ``sequence.json``, ``truth.parquet`` and ``render.json``."""

from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd

from tapjump.errors import ParameterError

from .jumps import choose_around_jumps
from .model import _check_beads, _disc_rect_area_np, _image_grid, render_image, sphere_box_fraction
from .params import RenderParams
from .sources import PositionSource, load_positions
from .window import Window, _axis, _placed, default_window, window_centre_yx

__all__ = ["render_sequence", "parse_taps"]


def _truth_rows(tap, ids, copy, c, r, params: RenderParams, window: Window, disp: pd.Series | None):
    """Truth of one image; ``disp`` maps particle -> displacement since the previous image, in D."""
    if params.section_z_um is None:
        (nz, ny, nx), origin = window.grid(params.voxel_um)
        lo = tuple(o - 0.5 * d for o, d in zip(origin, params.voxel_um))
        hi = tuple(a + n * d for a, n, d in zip(lo, (nz, ny, nx), params.voxel_um))
        vis = sphere_box_fraction(c, r, lo, hi)
    else:
        h = params.section_z_um - c[:, 0]
        rap = np.sqrt(np.maximum(r ** 2 - h ** 2, 0.0))
        (_, ny, nx), (_, oy, ox) = Window(window.x_um, window.y_um, (0.0, 1.0)).grid((1.0,) + tuple(params.voxel_um[1:]))
        y0, x0 = oy - 0.5 * params.voxel_um[1], ox - 0.5 * params.voxel_um[2]
        y1, x1 = y0 + ny * params.voxel_um[1], x0 + nx * params.voxel_um[2]
        area = _disc_rect_area_np(x0 - c[:, 2], x1 - c[:, 2], y0 - c[:, 1], y1 - c[:, 1], rap)
        vis = np.where(rap > 0, area / np.maximum(np.pi * rap ** 2, 1e-300), 0.0)
    keep = vis > 0
    ids, copy, c, r, vis = ids[keep], copy[keep], c[keep], r[keep], vis[keep]
    d = np.full(len(ids), np.nan) if disp is None else disp.reindex(ids).to_numpy(float)
    df = pd.DataFrame({
        "tap": np.full(len(ids), int(tap), np.int64), "particle": ids.astype(np.int64),
        "x_um": c[:, 2], "y_um": c[:, 1], "z_um": c[:, 0], "r_um": r, "visible": vis, "d_D": d,
        "jumped": np.nan_to_num(d, nan=0.0) >= params.jump_threshold_D, "copy": copy,
    })
    if params.section_z_um is not None:
        df["r_apparent_um"] = np.sqrt(np.maximum(r ** 2 - (params.section_z_um - c[:, 0]) ** 2, 0.0))
        df["above"] = c[:, 0] > params.section_z_um
    return df


def parse_taps(spec: str, available) -> list[int]:
    """Taps from ``"a:b"`` (half-open), ``"a:b:s"`` or ``"3,5,9"`` among the ``available`` ones."""
    avail = [int(t) for t in available]
    try:
        if ":" in spec:
            parts = [p.strip() for p in spec.split(":")]
            a = int(parts[0]) if parts[0] else avail[0]
            b = int(parts[1]) if len(parts) > 1 and parts[1] else avail[-1] + 1
            s = int(parts[2]) if len(parts) > 2 and parts[2] else 1
            want = list(range(a, b, s))
        else:
            want = [int(p) for p in spec.split(",") if p.strip()]
    except ValueError:
        raise ParameterError(f"--taps {spec!r}: write a range a:b (half-open), a:b:step or a list 3,5,9") from None
    aset = set(avail)
    missing = [t for t in want if t not in aset]
    if missing:
        raise ParameterError(f"--taps {spec!r}: taps {missing[:5]} are not stored (stored {avail[0]}..{avail[-1]})")
    if not want:
        raise ParameterError(f"--taps {spec!r} selects no taps")
    return want


def render_sequence(source, out, *, params: RenderParams, window: Window | None = None, taps=None,
                    around_jumps: int | None = None, min_taps: int | None = None, format: str = "tiff-folder",
                    compression: str | None = None, overwrite: bool = False, progress=None) -> Path:
    """Render a tap sequence and its ground truth into one directory, atomically.

    Parameters
    ----------
    source : path-like, pandas.DataFrame or PositionSource
        Simulation run directory or positions table (see :func:`load_positions`).
    out : path-like
        Output sequence directory (per-tap TIFFs, ``sequence.json``,
        ``truth.parquet``, ``render.json`` with every parameter).
    params : RenderParams
        Image model.
    window : Window, optional
        Imaged volume; default :func:`default_window`.
    taps : sequence of int or str, optional
        Taps to image (``"0:50"`` style strings accepted); default all stored.
    around_jumps : int, optional
        Place the container and choose the taps so that at least this many
        recorded jumps fall in the scored volume (searching within ``taps``
        when both are given).
    min_taps : int, optional
        With ``around_jumps``: image at least this many taps around the
        chosen jumps (see :func:`choose_around_jumps`).
    format, compression
        Passed to :func:`tapjump.acquisition.writers.write_sequence` (``compression``
        defaults to None: uncompressed TIFFs, memory-mappable and fast).
    overwrite : bool
        Replace this command's earlier output in ``out`` made from other
        inputs or parameters.  ``out`` must otherwise be new, empty, or this
        command's output with the same manifest (``tapjump.json``, see
        :mod:`tapjump.outputs`); anything else is refused.
    progress : callable, optional
        Called with (i, n) after each image.

    Returns
    -------
    pathlib.Path
        ``out``.

    Notes
    -----
    ``truth.parquet`` has one row per rendered bead image and tap: ``tap,
    particle, x_um, y_um, z_um, r_um`` (image frame), ``visible`` (fraction of
    the bead's volume inside the imaged box; for sections, of its apparent
    disc inside the field), ``d_D`` (displacement since the previous image of
    the sequence, from unwrapped positions; NaN on the first image),
    ``jumped`` (``d_D >= params.jump_threshold_D``), ``copy`` (0, or the
    index of the periodic image when the field of view shows a bead twice
    across the box's periodic edge), and for sections ``r_apparent_um`` and
    ``above`` (centre above the plane).  Beads outside the container or cut by
    its wall are neither rendered nor listed.
    """
    from tapjump.acquisition.writers import write_sequence
    from tapjump.files import atomic_path

    source_label = os.fspath(source) if isinstance(source, (str, os.PathLike)) else type(source).__name__
    if not isinstance(source, PositionSource):
        source = load_positions(source, diameter_um=params.diameter_um)
    if isinstance(taps, str):
        taps = parse_taps(taps, source.taps)
    jumps_info = None
    if around_jumps is not None:
        axis, taps, window, njumps = choose_around_jumps(source, int(around_jumps), params, window,
                                                         allowed_taps=taps, min_taps=min_taps)
        jumps_info = {"asked": int(around_jumps), "in_scored_volume": njumps}
        if params.container_diameter_um is not None and params.container_axis_yx_um is None:
            params = params.replace(container_axis_yx_um=axis)
    if taps is None:
        taps = [int(t) for t in source.taps]
    taps = [int(t) for t in taps]
    if window is None:
        window = default_window(source, taps, params)
    axis = None
    if params.container_diameter_um is not None:
        axis = _axis(source, params, window)
        params = params.replace(container_axis_yx_um=tuple(float(a) for a in axis))
    else:
        axis = window_centre_yx(window)
    shape, origin, spacing = _image_grid(params, window)  # fails early on empty / absurd images
    if params.section_z_um is not None:
        voxel = (math.nan, spacing[1], spacing[2])
        origin_out = (params.section_z_um, origin[1], origin[2])
    else:
        voxel, origin_out = spacing, origin
    # place and check every tap before rendering anything
    placed = []
    for t in taps:
        ids, copy, c, r = _placed(source, t, params, window, axis)
        _check_beads(c, r, params, f"tap {t}", ids=ids)
        placed.append((ids, copy, c, r))
    truth = []
    prev = None
    for t, (ids, copy, c, r) in zip(taps, placed):
        # displacements from the unwrapped positions: the same for every periodic copy
        pid, xyz, _ = source.frame(t)
        now = pd.DataFrame(xyz, index=pid)
        disp = None
        if prev is not None:
            diff = now - prev.reindex(now.index)
            disp = pd.Series(np.sqrt((diff.to_numpy() ** 2).sum(axis=1)) / params.diameter_um, index=now.index)
        truth.append(_truth_rows(t, ids, copy, c, r, params, window, disp))
        prev = now
    truth = pd.concat(truth, ignore_index=True)

    def images() -> Iterator[np.ndarray]:
        for n, (t, (ids, copy, c, r)) in enumerate(zip(taps, placed)):
            img = render_image(c, r, params, window, image_index=n, tap=t, check=False)
            if progress is not None:   # rendered (a writer need not ask for more after the last image)
                progress(n + 1, len(taps))
            yield img

    container = None
    if params.container_diameter_um is not None:
        container = {"kind": "cylinder", "diameter_um": params.container_diameter_um,
                     "axis_yx_um": [float(axis[0]), float(axis[1])]}
    provenance = {"renderer": "tapjump.simulation.render", "params": params.to_dict(), "window": window.to_dict(),
                  "source": source_label, "run": {k: source.meta[k] for k in ("N", "L", "seed", "version")
                                                   if k in source.meta},
                  "periodic_box_xy_um": list(source.box_xy_um) if source.box_xy_um else None}
    if jumps_info:
        provenance["around_jumps"] = jumps_info
    out = Path(out)
    from tapjump.outputs import claim_output, fingerprint, make_manifest, write_manifest

    src_path = Path(source_label) if isinstance(source_label, str) and Path(source_label).exists() else None
    content = hashlib.sha256()
    for ids, copy, c, r in placed:   # what is imaged: the exact identity of the positions, whatever the source
        for a in (ids, copy, c, r):
            content.update(np.ascontiguousarray(a).tobytes())
    manifest = make_manifest("render", {"source": source_label, "files": fingerprint(src_path) if src_path else None,
                                        "beads_sha256": content.hexdigest()},
                             {"params": params.to_dict(), "window": window.to_dict(), "taps": taps,
                              "format": format, "compression": compression})
    claim_output(out, manifest, overwrite=overwrite, inputs=[src_path] if src_path else [])
    with atomic_path(out, overwrite=True) as tmp:   # claim_output has checked that out may be replaced
        write_sequence(tmp, images(), taps=taps, voxel_um=voxel, origin_um=origin_out,
                       diameter_um=params.diameter_um, container=container, provenance=provenance,
                       format=format, overwrite=True, compression=compression, z_floor_um=params.floor_z_um)
        truth.to_parquet(tmp / "truth.parquet", index=False)
        params.save(tmp / "render.json")
        write_manifest(tmp, manifest)
    return out
