"""Shared test configuration: strict numerics, the real-data location, napari's settings apart."""

from __future__ import annotations

import atexit
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

# napari keeps window sizes and reader choices in the user's settings; the tests start from its defaults
if "NAPARI_CONFIG" not in os.environ:
    _napari_dir = tempfile.mkdtemp(prefix="tapjump-napari-")
    os.environ["NAPARI_CONFIG"] = str(Path(_napari_dir) / "settings.yaml")
    atexit.register(shutil.rmtree, _napari_dir, ignore_errors=True)

#: The shared folder beside the repository (CI has it; a bare clone may not).
SHARED = Path(__file__).resolve().parents[1].parent / "shared"
PERI_STACK = SHARED / "data" / "peri-small-confocal" / "small_confocal_image.tif"


@pytest.fixture(autouse=True)
def _strict_numpy():
    old = np.seterr(all="raise", under="ignore")
    yield
    np.seterr(**old)


@pytest.fixture
def peri_stack() -> Path:
    if not PERI_STACK.is_file():
        pytest.skip(f"the real confocal stack is not at {PERI_STACK} (../shared/ absent in this checkout)")
    return PERI_STACK


@pytest.fixture
def with_two_threads():
    """Run Python code in a fresh process whose numba has two threads, even on a one-core runner.

    ``NUMBA_NUM_THREADS`` is read when numba starts, so a thread-count comparison inside this process
    would compare one thread with itself where the machine has one core.  Returns the code's stdout.
    """
    def run(code: str) -> str:
        env = dict(os.environ, NUMBA_NUM_THREADS="2")
        res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
        assert res.returncode == 0, res.stderr
        return res.stdout

    return run
