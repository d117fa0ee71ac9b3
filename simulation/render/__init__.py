"""Synthetic confocal stacks and sections of sphere packings, with exact ground truth.

Modules, one job each: :mod:`~tapjump.simulation.render.params` (:class:`RenderParams`, the presets
``ideal``, ``realistic``, ``lowsnr``, ``section``, and the optics), :mod:`~tapjump.simulation.render.model`
(the image model: :func:`render_image`, :func:`render_coverage`), :mod:`~tapjump.simulation.render.sources`
(positions from a simulation run or a table: :func:`load_positions`), :mod:`~tapjump.simulation.render.window`
(the imaged box and the beads it holds: :class:`Window`), :mod:`~tapjump.simulation.render.jumps` (tap
ranges around recorded jumps: :func:`choose_around_jumps`) and :mod:`~tapjump.simulation.render.writer`
(a sequence with its truth on disk: :func:`render_sequence`).  ``tapjump render`` on the command line and
``tapjump bench render`` for the speed figures.
"""

from tapjump._lazy import lazy_exports

_WHERE = {
    "RenderParams": "params", "PRESETS": "params", "psf_sigmas_from_optics": "params", "gaussian_kernel": "params",
    "render_image": "model", "render_coverage": "model", "sphere_box_fraction": "model",
    "PositionSource": "sources", "load_positions": "sources",
    "Window": "window", "default_window": "window", "window_centre_yx": "window",
    "choose_around_jumps": "jumps", "render_sequence": "writer", "parse_taps": "writer",
}
__all__ = sorted(_WHERE)
__getattr__, __dir__ = lazy_exports(__name__, _WHERE)
