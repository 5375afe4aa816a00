"""The bin model's JSON form (DESIGN.md): round trip and named errors."""

import json

import pytest

from scanner.pile import Bin


def test_bin_round_trips_through_its_json_file(tmp_path):
    bin = Bin((40.0, 60.0), (70.0, 90.0), 8.0, 12.0, 3.0)
    path = tmp_path / "bin.json"
    path.write_text(json.dumps(bin.to_dict()))
    assert Bin.load(path) == bin


def test_wall_thickness_has_a_default():
    data = Bin().to_dict()
    del data["wall_thickness_mm"]
    assert Bin.from_dict(data).wall_thickness_mm == 4.0


@pytest.mark.parametrize("change, words", [
    ({"inner_size_mm": [80.0]}, "inner_size_mm must be two numbers"),
    ({"floor_z_mm": "high"}, "floor_z_mm must be a number"),
    ({"wall_height_mm": float("nan")}, "wall_height_mm must be a number"),
    ({"wall_height_mm": -2.0}, "wall_height_mm must be positive"),
    ({"lid": True}, "unknown bin field 'lid'"),
])
def test_bad_bin_fields_are_named(change, words):
    data = dict(Bin().to_dict(), **change)
    with pytest.raises(ValueError, match=words):
        Bin.from_dict(data, source="cell.json")


def test_missing_field_and_bad_file_are_named(tmp_path):
    data = Bin().to_dict()
    del data["centre_mm"]
    with pytest.raises(ValueError, match="needs centre_mm"):
        Bin.from_dict(data)
    path = tmp_path / "bin.json"
    path.write_text("{not json")
    with pytest.raises(ValueError, match="bin.json: not a bin JSON file"):
        Bin.load(path)
