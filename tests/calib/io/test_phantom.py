"""Phantom definitions: validation, our JSON/YAML format, loading from PLUS XML."""

import json

import numpy as np
import pytest

from calib.io import FileFormatError
from calib.io.phantom_files import (
    load_phantom,
    load_phantom_json,
    load_phantom_yaml,
    save_phantom_json,
    save_phantom_yaml,
)
from calib.phantom import Landmark, PhantomDefinition, Wire, WirePattern, phantom_to_dict


def _nwire(offset_z, first):
    names = [f"{first + i}:w{first + i}" for i in range(3)]
    return WirePattern(
        "NWire",
        (
            Wire(names[0], (20, 0, offset_z), (20, 40, offset_z)),
            Wire(names[1], (40, 0, offset_z), (25, 40, offset_z)),
            Wire(names[2], (45, 0, offset_z), (45, 40, offset_z)),
        ),
    )


PHANTOM = PhantomDefinition(
    "test",
    (
        _nwire(10.0, 1),
        _nwire(5.0, 4),
        WirePattern("CoplanarParallelWires", (Wire("p1", (0, 0, 0), (0, 40, 0)),)),
    ),
    (Landmark("#1", (95, 5, 15)), Landmark("#2", (-25, 0.5, 0))),
    {"Version": "1.2", "Institution": "here"},
)


def test_helpers():
    assert len(PHANTOM.wires) == 7
    assert [w.name for w in PHANTOM.wires[:3]] == ["1:w1", "2:w2", "3:w3"]
    assert len(PHANTOM.n_patterns()) == 2
    assert all(p.kind == "NWire" for p in PHANTOM.n_patterns())
    assert PHANTOM.wire("2:w2").front == (40.0, 0.0, 10.0)
    assert PHANTOM.wire("1:w1").length == 40.0
    assert np.array_equal(PHANTOM.landmark_positions(), [[95, 5, 15], [-25, 0.5, 0]])


def test_validation():
    with pytest.raises(ValueError, match="wire 'x': front and back are the same point"):
        Wire("x", (1, 2, 3), (1, 2, 3))
    with pytest.raises(ValueError, match="wire 'x': back: contains NaN"):
        Wire("x", (1, 2, 3), (1, np.nan, 3))
    with pytest.raises(ValueError, match="wire 'x': front: expected 3 numbers, got 2"):
        Wire("x", (1, 2), (1, 2, 3))
    with pytest.raises(ValueError, match="NWire pattern: expected exactly 3 wires, got 2"):
        WirePattern("NWire", PHANTOM.wires[:2])
    with pytest.raises(ValueError, match="wire name '1:w1' used twice"):
        PhantomDefinition("dup", (_nwire(0, 1), _nwire(5, 1)))
    with pytest.raises(ValueError, match="landmark 'L': expected 3 numbers"):
        Landmark("L", [1, 2, 3, 4])


@pytest.mark.parametrize("suffix", [".json", ".yaml", ".yml"])
def test_file_round_trip(tmp_path, suffix):
    path = tmp_path / f"phantom{suffix}"
    if suffix == ".json":
        save_phantom_json(path, PHANTOM)
        assert load_phantom_json(path) == PHANTOM
    else:
        save_phantom_yaml(path, PHANTOM)
        assert load_phantom_yaml(path) == PHANTOM
    assert load_phantom(path) == PHANTOM


def test_json_layout(tmp_path):
    save_phantom_json(tmp_path / "p.json", PHANTOM)
    doc = json.loads((tmp_path / "p.json").read_text())
    assert doc["name"] == "test"
    assert doc["patterns"][0]["type"] == "NWire"
    assert doc["patterns"][0]["wires"][1] == {
        "name": "2:w2",
        "front": [40.0, 0.0, 10.0],
        "back": [25.0, 40.0, 10.0],
    }
    assert doc["landmarks"][0] == {"name": "#1", "position": [95.0, 5.0, 15.0]}
    assert doc == phantom_to_dict(PHANTOM)


def test_bad_phantom_files(tmp_path):
    bad = tmp_path / "bad.json"
    doc = phantom_to_dict(PHANTOM)
    del doc["patterns"][0]["wires"][2]["back"]
    bad.write_text(json.dumps(doc))
    with pytest.raises(FileFormatError, match=r"bad\.json: wire '3:w3': missing key 'back'"):
        load_phantom(bad)
    (tmp_path / "broken.yaml").write_text("name: [unclosed\n")
    with pytest.raises(FileFormatError, match=r"broken\.yaml: not valid YAML"):
        load_phantom(tmp_path / "broken.yaml")
    with pytest.raises(FileFormatError, match=r"p\.stl: unknown phantom file type"):
        load_phantom(tmp_path / "p.stl")
    with pytest.raises(FileFormatError, match=r"none\.json: no such file"):
        load_phantom(tmp_path / "none.json")
    (tmp_path / "noph.xml").write_text("<PlusConfiguration/>")
    with pytest.raises(FileFormatError, match=r"noph\.xml: no <PhantomDefinition>"):
        load_phantom(tmp_path / "noph.xml")


@pytest.mark.realdata
def test_load_from_plus_xml(plus_data):
    ph = load_phantom(
        plus_data / "plus-fcal-1.2" / "PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml"
    )
    assert ph.name == "fCAL"
    assert len(ph.n_patterns()) == 3 and len(ph.wires) == 9
