"""PLUS toolkit XML files: device-set configurations and probe-calibration results.

A PLUS device-set configuration (``PlusDeviceSet_*.xml``) holds

- ``<CoordinateDefinitions><Transform From="A" To="B" Matrix="16 numbers"
  Error=".." Date=".."/>``: fixed transforms. PLUS's ``From=A To=B`` matrix
  maps points from A to B, so it is usnav's ``b_from_a``;
- ``<PhantomDefinition>``: the calibration phantom's wires and landmarks, in
  one of two forms found in PLUS's own test data::

      <Geometry><Pattern Type="NWire"><Wire Name=".." EndPointFront="x y z"
                EndPointBack="x y z"/>...</Pattern>...</Geometry>     (fCal 1.2)
      <Geometry><NWire><Wire Id="1" Name=".." EndPointFront=".."
                EndPointBack=".."/>...</NWire>...</Geometry>          (older)

  plus ``<Landmarks><Landmark Name=".." Position="x y z"/></Landmarks>``;
- ``<VolumeReconstruction>`` and ``<Segmentation>`` settings (attributes).

A probe-calibration result (``*.results.xml``, root ``ProbeCalibrationResult``)
holds the Image→Probe matrix, PLUS's error statistics (PRE3D, the 3D
reprojection error of the middle wires, on the calibration and the held-out
validation frames; the 2D reprojection error per wire) and, per frame, the
wire points PLUS segmented. See :func:`read_plus_calibration_result`.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calib.io.errors import FileFormatError, about_flag, require_file
from calib.phantom import Landmark, PhantomDefinition, Wire, WirePattern
from calib.transforms import as_transform, invert

__all__ = [
    "load_image_to_probe",
    "PlusConfig",
    "PlusCalibrationFrame",
    "PlusCalibrationResult",
    "read_plus_config",
    "read_plus_calibration_result",
    "parse_attribute_value",
]


def _parse_xml(path) -> tuple[Path, ET.Element]:
    path = require_file(path)
    try:
        return path, ET.parse(path).getroot()
    except ET.ParseError as exc:
        line, col = exc.position
        msg = str(exc).split(":", 1)[0]
        raise FileFormatError(path, f"malformed XML ({msg}, line {line}, column {col})") from None


def _numbers(path: Path, text: str | None, what: str, count: int | None = None) -> np.ndarray:
    if text is None:
        raise FileFormatError(path, f"{what}: missing")
    try:
        values = np.array([float(t) for t in text.split()], dtype=np.float64)
    except ValueError:
        short = " ".join(text.split())[:60]
        raise FileFormatError(path, f"{what}: not a list of numbers ({short!r})") from None
    if count is not None and values.size != count:
        raise FileFormatError(path, f"{what}: expected {count} numbers, got {values.size}")
    if not np.all(np.isfinite(values)):
        raise FileFormatError(path, f"{what}: contains NaN or infinite values")
    return values


def _matrix(path: Path, text: str | None, what: str) -> np.ndarray:
    m = _numbers(path, text, f"{what} Matrix", 16).reshape(4, 4)
    try:
        return as_transform(m, f"{what} Matrix")
    except ValueError as exc:
        raise FileFormatError(path, str(exc)) from None


def parse_attribute_value(text: str):
    """An XML attribute as a number, a tuple of numbers, or the stripped string.

    ``"0.5 0.5 0.5"`` → ``(0.5, 0.5, 0.5)``; ``"167 62"`` → ``(167, 62)``;
    ``"1"`` → ``1``; ``"LINEAR"`` → ``"LINEAR"``.
    """
    tokens = text.split()
    if not tokens:
        return text.strip()
    values = []
    for t in tokens:
        try:
            values.append(int(t))
        except ValueError:
            try:
                values.append(float(t))
            except ValueError:
                return " ".join(tokens)
    if any(isinstance(v, float) for v in values):
        values = [float(v) for v in values]
    return values[0] if len(values) == 1 else tuple(values)


def _attributes(element: ET.Element | None) -> dict:
    if element is None:
        return {}
    return {k: parse_attribute_value(v) for k, v in element.attrib.items()}


# ---- device-set configuration ---------------------------------------------------------------


@dataclass(eq=False)
class PlusConfig:
    """What usnav uses from a PLUS device-set configuration.

    Attributes:
        transforms: ``(from_frame, to_frame)`` → 4×4, i.e. ``to_from_from``.
        transform_info: same keys → the other attributes (``Error`` as float, ``Date``).
        phantom: the ``<PhantomDefinition>``, if any.
        volume_reconstruction: attributes of ``<VolumeReconstruction>``, numbers parsed.
        segmentation: attributes of ``<Segmentation>``, numbers parsed.
        raw: the root element, for anything else.
    """

    path: Path
    transforms: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)
    transform_info: dict[tuple[str, str], dict] = field(default_factory=dict)
    phantom: PhantomDefinition | None = None
    volume_reconstruction: dict = field(default_factory=dict)
    segmentation: dict = field(default_factory=dict)
    raw: ET.Element | None = None

    def get(self, to: str, frm: str) -> np.ndarray:
        """``to_from_frm``: the stored matrix, or the inverse of the stored opposite one."""
        if (frm, to) in self.transforms:
            return self.transforms[(frm, to)].copy()
        if (to, frm) in self.transforms:
            return invert(self.transforms[(to, frm)])
        have = ", ".join(f"{a}->{b}" for a, b in self.transforms) or "none"
        raise ValueError(
            f"{self.path}: no transform between {frm!r} and {to!r} in CoordinateDefinitions "
            f"(has: {have})"
        )

    def as_frame_edges(self) -> list[tuple[str, str, np.ndarray]]:
        """``(to, from, to_from_from)`` for every coordinate definition, for a frame graph."""
        return [(to, frm, m.copy()) for (frm, to), m in self.transforms.items()]


def _wire(path: Path, element: ET.Element, index: int) -> Wire:
    name = element.get("Name")
    if name is None:
        name = element.get("Id", f"#{index + 1}")
    what = f"Wire {name!r}"
    for attr in ("EndPointFront", "EndPointBack"):
        if element.get(attr) is None:
            raise FileFormatError(path, f"{what}: no {attr} attribute")
    front = _numbers(path, element.get("EndPointFront"), f"{what} EndPointFront", 3)
    back = _numbers(path, element.get("EndPointBack"), f"{what} EndPointBack", 3)
    try:
        return Wire(name, front, back)
    except ValueError as exc:
        raise FileFormatError(path, str(exc)) from None


def _phantom(path: Path, element: ET.Element) -> PhantomDefinition:
    desc_el = element.find("Description")
    description = dict(desc_el.attrib) if desc_el is not None else {}
    geometry = element.find("Geometry")
    if geometry is None:
        raise FileFormatError(path, "PhantomDefinition: no <Geometry> element")
    patterns = []
    count = 0
    for child in geometry:
        if child.tag == "Pattern":
            kind = child.get("Type")
            if not kind:
                raise FileFormatError(path, "PhantomDefinition: a <Pattern> has no Type attribute")
        elif child.tag == "NWire":
            kind = "NWire"
        else:
            continue  # Landmarks, Registration, ...
        wires = []
        for w in child.findall("Wire"):
            wires.append(_wire(path, w, count))
            count += 1
        try:
            patterns.append(WirePattern(kind, tuple(wires)))
        except ValueError as exc:
            raise FileFormatError(path, f"PhantomDefinition: {exc}") from None
    landmarks = []
    for i, lm in enumerate(geometry.iter("Landmark")):
        name = lm.get("Name", f"#{i + 1}")
        pos = _numbers(path, lm.get("Position"), f"Landmark {name!r} Position", 3)
        landmarks.append(Landmark(name, pos))
    name = description.get("Name") or "phantom"
    try:
        return PhantomDefinition(name, tuple(patterns), tuple(landmarks), description)
    except ValueError as exc:
        raise FileFormatError(path, str(exc)) from None


def _coordinate_definitions(path: Path, root: ET.Element):
    transforms: dict[tuple[str, str], np.ndarray] = {}
    info: dict[tuple[str, str], dict] = {}
    for defs in root.iter("CoordinateDefinitions"):
        for t in defs.findall("Transform"):
            frm, to = t.get("From"), t.get("To")
            if not frm or not to:
                raise FileFormatError(path, "CoordinateDefinitions: a <Transform> lacks From or To")
            what = f"Transform From={frm} To={to}"
            if (frm, to) in transforms:
                raise FileFormatError(path, f"{what}: defined twice")
            transforms[(frm, to)] = _matrix(path, t.get("Matrix"), what)
            extra = {}
            for k, v in t.attrib.items():
                if k in ("From", "To", "Matrix"):
                    continue
                extra[k] = parse_attribute_value(v) if k == "Error" else v
            info[(frm, to)] = extra
    return transforms, info


def read_plus_config(path) -> PlusConfig:
    """Read a PLUS device-set configuration XML.

    Raises :class:`~calib.io.errors.FileFormatError` (a ``ValueError``) naming
    the file and the element at fault: malformed XML, a ``Matrix`` without 16
    numbers (naming its From/To), a ``Wire`` without an end point (naming the
    wire), an N-wire pattern without three wires.
    """
    path, root = _parse_xml(path)
    transforms, info = _coordinate_definitions(path, root)
    phantom_el = root.find(".//PhantomDefinition")
    phantom = _phantom(path, phantom_el) if phantom_el is not None else None
    return PlusConfig(
        path=path,
        transforms=transforms,
        transform_info=info,
        phantom=phantom,
        volume_reconstruction=_attributes(root.find(".//VolumeReconstruction")),
        segmentation=_attributes(root.find(".//Segmentation")),
        raw=root,
    )


# ---- probe-calibration result --------------------------------------------------------------


@dataclass(eq=False)
class PlusCalibrationFrame:
    """One frame of a PLUS probe-calibration report.

    Attributes:
        index: frame number within its set (calibration or validation).
        status: PLUS's ``SegmentationStatus`` (``"OK"`` or a failure).
        timestamp: seconds (NaN if absent).
        points: wire name → (3,) segmented position in pixels ``(u, v, 0)``.
        errors_3d_mm: middle-wire name → 3D reprojection error (mm).
        errors_2d_px: wire name → (2,) 2D reprojection error (pixels).
        transforms: PLUS name (``"ProbeToTrackerTransform"``) → 4×4 (``tracker_from_probe``).
    """

    index: int
    status: str
    timestamp: float
    points: dict[str, np.ndarray]
    errors_3d_mm: dict[str, float]
    errors_2d_px: dict[str, np.ndarray]
    transforms: dict[str, np.ndarray]


@dataclass(eq=False)
class PlusCalibrationResult:
    """PLUS's probe calibration: matrix, error statistics, per-frame data.

    Attributes:
        probe_from_image: the Image→Probe matrix (pixels → mm, includes the spacing).
        transforms: every ``<CalibrationResults><Transform>``, ``(from, to)`` → 4×4.
        pre3d: ``{"validation_mean_mm", "validation_std_mm", "calibration_mean_mm",
            "calibration_std_mm"}`` from ``ReprojectionError3DStatistics``.
        reprojection_2d: wire name → ``{"validation_mean_px": (2,), "validation_std_px",
            "calibration_mean_px", "calibration_std_px"}``.
        validation_frames / calibration_frames: per-frame data, in file order.
    """

    path: Path
    probe_from_image: np.ndarray
    transforms: dict[tuple[str, str], np.ndarray]
    pre3d: dict[str, float]
    reprojection_2d: dict[str, dict[str, np.ndarray]]
    validation_frames: list[PlusCalibrationFrame]
    calibration_frames: list[PlusCalibrationFrame]
    raw: ET.Element | None = None


_PRE3D_KEYS = {
    "ValidationMeanMm": "validation_mean_mm",
    "ValidationStdDevMm": "validation_std_mm",
    "CalibrationMeanMm": "calibration_mean_mm",
    "CalibrationStdDevMm": "calibration_std_mm",
}
_IPE_KEYS = {
    "ValidationMeanPx": "validation_mean_px",
    "ValidationStdDevPx": "validation_std_px",
    "CalibrationMeanPx": "calibration_mean_px",
    "CalibrationStdDevPx": "calibration_std_px",
}


def _calibration_frame(path: Path, el: ET.Element, where: str) -> PlusCalibrationFrame:
    index = int(_numbers(path, el.get("Index"), f"{where} Frame Index", 1)[0])
    what = f"{where} Frame {index}"
    points = {}
    seg = el.find("SegmentedPoints")
    for p in seg.findall("Point") if seg is not None else []:
        wire = p.get("WireName", "")
        points[wire] = _numbers(path, p.get("Position"), f"{what} Point {wire!r}", 3)
    errors_3d = {}
    for e in el.iterfind("ReprojectionError3DList/ReprojectionError3D"):
        wire = e.get("WireName", "")
        errors_3d[wire] = float(_numbers(path, e.get("ErrorMm"), f"{what} {wire!r} ErrorMm", 1)[0])
    errors_2d = {}
    for e in el.iterfind("ReprojectionError2DList/ReprojectionError2D"):
        wire = e.get("WireName", "")
        errors_2d[wire] = _numbers(path, e.get("ErrorPx"), f"{what} {wire!r} ErrorPx", 2)
    timestamp = np.nan
    transforms = {}
    tracked = el.find("TrackedFrame")
    if tracked is not None:
        for f in tracked.findall("CustomFrameField"):
            name, value = f.get("Name", ""), f.get("Value")
            if name == "Timestamp":
                timestamp = float(_numbers(path, value, f"{what} Timestamp", 1)[0])
            elif name.endswith("Transform"):
                transforms[name] = _numbers(path, value, f"{what} {name}", 16).reshape(4, 4)
        if np.isnan(timestamp) and tracked.get("Timestamp") is not None:
            timestamp = float(_numbers(path, tracked.get("Timestamp"), f"{what} Timestamp", 1)[0])
    return PlusCalibrationFrame(
        index=index,
        status=el.get("SegmentationStatus", "OK"),
        timestamp=timestamp,
        points=points,
        errors_3d_mm=errors_3d,
        errors_2d_px=errors_2d,
        transforms=transforms,
    )


def read_plus_calibration_result(path) -> PlusCalibrationResult:
    """Read a PLUS probe-calibration report (``ProbeCalibrationResult`` XML).

    Gives the Image→Probe matrix (``probe_from_image``), PLUS's PRE3D and 2D
    reprojection statistics, and the per-frame segmented points and errors of
    the calibration and validation sets.
    """
    path, root = _parse_xml(path)
    if root.tag != "ProbeCalibrationResult":
        raise FileFormatError(
            path, f"root element is <{root.tag}>, expected <ProbeCalibrationResult>"
        )
    results = root.find("CalibrationResults")
    if results is None:
        raise FileFormatError(path, "no <CalibrationResults> element")
    transforms: dict[tuple[str, str], np.ndarray] = {}
    for t in results.findall("Transform"):
        frm, to = t.get("From", ""), t.get("To", "")
        transforms[(frm, to)] = _matrix(path, t.get("Matrix"), f"Transform From={frm} To={to}")
    if ("Image", "Probe") not in transforms:
        raise FileFormatError(path, "CalibrationResults: no Transform From=Image To=Probe")

    report = root.find("ErrorReport")
    pre3d: dict[str, float] = {}
    ipe: dict[str, dict[str, np.ndarray]] = {}
    validation: list[PlusCalibrationFrame] = []
    calibration: list[PlusCalibrationFrame] = []
    if report is not None:
        stats = report.find("ReprojectionError3DStatistics")
        if stats is not None:
            for attr, key in _PRE3D_KEYS.items():
                if attr in stats.attrib:
                    pre3d[key] = float(_numbers(path, stats.get(attr), attr, 1)[0])
        for w in report.iterfind("ReprojectionError2DStatistics/Wire"):
            wire = w.get("Name", "")
            ipe[wire] = {
                key: _numbers(path, w.get(attr), f"Wire {wire!r} {attr}", 2)
                for attr, key in _IPE_KEYS.items()
                if attr in w.attrib
            }
        for tag, out in (("ValidationData", validation), ("CalibrationData", calibration)):
            block = report.find(tag)
            for el in block.findall("Frame") if block is not None else []:
                out.append(_calibration_frame(path, el, tag))
    return PlusCalibrationResult(
        path=path,
        probe_from_image=transforms[("Image", "Probe")],
        transforms=transforms,
        pre3d=pre3d,
        reprojection_2d=ipe,
        validation_frames=validation,
        calibration_frames=calibration,
        raw=root,
    )


def load_image_to_probe(path) -> np.ndarray:
    """``probe_from_image`` from a 4×4 file (text, JSON, ITK) or a PLUS configuration XML."""
    from calib.io.transform_files import read_transform

    with about_flag("--image-to-probe"):
        path = require_file(path)
    if path.suffix.lower() == ".xml":
        return read_plus_config(path).get("Probe", "Image")
    return read_transform(path)
