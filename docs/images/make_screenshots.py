"""The screenshots of docs/viewer.md: tapjump view on the demo's tracked folder.

    tapjump demo --out DEMO
    xvfb-run -a -s "-screen 0 1600x1200x24" python docs/images/make_screenshots.py DEMO/track docs/images
"""
import sys, warnings
warnings.simplefilter("ignore")
import numpy as np, imageio
from qtpy.QtWidgets import QApplication
from tapjump.analysis.napari_plugin import view

trk, out = sys.argv[1], sys.argv[2]
v = view(trk, block=False)
v.window._qt_window.resize(1400, 900)
w = v.window._dock_widgets["jumps"].widget()
# 1) the jump: its tap, the slice through its centre, the widget row selected, zoomed on the bead
w.list.setCurrentRow(0)
r = w.current
v.reset_view()
z0 = v.camera.zoom
v.camera.center = (float(r["z_um"]), 0.5 * (float(r["y_um"]) + float(r["y_before_um"])),
                   0.5 * (float(r["x_um"]) + float(r["x_before_um"])))
v.camera.zoom = 2.5 * z0
for _ in range(5):
    QApplication.processEvents()
imageio.imwrite(f"{out}/napari_jump.png", v.screenshot(canvas_only=False, flash=False))
# 2) the stack with the detections of the first tap, a slice through the lowest layer
w.list.clearSelection()
v.dims.point = (0.0, 300.0, v.dims.point[2], v.dims.point[3])
v.reset_view()
for _ in range(5):
    QApplication.processEvents()
imageio.imwrite(f"{out}/napari_detections.png", v.screenshot(canvas_only=True, flash=False))
print("ok")
v.close()
