"""The napari plugin: open a tapjump folder as layers, and step through its jumps.

Declared by ``napari.yaml`` (npe2) in this package.  ``napari DIR`` (or dropping the folder on the
window) calls :func:`get_reader`; ``tapjump view DIR`` opens the same layers with the
:class:`JumpWidget` docked.  The layers are built by :func:`tapjump.analysis.view.layer_data`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from tapjump.errors import ParameterError

from .io import load_experiment, open_images
from .view import NAPARI_MISSING, layer_data, section_points

__all__ = ["JumpWidget", "get_reader", "read_folder", "view"]

_MARKERS = ("positions.parquet", "truth.parquet", "positions.zarr")


def get_reader(path):
    """napari's reader hook: a function that reads ``path`` when it is a tapjump folder, else None."""
    if isinstance(path, (list, tuple)):
        if len(path) != 1:
            return None
        path = path[0]
    p = Path(path)
    if p.is_dir() and any((p / m).exists() for m in _MARKERS):
        return read_folder
    return None


def read_folder(path) -> list:
    """The layers of a tapjump folder as napari layer data tuples (see :func:`tapjump.analysis.view.layer_data`)."""
    if isinstance(path, (list, tuple)):
        path = path[0]
    exp = load_experiment(path)
    seq = open_images(exp.sequence_path, exp.reading) if exp.sequence_path is not None else None
    truth = None
    if exp.kind == "tracked" and exp.sequence_path is not None and (Path(exp.sequence_path) / "truth.parquet").is_file():
        truth = pd.read_parquet(Path(exp.sequence_path) / "truth.parquet")
    return layer_data(exp.positions, seq=seq, catalogue=exp.catalogue, diameter_um=exp.diameter_um, truth=truth)


def JumpWidget(viewer):   # a callable named like a class: napari widget contributions are
    """A dock widget listing the jumps of the open folder; a click goes to the jump and shows its catalogue row.

    While it is open, a "sections" layer rings each bead the shown slice cuts with its section
    (diameter 2 sqrt(R^2 - h^2) at distance h from the centre), redrawn as the slice or tap changes.

    Parameters
    ----------
    viewer : napari.Viewer

    Returns
    -------
    qtpy.QtWidgets.QWidget
    """
    from qtpy.QtWidgets import QLabel, QListWidget, QVBoxLayout, QWidget

    class _Jumps(QWidget):
        def __init__(self, viewer):
            super().__init__()
            self.viewer = viewer
            self.list = QListWidget()
            self.label = QLabel("click a jump")
            self.label.setWordWrap(True)
            self.setMaximumWidth(360)
            lay = QVBoxLayout(self)
            lay.addWidget(self.list)
            lay.addWidget(self.label)
            self.rows = []
            self.sections = None
            self.refresh()
            self.list.currentRowChanged.connect(self.go)
            viewer.layers.events.inserted.connect(lambda e: self.refresh())
            viewer.dims.events.point.connect(lambda e: self.draw_sections())
            self.draw_sections()

        def draw_sections(self):
            beads = next((lyr for lyr in self.viewer.layers if lyr.name == "beads"), None)
            if beads is None or beads.data.shape[1] != 4 or "r_um" not in beads.features:
                return
            point = self.viewer.dims.point
            pts, size = section_points(beads.data, beads.features["r_um"].to_numpy(float), point[0], point[1])
            if self.sections is None or self.sections not in self.viewer.layers:
                self.sections = self.viewer.add_points(pts, size=size if len(size) else 1.0, name="sections",
                                                       face_color="transparent", border_color="yellow",
                                                       border_width=3, border_width_is_relative=False)
                self.viewer.layers.selection.active = beads
            else:
                self.sections.data = pts
                if len(size):
                    self.sections.size = size
            self.sections_size = np.asarray(size)

        def refresh(self):
            layer = next((lyr for lyr in self.viewer.layers if lyr.name == "jumps"), None)
            self.rows = list(layer.metadata.get("catalogue", [])) if layer is not None else []
            self.list.clear()
            for r in self.rows:
                self.list.addItem(f"tap {int(r['tap'])}, bead {int(r['particle'])}: {r['d_D']:.2f} D"
                                  + (" (down)" if r.get("dz_um", 0) < 0 else ""))

        def go(self, i):
            if not 0 <= i < len(self.rows):
                return
            r = self.rows[i]
            dims = self.viewer.dims
            step = list(dims.point)
            step[0] = float(r["frame"])
            if len(step) == 4:   # the slice through the bead's centre after the jump, where the arrow ends
                step[1] = float(r["z_um"])
            dims.point = tuple(step)
            self.label.setText(", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}"
                                         for k, v in r.items()))
            self.current = r

    return _Jumps(viewer)


def view(path, *, sequence=None, block: bool = True):
    """Open a tapjump folder's images, beads, tracks and jumps in a napari window, with the jump list docked.

    Parameters
    ----------
    path : path-like
        Output folder of ``tapjump track`` (or what :func:`tapjump.analysis.load_experiment` reads).
    sequence : path-like, optional
        The images, when not where the tracker's ``run.json`` says.
    block : bool
        Run napari's event loop until the window is closed (False: return the viewer at once).

    Returns
    -------
    napari.Viewer

    Raises
    ------
    ParameterError
        When napari is not installed (the message says how to install it).
    """
    try:
        import napari
    except ImportError:
        raise ParameterError(NAPARI_MISSING) from None
    exp = load_experiment(path, sequence=sequence)
    seq = open_images(exp.sequence_path, exp.reading) if exp.sequence_path is not None else None
    truth = None
    if exp.kind == "tracked" and exp.sequence_path is not None and (exp.sequence_path / "truth.parquet").is_file():
        truth = pd.read_parquet(exp.sequence_path / "truth.parquet")
    viewer = napari.Viewer(title=f"tapjump: {exp.path}")
    for data, kw, kind in layer_data(exp.positions, seq=seq, catalogue=exp.catalogue, diameter_um=exp.diameter_um,
                                     truth=truth):
        getattr(viewer, f"add_{kind}")(data, **kw)
    viewer.window.add_dock_widget(JumpWidget(viewer), name="jumps", area="right")
    if block:
        napari.run()
    return viewer
