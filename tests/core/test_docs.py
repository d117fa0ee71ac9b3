"""What a user reads agrees with the code: the jump catalogue's columns and rule, the own-data guide."""

from __future__ import annotations

import re
from pathlib import Path

from tapjump.conventions import AMBIGUOUS_D, JUMP_COLUMNS, JUMP_D, LAYER_D
from tapjump.tracking import TrackConfig

ROOT = Path(__file__).resolve().parents[2]


def test_every_catalogue_column_and_default_threshold_is_on_the_jumps_page():
    page = (ROOT / "docs" / "jumps.md").read_text()
    rows = [line for line in page.splitlines() if line.startswith("| `")]
    documented = {c for line in rows for c in re.findall(r"`(\w+)`", line.split("|")[1])}
    assert set(JUMP_COLUMNS) <= documented, set(JUMP_COLUMNS) - documented
    cfg = TrackConfig()
    assert f"default {cfg.jump_ratio:g})" in page and f"(default {cfg.jump_min_D:g} D)" in page
    assert f"(default {cfg.cage_min_change})" in page and f"`d_D >= {JUMP_D:g} D`" in page
    assert cfg.jump_min_D == AMBIGUOUS_D and "is 1 D by default" in page and LAYER_D == 1.0


def test_the_readme_guides_own_data_through_to_the_catalogue():
    readme = (ROOT / "README.md").read_text()
    own = readme[readme.index("## Track your own data"):readme.index("## Outputs")]
    assert "--voxel-um" in own and "--axes" in own and "plain TIFFs" in own
    assert "tapjump track taps/ --out tracked/ --voxel-um 24,12,12" in own
    assert "[docs/jumps.md](docs/jumps.md)" in own
    for link in re.findall(r"\]\((docs/[\w.]+\.md)\)", readme):
        assert (ROOT / link).is_file(), link
