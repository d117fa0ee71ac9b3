"""Every configuration dataclass shares tapjump.config.Config: JSON round trips, unknown keys refused."""

from __future__ import annotations

import json

import pytest

from tapjump.analysis.config import AnalysisConfig
from tapjump.config import Config
from tapjump.errors import ParameterError, SequenceError
from tapjump.simulation.render import RenderParams
from tapjump.simulation.simulator.tap import SimConfig
from tapjump.tracking.config import TrackConfig
from tapjump.validation.bench.report import BenchReportConfig
from tapjump.validation.bench.stress import StressConfig
from tapjump.validation.bench.track import BenchTrackConfig
from tapjump.validation.demo import DemoConfig
from tapjump.validation.paper.config import PaperConfig

CONFIGS = [TrackConfig, AnalysisConfig, SimConfig, RenderParams, PaperConfig, DemoConfig, BenchTrackConfig,
           StressConfig, BenchReportConfig]


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_json_round_trip_and_save_load(cls, tmp_path):
    assert issubclass(cls, Config)
    cfg = cls()
    text = cfg.to_json()
    d = json.loads(text)
    d.pop("schema", None)
    assert d == cfg.to_dict()                         # plain JSON: tuples come back as lists
    assert cls.from_dict(json.loads(text)) == cfg     # ... and lists as the fields' tuples
    path = cfg.save(tmp_path / "cfg.json")
    assert cls.load(path) == cfg
    assert [p.name for p in tmp_path.iterdir()] == ["cfg.json"]   # no temporary file left


@pytest.mark.parametrize("cls", [c for c in CONFIGS if c is not SimConfig], ids=lambda c: c.__name__)
def test_unknown_keys_are_refused_with_the_valid_names(cls):
    with pytest.raises(ParameterError, match=r"unknown .*\['no_such_field'\]; valid names"):
        cls.from_dict({"no_such_field": 1})
    with pytest.raises(ParameterError, match="no_such_field"):
        cls().replace(no_such_field=1)


def test_replace_validates_again():
    with pytest.raises(ParameterError, match="n_sweeps"):
        TrackConfig().replace(n_sweeps=0)
    with pytest.raises(ParameterError, match="eps"):
        SimConfig().replace(eps=-1.0)
    with pytest.raises(ParameterError, match="voxel_um"):
        RenderParams().replace(voxel_um=(0, 1, 1))
    assert TrackConfig().replace(fit_bin=[2, 4, 4]).fit_bin == (2, 4, 4)
    assert RenderParams().replace(voxel_um=[24, 12, 12]).voxel_um == (24.0, 12.0, 12.0)


def test_simulation_configs_of_older_runs_load_with_the_values_they_used():
    d = SimConfig(skin=0.3, roll="proportional").to_dict()
    for key in ("skin", "roll"):
        d.pop(key)
    d["retired_option"] = 1                           # a run's config keeps loading when options go
    old = SimConfig.from_dict(d)
    assert old.skin == 0.0 and old.roll == "constant"
    # replace() is not a load: it changes only what it is given
    assert SimConfig(skin=0.3).replace(eps=0.1).skin == 0.3


def test_unreadable_file_names_the_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(SequenceError, match="bad.json: cannot read tracker parameters"):
        TrackConfig.load(bad)
    bad.write_text("[1, 2]")
    with pytest.raises(SequenceError, match="must be a JSON object"):
        TrackConfig.load(bad)
