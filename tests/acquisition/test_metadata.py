"""sequence.json: hand-written sidecars parse to exact values, bad values are refused naming the file and
the key, and SequenceMeta -> write_sidecar -> read_sidecar gives back what was written."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from tapjump.acquisition.metadata import Container, SequenceMeta, _number_list, read_sidecar, write_sidecar
from tapjump.errors import SequenceError


def _side(tmp_path, content) -> object:
    path = tmp_path / "sequence.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content), encoding="utf-8")
    return path


def _refused(tmp_path, content, problem):
    """read_sidecar refuses ``content`` with '<file>: <problem ...>. Fix: ...'."""
    path = _side(tmp_path, content)
    with pytest.raises(SequenceError, match="^" + re.escape(str(path)) + ": " + problem + r".*\. Fix: ") as e:
        read_sidecar(path)
    assert e.value.path == str(path)
    return e.value


def _floats(values):
    return all(type(v) is float for v in values)


# ---- exact parses ----------------------------------------------------------------------------------

def test_every_key_of_a_hand_written_sidecar_parses_to_its_exact_value(tmp_path):
    path = _side(tmp_path, """{
      "voxel_um": [2, 0.5, 0.25],
      "origin_um": [10, -3, 4.5],
      "diameter_um": 600,
      "z_scale": 0.5,
      "z_floor_um": -12,
      "z_direction": "down",
      "channel": 0,
      "gamma": [6, null, 5.5],
      "taps": [0, 3, 7],
      "container": {"diameter_um": 6000, "axis_yx_um": [150, 210.5]},
      "provenance": {"instrument": "SP8", "n": 1}
    }""")
    got = read_sidecar(str(path))                       # a str path works as well as a Path
    assert sorted(got) == sorted(["voxel_um", "origin_um", "diameter_um", "z_scale", "z_floor_um", "z_direction",
                                  "channel", "gamma", "taps", "container", "provenance"])
    assert got["voxel_um"] == (2.0, 0.5, 0.25) and _floats(got["voxel_um"])
    assert got["origin_um"] == (10.0, -3.0, 4.5) and _floats(got["origin_um"])
    assert got["diameter_um"] == 600.0 and type(got["diameter_um"]) is float
    assert got["z_scale"] == 0.5 and type(got["z_scale"]) is float
    assert got["z_floor_um"] == -12.0 and type(got["z_floor_um"]) is float
    assert got["z_direction"] == "down"
    assert got["channel"] == 0
    g = got["gamma"]
    assert isinstance(g, tuple) and len(g) == 3 and g[0] == 6.0 and math.isnan(g[1]) and g[2] == 5.5 and _floats(g)
    assert got["taps"] == (0, 3, 7) and isinstance(got["taps"], tuple)
    assert got["container"] == Container("cylinder", 6000.0, (150.0, 210.5))
    assert type(got["container"].diameter_um) is float and _floats(got["container"].axis_yx_um)
    assert got["provenance"] == {"instrument": "SP8", "n": 1}


def test_an_empty_sidecar_gives_nothing_and_absent_keys_stay_absent(tmp_path):
    assert read_sidecar(_side(tmp_path, "{}")) == {}
    assert read_sidecar(_side(tmp_path, {"z_direction": "up"})) == {"z_direction": "up"}
    assert read_sidecar(_side(tmp_path, {"channel": 2})) == {"channel": 2}
    assert read_sidecar(_side(tmp_path, {"gamma": [], "taps": []})) == {"gamma": (), "taps": ()}
    assert read_sidecar(_side(tmp_path, {"provenance": {}})) == {"provenance": {}}


def test_a_section_may_leave_dz_unknown_but_not_dy_or_dx(tmp_path):
    got = read_sidecar(_side(tmp_path, {"voxel_um": [None, 0.5, 0.25]}))["voxel_um"]
    assert math.isnan(got[0]) and got[1:] == (0.5, 0.25)
    for vox in ([1, None, 1], [1, 1, None], [None, None, None]):
        _refused(tmp_path, {"voxel_um": vox}, re.escape("voxel size [") + ".*must be positive")


def test_small_positive_values_are_accepted(tmp_path):
    got = read_sidecar(_side(tmp_path, {"voxel_um": [0.5, 0.1, 1e-3], "diameter_um": 0.5, "z_scale": 0.25}))
    assert got == {"voxel_um": (0.5, 0.1, 1e-3), "diameter_um": 0.5, "z_scale": 0.25}


def test_the_floor_height_may_be_zero_or_negative(tmp_path):
    assert read_sidecar(_side(tmp_path, {"z_floor_um": 0})) == {"z_floor_um": 0.0}
    assert read_sidecar(_side(tmp_path, {"z_floor_um": -250.5})) == {"z_floor_um": -250.5}


def test_number_lists_take_tuples_and_give_floats(tmp_path):
    got = _number_list((1, 2.5, -3), 3, "origin_um", tmp_path)
    assert got == (1.0, 2.5, -3.0) and _floats(got)
    assert _number_list([7, 8], 2, "axis", tmp_path) == (7.0, 8.0)
    nulls = _number_list([None, 4], 2, "voxel_um", tmp_path, allow_null=True)
    assert math.isnan(nulls[0]) and nulls[1] == 4.0
    with pytest.raises(SequenceError, match=r"'origin_um' holds None, not a finite number"):
        _number_list([None, 4, 5], 3, "origin_um", tmp_path)


# ---- refusals --------------------------------------------------------------------------------------

@pytest.mark.parametrize("content, problem", [
    ("{not json", "the sidecar is not valid JSON"),
    ("", "the sidecar is not valid JSON"),
    ("[1, 2]", "the sidecar must hold a JSON object"),
    ('"voxel_um"', "the sidecar must hold a JSON object"),
    ('{"voxel_size": [1, 1, 1], "voxel_um": [1, 1, 1]}', re.escape("unknown sidecar keys ['voxel_size']")),
    ('{"Taps": [0], "gama": [1]}', re.escape("unknown sidecar keys ['Taps', 'gama']")),
])
def test_a_sidecar_that_is_not_a_json_object_of_known_keys_is_refused(tmp_path, content, problem):
    _refused(tmp_path, content, problem)


def test_an_unreadable_sidecar_is_refused_naming_it(tmp_path):
    path = tmp_path / "sequence.json"
    path.write_bytes(b'{"voxel_um": [1, 1, 1], "provenance": {"by": "\xff\xfe"}}')
    with pytest.raises(SequenceError, match="^" + re.escape(str(path)) + ": cannot read the sidecar"):
        read_sidecar(path)
    folder = tmp_path / "folder.json"
    folder.mkdir()
    with pytest.raises(SequenceError, match="^" + re.escape(str(folder)) + ": cannot read the sidecar"):
        read_sidecar(folder)
    with pytest.raises(SequenceError, match="^" + re.escape(str(tmp_path / "none.json")) + ": cannot read"):
        read_sidecar(tmp_path / "none.json")


def test_a_utf8_sidecar_is_read_as_utf8(tmp_path):
    path = tmp_path / "sequence.json"
    path.write_bytes('{"provenance": {"unit": "µm", "by": "Zoë"}}'.encode("utf-8"))
    assert read_sidecar(path) == {"provenance": {"unit": "µm", "by": "Zoë"}}


def test_a_sidecar_is_read_as_utf8_whatever_the_locale(tmp_path, monkeypatch):
    """On a machine whose default text encoding is cp1252, 'µm' must not come back as 'Âµm'."""
    import io

    real = io.text_encoding
    monkeypatch.setattr(io, "text_encoding", lambda encoding, stacklevel=2: real(encoding or "cp1252"))
    path = tmp_path / "sequence.json"
    path.write_bytes('{"provenance": {"unit": "µm"}}'.encode("utf-8"))
    assert read_sidecar(path) == {"provenance": {"unit": "µm"}}


@pytest.mark.parametrize("key", ["voxel_um", "origin_um"])
@pytest.mark.parametrize("value", ["1 1 1", 5, {"z": 1}, [1, 1], [1, 1, 1, 1], []])
def test_a_vector_that_is_not_a_list_of_three_is_refused(tmp_path, key, value):
    _refused(tmp_path, {key: value}, f"'{key}' must be a list of 3 numbers, got ")


@pytest.mark.parametrize("key", ["voxel_um", "origin_um"])
@pytest.mark.parametrize("bad", ['"1"', "true", "false", "NaN", "Infinity", "-Infinity", "[1]", "{}"])
def test_a_vector_holding_a_non_finite_or_non_number_is_refused(tmp_path, key, bad):
    _refused(tmp_path, f'{{"{key}": [1, {bad}, 1]}}', f"'{key}' holds .*, not a finite number")


def test_the_origin_may_not_be_unknown(tmp_path):
    _refused(tmp_path, {"origin_um": [None, 0, 0]}, "'origin_um' holds None, not a finite number")


@pytest.mark.parametrize("vox", [[0, 1, 1], [1, 0, 1], [1, 1, 0], [-2, 1, 1], [1, -0.5, 1], [1, 1, -1e-9]])
def test_a_voxel_size_that_is_not_positive_is_refused(tmp_path, vox):
    _refused(tmp_path, {"voxel_um": vox}, re.escape(f"voxel size {[float(v) for v in vox]} must be positive"))


@pytest.mark.parametrize("key", ["diameter_um", "z_scale", "z_floor_um"])
@pytest.mark.parametrize("bad", ['"600"', "true", "false", "null", "[600]", "NaN", "Infinity", "-Infinity"])
def test_a_scalar_that_is_not_a_finite_number_is_refused(tmp_path, key, bad):
    _refused(tmp_path, f'{{"{key}": {bad}}}', f"'{key}' must be a finite number, got ")


@pytest.mark.parametrize("key", ["diameter_um", "z_scale"])
@pytest.mark.parametrize("bad", [0, 0.0, -1, -600.5])
def test_a_diameter_or_z_scale_that_is_not_positive_is_refused(tmp_path, key, bad):
    _refused(tmp_path, {key: bad}, f"'{key}' must be positive, got ")


@pytest.mark.parametrize("bad", ["UP", "Down", "upward", "", None, 1, True])
def test_z_direction_is_up_or_down_only(tmp_path, bad):
    _refused(tmp_path, {"z_direction": bad}, "'z_direction' must be \"up\" or \"down\", got ")


@pytest.mark.parametrize("bad", [-1, True, False, 1.0, "0", None, [0]])
def test_a_channel_that_is_not_an_index_is_refused(tmp_path, bad):
    _refused(tmp_path, {"channel": bad}, "'channel' must be a channel index >= 0, got ")


@pytest.mark.parametrize("bad", [6.0, "6.0", {"0": 6.0}, None, [6.0, "6.1"], [True], ["x", 1.0], [[6.0]], [6.0, math.inf],
                                 [-math.inf], [math.nan]])
def test_a_gamma_that_is_not_a_list_of_numbers_is_refused(tmp_path, bad):
    _refused(tmp_path, {"gamma": bad}, re.escape("'gamma' must be a list of finite numbers (null for unknown)"))


@pytest.mark.parametrize("bad", [3, "0,1", None, [0, 1.0], [0.0], [True, 2], [0, "1"], [0, None]])
def test_taps_that_are_not_a_list_of_integers_are_refused(tmp_path, bad):
    _refused(tmp_path, {"taps": bad}, "'taps' must be a list of integers")


@pytest.mark.parametrize("bad", [[0, 0], [3, 1, 3], [5, 5, 5]])
def test_repeated_tap_numbers_are_refused(tmp_path, bad):
    _refused(tmp_path, {"taps": bad}, "'taps' holds repeated tap numbers")


@pytest.mark.parametrize("bad", [[1], "x", 7, None])
def test_provenance_that_is_not_an_object_is_refused(tmp_path, bad):
    _refused(tmp_path, {"provenance": bad}, "'provenance' must be a JSON object")


# ---- the container ---------------------------------------------------------------------------------

def test_a_container_without_kind_is_a_cylinder(tmp_path):
    c = Container.from_dict({"diameter_um": 0.5, "axis_yx_um": (-1, 2.5)}, tmp_path)
    assert c == Container("cylinder", 0.5, (-1.0, 2.5))
    assert c.to_dict() == {"kind": "cylinder", "diameter_um": 0.5, "axis_yx_um": [-1.0, 2.5]}
    assert Container.from_dict(c.to_dict(), None) == c


@pytest.mark.parametrize("bad, problem", [
    ([6000, 1, 2], "'container' must be an object, got "),
    ("cylinder", "'container' must be an object, got "),
    ({"kind": "box", "diameter_um": 6000, "axis_yx_um": [1, 2]}, "container kind 'box' is not supported"),
    ({"kind": "Cylinder", "diameter_um": 6000, "axis_yx_um": [1, 2]}, "container kind 'Cylinder' is not supported"),
    ({"kind": None, "diameter_um": 6000, "axis_yx_um": [1, 2]}, "container kind None is not supported"),
    ({"axis_yx_um": [1, 2]}, re.escape("container entry is incomplete or not numeric (")),
    ({"diameter_um": 6000}, re.escape("container entry is incomplete or not numeric (")),
    ({"diameter_um": None, "axis_yx_um": [1, 2]}, re.escape("container entry is incomplete or not numeric (")),
    ({"diameter_um": "wide", "axis_yx_um": [1, 2]}, re.escape("container entry is incomplete or not numeric (")),
    ({"diameter_um": 6000, "axis_yx_um": 5}, re.escape("container entry is incomplete or not numeric (")),
    ({"diameter_um": 6000, "axis_yx_um": [1, "y"]}, re.escape("container entry is incomplete or not numeric (")),
    ({"diameter_um": 0, "axis_yx_um": [1, 2]}, "container diameter 0.0 or axis .* is not valid"),
    ({"diameter_um": -6000, "axis_yx_um": [1, 2]}, "container diameter -6000.0 or axis .* is not valid"),
    ({"diameter_um": "inf", "axis_yx_um": [1, 2]}, "container diameter inf or axis .* is not valid"),
    ({"diameter_um": "nan", "axis_yx_um": [1, 2]}, "container diameter nan or axis .* is not valid"),
    ({"diameter_um": 6000, "axis_yx_um": [1, 2, 3]}, re.escape("container diameter 6000.0 or axis (1.0, 2.0, 3.0)")),
    ({"diameter_um": 6000, "axis_yx_um": [1]}, re.escape("container diameter 6000.0 or axis (1.0,) is not valid")),
    ({"diameter_um": 6000, "axis_yx_um": []}, re.escape("container diameter 6000.0 or axis () is not valid")),
    ({"diameter_um": 6000, "axis_yx_um": [1, "inf"]}, re.escape("container diameter 6000.0 or axis (1.0, inf)")),
    ({"diameter_um": 6000, "axis_yx_um": ["nan", 2]}, re.escape("container diameter 6000.0 or axis (nan, 2.0)")),
])
def test_a_bad_container_is_refused_naming_the_sidecar(tmp_path, bad, problem):
    _refused(tmp_path, {"container": bad}, problem)


# ---- SequenceMeta.to_sidecar, write_sidecar and the round trip -------------------------------------

def test_a_minimal_meta_writes_voxel_origin_and_z_up_only():
    assert SequenceMeta(voxel_um=(2.0, 0.5, 0.5)).to_sidecar() == {
        "voxel_um": [2.0, 0.5, 0.5], "origin_um": [0.0, 0.0, 0.0], "z_direction": "up"}


def test_a_full_meta_writes_every_key_as_json_values():
    meta = SequenceMeta(voxel_um=(math.nan, 0.75, 0.5), origin_um=(10.0, -3.0, 4.5), diameter_um=600.0,
                        z_scale=0.9, z_direction="down", channel=1, gamma=(6.0, math.nan, None, 5.8),
                        container=Container("cylinder", 6000.0, (150.0, 210.0)), z_floor_um=0.0,
                        source="zarr", provenance={"made_by": "test"}, reading={"axes": "ZYX"}, notes=("n",))
    d = meta.to_sidecar(taps=np.array([0, 1, 2, 5], dtype=np.int64))
    assert d == {"voxel_um": [None, 0.75, 0.5], "origin_um": [10.0, -3.0, 4.5], "z_direction": "up",
                 "diameter_um": 600.0, "gamma": [6.0, None, None, 5.8],
                 "container": {"kind": "cylinder", "diameter_um": 6000.0, "axis_yx_um": [150.0, 210.0]},
                 "z_floor_um": 0.0, "taps": [0, 1, 2, 5], "provenance": {"made_by": "test"}}
    assert all(type(t) is int for t in d["taps"])
    json.dumps(d, allow_nan=False)                       # plain JSON: no NaN, no numpy scalars


def test_write_sidecar_writes_sorted_indented_json_with_a_final_newline(tmp_path):
    path = tmp_path / "sequence.json"
    write_sidecar(str(path), {"z_direction": "up", "taps": [3, 1], "provenance": {"b": 1, "a": "µm"}})
    assert path.read_bytes().decode("utf-8") == (
        '{\n  "provenance": {\n    "a": "\\u00b5m",\n    "b": 1\n  },\n  "taps": [\n    3,\n    1\n  ],\n'
        '  "z_direction": "up"\n}\n')


def test_write_sidecar_creates_the_folder_and_replaces_the_old_file_whole(tmp_path):
    path = tmp_path / "new" / "seq.zarr" / "sequence.json"
    write_sidecar(path, {"taps": [0]})
    assert read_sidecar(path) == {"taps": (0,)}
    write_sidecar(path, {"voxel_um": [1, 2, 3]})
    assert read_sidecar(path) == {"voxel_um": (1.0, 2.0, 3.0)}
    assert sorted(p.name for p in path.parent.iterdir()) == ["sequence.json"]


def test_a_meta_written_and_read_back_is_the_same(tmp_path):
    meta = SequenceMeta(voxel_um=(2.5, 0.75, 0.5), origin_um=(10.0, -3.0, 4.5), diameter_um=600.0,
                        gamma=(6.0, math.nan, 6.2), container=Container("cylinder", 6000.0, (150.0, 210.0)),
                        z_floor_um=-40.0, provenance={"made_by": "test", "seed": 3})
    path = tmp_path / "sequence.json"
    write_sidecar(path, meta.to_sidecar(taps=[0, 4, 9]))
    got = read_sidecar(path)
    assert sorted(got) == ["container", "diameter_um", "gamma", "origin_um", "provenance", "taps", "voxel_um",
                           "z_direction", "z_floor_um"]
    assert got["voxel_um"] == meta.voxel_um and got["origin_um"] == meta.origin_um
    assert got["diameter_um"] == meta.diameter_um and got["z_floor_um"] == meta.z_floor_um
    assert got["gamma"][::2] == (6.0, 6.2) and math.isnan(got["gamma"][1])
    assert got["container"] == meta.container and got["provenance"] == meta.provenance
    assert got["taps"] == (0, 4, 9) and got["z_direction"] == "up"
    section = SequenceMeta(voxel_um=(math.nan, 0.5, 0.5))
    write_sidecar(path, section.to_sidecar())
    vox = read_sidecar(path)["voxel_um"]
    assert math.isnan(vox[0]) and vox[1:] == (0.5, 0.5)


@pytest.mark.parametrize("content", [
    '{"voxel_um": [1, 1, 1%s]}' % ("0" * 400),
    '{"diameter_um": 1%s}' % ("0" * 400),
    '{"gamma": [1%s]}' % ("0" * 400),
    '{"container": {"diameter_um": 1%s, "axis_yx_um": [0, 0]}}' % ("0" * 400),
], ids=["voxel_um", "diameter_um", "gamma", "container"])
def test_a_number_too_large_for_a_float_is_refused_naming_the_file(tmp_path, content):
    path = _side(tmp_path, content)
    with pytest.raises(SequenceError, match="^" + re.escape(str(path)) + ": "):
        read_sidecar(path)
