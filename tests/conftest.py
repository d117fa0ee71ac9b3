"""Shared test configuration: strict numerics and the real-data location."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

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
