"""3D Slicer Markups JSON (``.mrk.json``) point lists.

Slicer's point list ("Fiducial" markups) file, schema
:data:`MARKUPS_SCHEMA`: ``markups[0]`` has a ``coordinateSystem`` (``"LPS"``
or ``"RAS"``) and ``controlPoints``, each with ``id``, ``label``,
``position`` and ``positionStatus``. usnav's points are LPS millimetres, so
:func:`read_markups` converts a RAS file (``x, y → −x, −y``) and
:func:`write_markups` writes LPS unless asked otherwise.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from calib.io.atomic import atomic_write
from calib.io.errors import FileFormatError, require_file
from calib.transforms import as_points

__all__ = ["MARKUPS_SCHEMA", "read_markups", "write_markups"]

MARKUPS_SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
    "Resources/Schema/markups-schema-v1.0.3.json#"
)
_FLIP = np.array([-1.0, -1.0, 1.0])  # LPS <-> RAS for points
_SYSTEMS = ("LPS", "RAS")


def write_markups(
    path,
    points,
    labels=None,
    name: str = "F",
    coordinate_system: str = "LPS",
) -> None:
    """Write (N, 3) LPS points as a Slicer point list; stored in ``coordinate_system``.

    ``labels`` defaults to ``"{name}-1"``, ``"{name}-2"``... as Slicer names them.
    """
    path = Path(path)
    pts = as_points(points, "points")
    system = str(coordinate_system).upper()
    if system not in _SYSTEMS:
        raise ValueError(f"coordinate_system: expected 'LPS' or 'RAS', got {coordinate_system!r}")
    if labels is None:
        labels = [f"{name}-{i + 1}" for i in range(len(pts))]
    labels = [str(lb) for lb in labels]
    if len(labels) != len(pts):
        raise ValueError(f"labels: expected {len(pts)} labels (one per point), got {len(labels)}")
    stored = pts * _FLIP if system == "RAS" else pts
    control_points = [
        {
            "id": str(i + 1),
            "label": label,
            "description": "",
            "associatedNodeID": "",
            "position": [float(v) for v in p],
            "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
            "selected": True,
            "locked": False,
            "visibility": True,
            "positionStatus": "defined",
        }
        for i, (label, p) in enumerate(zip(labels, stored, strict=True))
    ]
    doc = {
        "@schema": MARKUPS_SCHEMA,
        "markups": [
            {
                "type": "Fiducial",
                "name": str(name),
                "coordinateSystem": system,
                "coordinateUnits": "mm",
                "locked": False,
                "fixedNumberOfControlPoints": False,
                "labelFormat": "%N-%d",
                "lastUsedControlPointNumber": len(pts),
                "controlPoints": control_points,
                "measurements": [],
            }
        ],
    }
    with atomic_write(path) as f:
        f.write(json.dumps(doc, indent=4) + "\n")


def read_markups(path) -> tuple[np.ndarray, list[str]]:
    """Read a Slicer point list: ``(points (N, 3) in LPS mm, labels)``.

    Every point list (``type`` ``"Fiducial"``) in the file is read, in order;
    control points whose ``positionStatus`` is not ``"defined"`` (placeholders
    Slicer keeps for points not yet placed) are skipped.
    """
    path = require_file(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FileFormatError(path, f"not valid JSON ({exc})") from None
    markups = doc.get("markups") if isinstance(doc, dict) else None
    if not isinstance(markups, list):
        raise FileFormatError(path, "not a Slicer markups file (no 'markups' list)")
    points: list[np.ndarray] = []
    labels: list[str] = []
    lists = [m for m in markups if isinstance(m, dict) and m.get("type") == "Fiducial"]
    if not lists:
        kinds = ", ".join(str(m.get("type")) for m in markups if isinstance(m, dict)) or "none"
        raise FileFormatError(path, f"no point list (type 'Fiducial') in the file (found: {kinds})")
    for k, m in enumerate(lists):
        system = str(m.get("coordinateSystem", "LPS")).upper()
        if system not in _SYSTEMS:
            raise FileFormatError(path, f"markups[{k}]: unknown coordinateSystem {system!r}")
        units = m.get("coordinateUnits", "mm")
        if units != "mm":
            raise FileFormatError(path, f"markups[{k}]: coordinateUnits {units!r}, expected 'mm'")
        for j, cp in enumerate(m.get("controlPoints", []) or []):
            if cp.get("positionStatus", "defined") != "defined":
                continue
            label = str(cp.get("label", f"{m.get('name', 'F')}-{j + 1}"))
            try:
                p = as_points(cp["position"], "position")[0]
            except (KeyError, TypeError, ValueError):
                raise FileFormatError(
                    path, f"control point {label!r}: position must be 3 finite numbers"
                ) from None
            points.append(p * _FLIP if system == "RAS" else p)
            labels.append(label)
    arr = np.array(points, dtype=np.float64).reshape(-1, 3)
    return arr, labels
