"""``usnav info``: one summary per kind of file."""

import numpy as np
import pytest
import SimpleITK as sitk

from calib.io import (
    FileFormatError,
    describe_file,
    write_itk_transform,
    write_markups,
    write_matrix,
    write_sequence,
    write_transforms_json,
)
from calib.io.phantom_files import save_phantom_json, save_phantom_yaml
from calib.phantom import Landmark, PhantomDefinition, Wire, WirePattern
from calib.transforms import make_transform, rotation_z


@pytest.mark.realdata
def test_real_sequence(plus_data):
    text = describe_file(plus_data / "plus-fcal-1.2" / "fCal_Test_Calibration_3NWires.igs.mha")
    assert "188 frames" in text
    assert "820×616" in text
    assert "8-bit unsigned integer" in text
    assert "ProbeToTrackerTransform      188/188" in text
    assert "time: 425.399 s to 440.246 s (span 14.848 s)" in text
    assert "UltrasoundImageOrientation: MFA" in text


@pytest.mark.realdata
def test_real_sequence_with_invalid_stylus(plus_data):
    text = describe_file(plus_data / "plus-nwire-freehand" / "NwirePhantomFreehand.igs.mha")
    assert "97 frames" in text
    assert "StylusToTrackerTransform     0/97" in text
    assert "ProbeToTrackerTransform      97/97" in text


@pytest.mark.realdata
def test_real_volume_and_xml(plus_data):
    vol = describe_file(plus_data / "plus-nwire-freehand" / "NwirePhantomFreehandReconstructed.mha")
    assert ": image" in vol and "size: 101×104×74" in vol and "spacing: 0.5 × 0.5 × 0.5 mm" in vol
    assert "origin: -22.2573 -137.793 -58.5829" in vol
    xml = describe_file(
        plus_data / "plus-fcal-1.2" / "PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml"
    )
    assert "Phantom → Reference (error 0.404711)" in xml
    assert "3 patterns (3 NWire), 9 wires, 8 landmarks" in xml
    assert "wire 1:E2_e2: front (20 0 10) back (20 40 10)" in xml
    res = describe_file(plus_data / "plus-fcal-1.2" / "FreehandCalibration3NWires.results.xml")
    assert "PRE3D validation 1.247 ± 0.494 mm" in res


def test_synthetic_sequence_and_plain_image(tmp_path, make_sequence):
    write_sequence(tmp_path / "s.mha", make_sequence())  # plain .mha holding Seq_ keys
    text = describe_file(tmp_path / "s.mha")
    assert "PLUS tracked sequence" in text and "5 frames of 7×6" in text
    assert "StylusToTrackerTransform  3/5" in text
    assert "1 frames without timestamp" in text
    img = sitk.Image([4, 5, 6], sitk.sitkInt16)
    img.SetSpacing((0.5, 0.7, 2.0))
    img.SetOrigin((1.0, 2.0, 3.0))
    sitk.WriteImage(img, str(tmp_path / "ct.nii.gz"))
    text = describe_file(tmp_path / "ct.nii.gz")
    assert "size: 4×5×6" in text and "spacing: 0.5 × 0.7 × 2 mm" in text
    assert "16-bit signed integer" in text and "origin: 1 2 3" in text


def test_transform_files(tmp_path):
    a_from_b = make_transform(rotation_z(np.radians(30.0)), [3.0, 4.0, 0.0])
    write_itk_transform(tmp_path / "t.tfm", a_from_b)
    text = describe_file(tmp_path / "t.tfm")
    assert "ITK transform file" in text
    assert "rigid: rotation 30.000°, translation 5.000 mm" in text
    scaled = np.diag([0.078, 0.078, 1.0, 1.0])
    write_matrix(tmp_path / "s.txt", scaled)
    text = describe_file(tmp_path / "s.txt")
    assert "not rigid: column norms 0.078 0.078 1" in text
    write_transforms_json(tmp_path / "all.json", {"a_from_b": a_from_b, "s": scaled})
    text = describe_file(tmp_path / "all.json")
    assert "2 transform(s)" in text and "a_from_b:" in text


def test_phantom_and_markups(tmp_path):
    wires = (
        Wire("1:E2_e2", (20, 0, 10), (20, 40, 10)),
        Wire("2:I2_f2", (40, 0, 10), (25, 40, 10)),
        Wire("3:J2_j2", (45, 0, 10), (45, 40, 10)),
    )
    ph = PhantomDefinition("one", (WirePattern("NWire", wires),), (Landmark("#1", (1, 2, 3)),))
    save_phantom_yaml(tmp_path / "p.yaml", ph)
    text = describe_file(tmp_path / "p.yaml")
    assert "1 patterns (1 NWire), 3 wires, 1 landmarks" in text
    assert "wire 2:I2_f2: front (40 0 10) back (25 40 10)" in text
    save_phantom_json(tmp_path / "p.json", ph)
    assert describe_file(tmp_path / "p.json").splitlines()[1:] == text.splitlines()[1:]
    write_markups(tmp_path / "p.mrk.json", [[1, 2, 3], [4, 5, 6]])
    text = describe_file(tmp_path / "p.mrk.json")
    assert "2 points" in text and "F-2: 4.000 5.000 6.000" in text


def test_dicom_folder(tmp_path):
    vol = sitk.GetImageFromArray(np.arange(60, dtype=np.int16).reshape(3, 4, 5))
    vol.SetSpacing((0.5, 0.6, 2.0))
    vol.SetOrigin((1.0, 2.0, 3.0))
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    uid = "1.2.826.0.1.3680043.2.1125.1.4242"
    for i in range(3):
        s = vol[:, :, i]
        position = vol.TransformIndexToPhysicalPoint((0, 0, i))
        for tag, value in {
            "0020|000e": uid,
            "0008|0018": f"{uid}.{i + 1}",
            "0008|0060": "CT",
            "0020|0013": str(i),
            "0020|0032": "\\".join(str(v) for v in position),
            "0020|0037": "1\\0\\0\\0\\1\\0",
        }.items():
            s.SetMetaData(tag, value)
        writer.SetFileName(str(tmp_path / f"slice{i}.dcm"))
        writer.Execute(s)
    text = describe_file(tmp_path)
    assert f"DICOM series {uid} (3 files)" in text
    assert "size: 5×4×3" in text and "spacing: 0.5 × 0.6 × 2 mm" in text
    assert "origin: 1 2 3 mm" in text


def test_unknown_and_missing(tmp_path):
    (tmp_path / "x.docx").write_text("hello")
    with pytest.raises(FileFormatError, match=r"x\.docx: unknown file type \(expected"):
        describe_file(tmp_path / "x.docx")
    with pytest.raises(ValueError, match=r"nope\.igs\.mha: no such file"):
        describe_file(tmp_path / "nope.igs.mha")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileFormatError, match="no DICOM series"):
        describe_file(tmp_path / "empty")
