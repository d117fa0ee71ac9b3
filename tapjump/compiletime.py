"""How long numba spends compiling: a context manager over numba's compile events.

Every tapjump kernel is compiled with ``cache=True``: the first run after an
install compiles it and writes the cache, later runs load it.  :func:`compile_timer`
measures the first part, the seconds inside numba's ``numba:compile`` events
(a kernel loaded from its cache fires no such event), so a run can report what
it spent waiting on the compiler.
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

__all__ = ["CompileTime", "compile_timer"]


@dataclass
class CompileTime:
    """What :func:`compile_timer` measured.

    Attributes
    ----------
    seconds : float
        Wall seconds spent compiling (outermost compile events only, so a
        kernel that compiles the kernels it calls is counted once).
    functions : list of str
        The compiled functions (outermost events), in order.
    durations : list of float
        Seconds of each entry of ``functions``.
    """

    seconds: float = 0.0
    functions: list = field(default_factory=list)
    durations: list = field(default_factory=list)

    def slowest(self, k: int = 10) -> list[tuple[str, float]]:
        """The ``k`` longest compilations, (function, seconds), longest first."""
        return sorted(zip(self.functions, self.durations), key=lambda p: -p[1])[:k]


def _listener(box: CompileTime):
    """A numba event listener adding up the outermost compile events of this thread into ``box``."""
    import numba.core.event as ev

    class _Listener(ev.Listener):
        def __init__(self):
            self.depth = 0
            self.t0 = 0.0
            self.thread = threading.get_ident()

        def on_start(self, event):
            if threading.get_ident() != self.thread:   # another thread's compilation is not this block's
                return
            if self.depth == 0:
                self.t0 = time.perf_counter()
            self.depth += 1

        def on_end(self, event):
            if threading.get_ident() != self.thread or self.depth == 0:
                return
            self.depth -= 1
            if self.depth == 0:
                dt = time.perf_counter() - self.t0
                box.seconds += dt
                box.durations.append(dt)
                disp = (event.data or {}).get("dispatcher")
                name = getattr(getattr(disp, "py_func", None), "__qualname__", None) or repr(disp)
                box.functions.append(name)

    return _Listener()


@contextmanager
def compile_timer():
    """Measure the numba compilation inside the block.

    Yields
    ------
    CompileTime
        Filled in as the block runs; read it after the block.

    Examples
    --------
    >>> with compile_timer() as ct:
    ...     run_something()
    >>> ct.seconds          # doctest: +SKIP
    """
    box = CompileTime()
    try:
        import numba.core.event as ev
    except ImportError:  # pragma: no cover - numba is a dependency
        yield box
        return
    listener = _listener(box)
    ev.register("numba:compile", listener)
    try:
        yield box
    finally:
        ev.unregister("numba:compile", listener)
