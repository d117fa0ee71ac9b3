"""compile_timer: the seconds numba spends compiling inside a block, and nothing else."""

from __future__ import annotations

import threading

import numpy as np
from numba import njit

from tapjump.compiletime import compile_timer


def _fresh():
    @njit(cache=False)
    def square_sum(x):
        s = 0.0
        for v in x:
            s += v * v
        return s
    return square_sum


def test_a_first_call_compiles_and_the_second_does_not():
    f = _fresh()
    with compile_timer() as first:
        assert f(np.arange(3.0)) == 5.0
    with compile_timer() as second:
        assert f(np.arange(4.0)) == 14.0          # same types: the compiled version is reused
    assert first.seconds > 0 and first.functions == ["_fresh.<locals>.square_sum"]
    assert second.seconds == 0 and second.functions == []
    with compile_timer() as third:
        f(np.arange(3, dtype=np.float32))         # a new signature compiles again
    assert third.seconds > 0 and len(third.functions) == 1
    assert third.durations == [third.seconds] and third.slowest() == [("_fresh.<locals>.square_sum", third.seconds)]


def test_another_threads_compilation_is_not_counted():
    f = _fresh()
    with compile_timer() as ct:
        t = threading.Thread(target=f, args=(np.arange(3.0),))
        t.start()
        t.join()
    assert ct.seconds == 0 and ct.functions == []
