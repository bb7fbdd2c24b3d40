"""Poses, points and pixel positions for the calibration commands, from whatever file holds them.

A calibration's poses come from a PLUS sequence file (one named tool
transform; ``StylusToReference`` is computed from ``StylusToTracker`` and
``ReferenceToTracker`` when the file records those, frames whose status is
not OK skipped and listed), a folder of 4×4 text matrices (one pose per
file, in file-name order), a CSV (per row 16 numbers of a row-major 4×4,
``x y z rx ry rz`` with a rotation vector in radians as a UR controller
gives, or ``x y z qx qy qz qw``; an optional header row) or JSON (a list of
4×4s or of such rows, under ``"poses"`` or bare, or a transforms JSON
``{name: 4×4}``). Points come as ``x,y,z`` text, CSV rows, JSON lists or
Slicer Markups (``.mrk.json``).

PLUS names ``AToBTransform`` map A into B, so ``StylusToReference`` gives
``reference_from_stylus``.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calib.io.errors import FileFormatError, require_file
from calib.io.numbers import parse_numbers
from calib.transforms import invert, transform_from_quaternion, transform_from_rotvec

__all__ = ["PoseInput", "read_poses", "read_points", "read_table", "pair_poses",
           "parse_point"]

_UNITS = {"mm": 1.0, "m": 1000.0}


@dataclass(frozen=True)
class PoseInput:
    """Poses read from one file: ``poses`` (N, 4, 4), a ``label`` per pose, the skipped ones.

    ``index`` is each kept pose's position among the ``total`` records of the
    file (frames, rows, files), so that two recordings can be paired record
    by record; ``skipped`` lists ``{"pose": label, "reason": text}``.
    """

    poses: np.ndarray
    labels: list
    index: np.ndarray
    total: int
    source: str
    skipped: list = field(default_factory=list)


def _units(units: str) -> float:
    if units not in _UNITS:
        raise ValueError(f"units: expected 'mm' or 'm', got {units!r}")
    return _UNITS[units]


def _plus_name(name: str) -> str:
    return name if name.endswith("Transform") else f"{name}Transform"


def _splits(name: str) -> list[tuple[str, str]]:
    """Every reading of ``AToB`` as (A, B): "To" followed by a capital, not at the start."""
    base = name[: -len("Transform")] if name.endswith("Transform") else name
    return [(base[:i], base[i + 2:]) for i in range(1, len(base) - 2)
            if base[i:i + 2] == "To" and base[i + 2].isupper()]


def _from_sequence(path: Path, transform: str | None) -> PoseInput:
    from calib.io.sequence import read_sequence

    seq = read_sequence(path)
    names = list(seq.transforms)
    if transform is None:
        if len(names) != 1:
            raise FileFormatError(path, f"holds {len(names)} transforms ({', '.join(names)}); "
                                  "choose one with --transform")
        transform = names[0]
    key = _plus_name(transform)
    n = len(seq)
    if key in seq.transforms:
        mats = seq.transforms[key]
        valid = seq.valid(key)
        reasons = [f"{key} status {s}" for s in seq.statuses[key]]
        source = f"{path} ({key})"
    else:
        found = None
        for a, b in _splits(key):
            for name in names:
                for a2, common in _splits(name):
                    other = f"{b}To{common}Transform"
                    if a2 == a and other in seq.transforms:
                        found = (name, other)
                        break
                if found:
                    break
            if found:
                break
        if found is None:
            raise FileFormatError(path, f"no transform {key} and no pair to compute it from "
                                  f"(has: {', '.join(names) or 'none'})")
        tool, ref = found
        x_from_tool = seq.transforms[tool]
        x_from_ref = seq.transforms[ref]
        valid_tool, valid_ref = seq.valid(tool), seq.valid(ref)
        valid = valid_tool & valid_ref
        mats = np.full((n, 4, 4), np.nan)
        for i in np.flatnonzero(valid):
            mats[i] = invert(x_from_ref[i]) @ x_from_tool[i]
        reasons = []
        for i in range(n):
            bad = [f"{nm} status {seq.statuses[nm][i]}" for nm, ok in
                   ((tool, valid_tool[i]), (ref, valid_ref[i])) if not ok]
            reasons.append(", ".join(bad))
        source = f"{path} ({key} = inverse({ref}) · {tool})"
    keep = np.flatnonzero(valid)
    skipped = [{"pose": f"frame {i}", "reason": reasons[i]} for i in np.flatnonzero(~valid)]
    if len(keep) == 0:
        raise FileFormatError(path, f"no frame has a valid {key} ({len(skipped)} frames skipped)")
    return PoseInput(poses=mats[keep], labels=[f"frame {i}" for i in keep], index=keep, total=n,
                     source=source, skipped=skipped)


def _from_folder(path: Path) -> PoseInput:
    from calib.io.transform_files import read_matrix_dir

    found = read_matrix_dir(path, "*.txt")
    if not found:
        raise FileFormatError(path, "no *.txt matrix files in this folder")
    labels = list(found)
    poses = np.stack([found[k] for k in labels])
    return PoseInput(poses=poses, labels=labels, index=np.arange(len(labels)),
                     total=len(labels), source=f"{path} ({len(labels)} matrix files)")


def read_table(path, columns: tuple[int, ...] | None = None, what: str = "rows") -> np.ndarray:
    """Numbers of a CSV (comma, semicolon, tab or space separated; one header row allowed).

    ``columns``: the accepted numbers of columns. Raises naming the file and
    the row (1-based, as an editor shows it) when a row is not numbers or has
    the wrong length.
    """
    path = require_file(path)
    text = path.read_text(encoding="utf-8-sig")
    rows = []
    header_seen = False
    for lineno, line in enumerate(text.splitlines(), 1):
        body = line.split("#", 1)[0].strip()
        if not body:
            continue
        cells = [c.strip().strip('"') for c in re.split(r"[,;\t ]+", body) if c.strip()]
        try:
            values = [float(c) for c in cells]
        except ValueError:
            if not rows and not header_seen:
                header_seen = True  # one header row before the numbers
                continue
            raise FileFormatError(path, f"row {lineno}: not a number in {cells}") from None
        if columns and len(values) not in columns:
            raise FileFormatError(path, f"row {lineno}: {len(values)} numbers, expected "
                                  f"{' or '.join(map(str, columns))} ({what})")
        if rows and len(values) != len(rows[0]):
            raise FileFormatError(path, f"row {lineno}: {len(values)} numbers but the first "
                                  f"row has {len(rows[0])}")
        rows.append(values)
    if not rows:
        raise FileFormatError(path, f"no {what} in this file")
    arr = np.array(rows)
    bad = ~np.all(np.isfinite(arr), axis=1)
    if np.any(bad):
        raise FileFormatError(path, f"data row {int(np.flatnonzero(bad)[0]) + 1} contains NaN or "
                              "infinite values")
    return arr


def _poses_from_rows(path: Path, arr: np.ndarray, scale: float) -> np.ndarray:
    width = arr.shape[1]
    if width == 16:
        poses = arr.reshape(-1, 4, 4).copy()
        poses[:, :3, 3] *= scale
        return poses
    if width == 6:
        return np.stack([transform_from_rotvec(np.r_[r[:3] * scale, r[3:]]) for r in arr])
    if width == 7:
        return np.stack([transform_from_quaternion(r[3:], r[:3] * scale) for r in arr])
    raise FileFormatError(path, f"rows of {width} numbers; expected 16 (a row-major 4x4), 6 "
                          "(x y z rx ry rz, rotation vector) or 7 (x y z qx qy qz qw)")


def _from_json(path: Path, scale: float) -> PoseInput:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FileFormatError(path, f"not valid JSON ({exc})") from None
    labels = None
    if isinstance(data, dict) and "poses" in data:
        data = data["poses"]
    elif isinstance(data, dict) and "transforms" in data or isinstance(data, dict) and all(
            isinstance(v, list) for v in data.values()):
        from calib.io.transform_files import read_transforms_json

        found = read_transforms_json(path)
        labels = list(found)
        data = [found[k].tolist() for k in labels]
    try:
        arr = np.array(data, dtype=np.float64)
    except (TypeError, ValueError):
        raise FileFormatError(path, "poses must be a list of 4x4 matrices or of rows of 6, 7 or "
                              "16 numbers") from None
    if arr.ndim == 3 and arr.shape[1:] == (4, 4):
        arr = arr.reshape(len(arr), 16)
    if arr.ndim != 2 or len(arr) == 0:
        raise FileFormatError(path, f"poses: expected a list of 4x4 matrices or rows, got shape "
                              f"{arr.shape}")
    bad = ~np.all(np.isfinite(arr), axis=1)
    if np.any(bad):
        raise FileFormatError(path, f"pose {int(np.flatnonzero(bad)[0])} contains NaN or "
                              "infinite values")
    poses = _poses_from_rows(path, arr, scale)
    labels = labels or [f"pose {i}" for i in range(len(poses))]
    return PoseInput(poses=poses, labels=labels, index=np.arange(len(poses)), total=len(poses),
                     source=str(path))


def read_poses(path, transform: str | None = None, units: str = "mm") -> PoseInput:
    """Read poses from a PLUS sequence, a folder of 4×4 text files, a CSV or a JSON file.

    ``transform`` names the sequence's tool transform (``StylusToReference``
    or ``StylusToReferenceTransform``); ``units`` (``"mm"`` or ``"m"``) is
    that of the translations in a CSV/JSON (sequences and matrix files are
    mm).
    """
    from calib.io.sequence import is_sequence_file

    scale = _units(units)
    path = Path(path)
    if path.is_dir():
        return _from_folder(path)
    if not path.exists():
        raise FileFormatError(path, "no such file")
    if is_sequence_file(path):
        return _from_sequence(path, transform)
    suffix = path.suffix.lower()
    if suffix == ".json":
        return _from_json(path, scale)
    if suffix in (".csv", ".tsv", ".txt"):
        arr = read_table(path, (6, 7, 16), "poses")
        poses = _poses_from_rows(path, arr, scale)
        return PoseInput(poses=poses, labels=[f"row {i + 1}" for i in range(len(poses))],
                         index=np.arange(len(poses)), total=len(poses), source=str(path))
    raise FileFormatError(path, "unknown pose file type (expected a PLUS sequence .igs.mha/"
                          ".seq.nrrd, a folder of .txt matrices, .csv or .json)")


def pair_poses(a: PoseInput, b: PoseInput, a_name: str, b_name: str
               ) -> tuple[np.ndarray, np.ndarray, list, list]:
    """Pair two recordings record by record, dropping records skipped in either.

    Returns ``(poses_a, poses_b, labels, skipped)``; raises when the
    recordings hold different numbers of records.
    """
    if a.total != b.total:
        raise ValueError(f"{a_name} and {b_name}: counts differ ({a.total} {a_name}, {b.total} "
                         f"{b_name}); they must be recorded in pairs")
    common = np.intersect1d(a.index, b.index)
    ia = np.searchsorted(a.index, common)
    ib = np.searchsorted(b.index, common)
    skipped = ([dict(s, source=a_name) for s in a.skipped]
               + [dict(s, source=b_name) for s in b.skipped])
    return a.poses[ia], b.poses[ib], [a.labels[i] for i in ia], skipped


def parse_point(text: str, name: str = "point") -> np.ndarray:
    """``"x,y,z"`` (commas or spaces) → a 3-vector, or raise naming the argument."""
    return parse_numbers(text, name, 3)


def read_points(path, what: str = "points") -> np.ndarray:
    """(N, 3) points from a CSV (3 numbers a row), a JSON list, or Slicer Markups (.mrk.json)."""
    path = require_file(path)
    name = path.name.lower()
    if name.endswith(".mrk.json"):
        from calib.io.markups import read_markups

        pts, _ = read_markups(path)
        return np.asarray(pts, dtype=np.float64)
    if name.endswith(".json"):
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise FileFormatError(path, f"not valid JSON ({exc})") from None
        if isinstance(data, dict) and "points" in data:
            data = data["points"]
        try:
            arr = np.array(data, dtype=np.float64)
        except (TypeError, ValueError):
            raise FileFormatError(path, f"{what}: expected a list of [x, y, z]") from None
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise FileFormatError(path, f"{what}: expected a list of [x, y, z], got shape "
                                  f"{arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise FileFormatError(path, f"{what}: contains NaN or infinite values")
        return arr
    return read_table(path, (3,), what)
