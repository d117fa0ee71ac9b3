"""Reading a zarr sequence tap by tap keeps one tap in memory: the peak does not grow with the taps.

The absolute figure (peak RSS above the post-import baseline, in stacks, for a 2 GiB sequence) is
measured by ``tapjump bench io``; here a small sequence checks the streaming property itself.
"""

from __future__ import annotations

import sys

import pytest

from tapjump.validation.bench.io import make_sequence, measure_read


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads VmHWM from /proc (Linux only)")
def test_zarr_reading_streams_one_tap_at_a_time(tmp_path):
    n_taps, shape = 10, (32, 256, 512)  # 8 MiB per tap, 80 MiB in all
    path = make_sequence(tmp_path / "m.zarr", n_taps=n_taps, shape=shape)
    res = measure_read(path)
    stack = res["stack_bytes"]
    assert res["n_taps"] == n_taps and stack == 2 * 32 * 256 * 512
    # after the first tap, nine more taps raise the peak by less than two stacks: were the taps kept,
    # they would add nine; decompressor buffers and the allocator's arenas move it by a few MiB, which
    # half a stack (4 MiB) did not always cover in a busy parallel run
    assert res["peak_rss"] - res["peak_rss_after_first"] < 2 * stack
    # ... and the whole read stays far below the sequence's size
    assert res["peak_rss"] - res["baseline_rss"] < 0.5 * n_taps * stack
