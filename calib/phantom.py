"""Calibration phantom definitions: wires and landmarks, in the phantom's frame (mm).

A phantom is data only: named wires (straight segments from a front to a back
end point), grouped in patterns such as PLUS's N-wire ("Z") pattern of three
wires whose middle one is diagonal (Pagoulatos et al., 2001; the fCal phantom
of PLUS, Lasso et al. 2014, doi:10.1109/TBME.2014.2322864), and landmarks
(divots touched with a tracked stylus to register the phantom).

Pattern kinds used by the probe calibration (:mod:`calib.nwire`):

- ``"NWire"``: exactly three coplanar wires, the outer two parallel;
- ``"MultiNWire"``: three or more coplanar wires in which every three adjacent
  wires form an N (seed 003, Fig. 4a: five wires give three N's that share
  wires, alternate wires parallel);
- ``"Wires"``: free wires with no pattern (seed 004's five non-parallel wires);
- anything else (``"CoplanarParallelWires"``...) is kept as read.

Ready-made phantoms are in :mod:`calib.phantoms_builtin`.

Files:

- our own small JSON/YAML format::

      {"name": "fCAL",
       "patterns": [{"type": "NWire",
                     "wires": [{"name": "1:E2_e2", "front": [20, 0, 10],
                                "back": [20, 40, 10]}, ...]}],
       "landmarks": [{"name": "#1", "position": [95, 5, 15]}],
       "description": {"Version": "1.2"}}

- a PLUS device-set configuration (``.xml``), read through
  :func:`calib.io.plus_config.read_plus_config`.

The files are read and written by :mod:`calib.io.phantom_files`
(:func:`~calib.io.phantom_files.load_phantom` picks by extension); this
module is the data and its dict form only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Wire",
    "WirePattern",
    "Landmark",
    "PhantomDefinition",
    "phantom_from_dict",
    "phantom_to_dict",
]

NWIRE = "NWire"
MULTI_NWIRE = "MultiNWire"
FREE_WIRES = "Wires"


def _vec3(value, what: str) -> tuple[float, float, float]:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: expected 3 numbers, got {value!r}") from None
    if arr.shape != (3,):
        raise ValueError(f"{what}: expected 3 numbers, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what}: contains NaN or infinite values")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


@dataclass(frozen=True)
class Wire:
    """A straight wire from ``front`` to ``back`` (3-vectors, mm, phantom frame)."""

    name: str
    front: tuple[float, float, float]
    back: tuple[float, float, float]

    def __post_init__(self):
        object.__setattr__(self, "name", str(self.name))
        front = _vec3(self.front, f"wire {self.name!r}: front")
        back = _vec3(self.back, f"wire {self.name!r}: back")
        if front == back:
            raise ValueError(f"wire {self.name!r}: front and back are the same point {front}")
        object.__setattr__(self, "front", front)
        object.__setattr__(self, "back", back)

    @property
    def length(self) -> float:
        """Length of the wire in mm."""
        return math.dist(self.front, self.back)


@dataclass(frozen=True)
class WirePattern:
    """Wires that the segmentation finds together, e.g. an N-wire (``kind="NWire"``)."""

    kind: str
    wires: tuple[Wire, ...]

    def __post_init__(self):
        wires = tuple(self.wires)
        for w in wires:
            if not isinstance(w, Wire):
                raise ValueError(
                    f"{self.kind} pattern: expected Wire objects, got {type(w).__name__}"
                )
        if self.kind == NWIRE and len(wires) != 3:
            names = ", ".join(w.name for w in wires) or "none"
            raise ValueError(f"NWire pattern: expected exactly 3 wires, got {len(wires)} ({names})")
        if self.kind == MULTI_NWIRE and len(wires) < 3:
            names = ", ".join(w.name for w in wires) or "none"
            raise ValueError(
                f"MultiNWire pattern: expected at least 3 wires, got {len(wires)} ({names})"
            )
        object.__setattr__(self, "wires", wires)


@dataclass(frozen=True)
class Landmark:
    """A named point of the phantom (mm, phantom frame), e.g. a stylus divot."""

    name: str
    position: tuple[float, float, float]

    def __post_init__(self):
        object.__setattr__(self, "name", str(self.name))
        object.__setattr__(self, "position", _vec3(self.position, f"landmark {self.name!r}"))


@dataclass(frozen=True)
class PhantomDefinition:
    """A calibration phantom: wire patterns, landmarks, free-form description."""

    name: str
    patterns: tuple[WirePattern, ...] = ()
    landmarks: tuple[Landmark, ...] = ()
    description: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "patterns", tuple(self.patterns))
        object.__setattr__(self, "landmarks", tuple(self.landmarks))
        object.__setattr__(self, "description", dict(self.description))
        seen: set[str] = set()
        for w in self.wires:
            if w.name in seen:
                raise ValueError(f"phantom {self.name!r}: wire name {w.name!r} used twice")
            seen.add(w.name)
        seen = set()
        for lm in self.landmarks:
            if lm.name in seen:
                raise ValueError(f"phantom {self.name!r}: landmark name {lm.name!r} used twice")
            seen.add(lm.name)

    @property
    def wires(self) -> tuple[Wire, ...]:
        """Every wire of every pattern, in order."""
        return tuple(w for p in self.patterns for w in p.wires)

    def n_patterns(self) -> tuple[WirePattern, ...]:
        """The N-wire patterns (``kind == "NWire"``), in order."""
        return tuple(p for p in self.patterns if p.kind == NWIRE)

    def wire(self, name: str) -> Wire:
        """The wire called ``name``."""
        for w in self.wires:
            if w.name == name:
                return w
        raise ValueError(f"phantom {self.name!r}: no wire named {name!r}")

    def landmark_positions(self) -> np.ndarray:
        """Landmark positions as an (N, 3) array, in the order of ``landmarks``."""
        return np.array([lm.position for lm in self.landmarks], dtype=np.float64).reshape(-1, 3)


# ---- dict form (JSON / YAML) ------------------------------------------------------------


def phantom_to_dict(phantom: PhantomDefinition) -> dict:
    """The JSON/YAML form of ``phantom`` (plain lists and strings)."""
    return {
        "name": phantom.name,
        "patterns": [
            {
                "type": p.kind,
                "wires": [
                    {"name": w.name, "front": list(w.front), "back": list(w.back)} for w in p.wires
                ],
            }
            for p in phantom.patterns
        ],
        "landmarks": [{"name": lm.name, "position": list(lm.position)} for lm in phantom.landmarks],
        "description": dict(phantom.description),
    }


def _get(mapping, key: str, where: str):
    if not isinstance(mapping, Mapping):
        raise ValueError(f"{where}: expected a mapping, got {type(mapping).__name__}")
    if key not in mapping:
        raise ValueError(f"{where}: missing key {key!r}")
    return mapping[key]


def phantom_from_dict(data) -> PhantomDefinition:
    """Build a :class:`PhantomDefinition` from its JSON/YAML form (ValueError names the fault)."""
    name = str(_get(data, "name", "phantom"))
    patterns = []
    for i, p in enumerate(data.get("patterns", []) or []):
        where = f"patterns[{i}]"
        kind = str(_get(p, "type", where))
        wires = []
        for j, w in enumerate(_get(p, "wires", where) or []):
            wwhere = f"{where}.wires[{j}]"
            wname = _get(w, "name", wwhere)
            wires.append(
                Wire(wname, _get(w, "front", f"wire {wname!r}"), _get(w, "back", f"wire {wname!r}"))
            )
        patterns.append(WirePattern(kind, tuple(wires)))
    landmarks = []
    for i, lm in enumerate(data.get("landmarks", []) or []):
        lname = _get(lm, "name", f"landmarks[{i}]")
        landmarks.append(Landmark(lname, _get(lm, "position", f"landmark {lname!r}")))
    description = data.get("description", {}) or {}
    if not isinstance(description, Mapping):
        raise ValueError("description: expected a mapping")
    return PhantomDefinition(name, tuple(patterns), tuple(landmarks), dict(description))
