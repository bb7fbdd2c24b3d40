"""Transform files: ITK transform files (for 3D Slicer), plain-text matrices, JSON.

Conventions
-----------
usnav's millimetre frames are LPS, as SimpleITK images are. Every reader here
returns, and every writer takes, the usnav matrix ``a_from_b`` (maps points
from frame b to frame a).

ITK transform files (``.tfm``, ``.txt``, ``.h5``, ``.mat``) hold the
*resampling* transform, which maps points of the fixed (parent) space into
the moving (child) space: for ``a_from_b`` the file holds
``b_from_a = inverse(a_from_b)``, in LPS. 3D Slicer reads such a file as a
transform node whose "to parent" matrix is the inverse of the file's, in RAS
(``RAS = F·LPS·F`` with ``F = diag(-1, -1, 1, 1)``). So after
``write_itk_transform(path, a_from_b)``, a node in frame b placed under the
loaded transform appears in frame a, and :func:`slicer_matrix` gives the 4×4
Slicer shows. :func:`read_itk_transform` inverts back and returns ``a_from_b``.

An ITK matrix transform maps ``p → A(p − c) + c + t`` (matrix A, center c,
translation t), so its 4×4 is ``[A | t + c − A c]``.

Plain text (``.txt`` not starting with ``#Insight Transform File``): four rows
of four numbers, or sixteen numbers on one line, row-major; ``#`` starts a
comment. JSON: ``{"transforms": {"a_from_b": {"matrix": [[..]x4],
"units": "mm"}}, "metadata": {...}}``; a bare ``{"a_from_b": [[..]x4]}``
mapping is read too.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from calib.io.atomic import atomic_path, atomic_write
from calib.io.errors import FileFormatError, require_file
from calib.transforms import as_transform, check_rigid, euler_from_transform, invert

__all__ = [
    "ITK_SUFFIXES",
    "LPS_TO_RAS",
    "lps_to_ras",
    "ras_to_lps",
    "slicer_matrix",
    "read_itk_transform",
    "write_itk_transform",
    "read_matrix",
    "write_matrix",
    "read_matrix_dir",
    "read_transforms_json",
    "write_transforms_json",
    "read_transform",
    "write_transform",
    "is_itk_transform_file",
]

ITK_SUFFIXES = (".tfm", ".txt", ".h5", ".hdf5", ".mat")
ITK_MAGIC = "#Insight Transform File"
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


def lps_to_ras(matrix) -> np.ndarray:
    """The same transform with both its frames expressed in RAS instead of LPS: ``F·M·F``."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"matrix: expected a 4x4 matrix, got shape {m.shape}")
    return LPS_TO_RAS @ m @ LPS_TO_RAS


def ras_to_lps(matrix) -> np.ndarray:
    """Inverse of :func:`lps_to_ras` (the same operation: F is its own inverse)."""
    return lps_to_ras(matrix)


def slicer_matrix(a_from_b) -> np.ndarray:
    """The RAS "to parent" matrix 3D Slicer shows for the file written from ``a_from_b``."""
    return lps_to_ras(as_transform(a_from_b, "a_from_b"))


def _fmt(value: float) -> str:
    s = repr(float(value))
    return s[:-2] if s.endswith(".0") else s


def _require_file(path: Path) -> None:
    require_file(path)  # says "is a folder, not a file" etc. rather than "no such file"


def _checked(path: Path, matrix, what: str = "matrix") -> np.ndarray:
    """``as_transform`` with the file named in the error."""
    try:
        return as_transform(matrix, what)
    except ValueError as exc:
        raise FileFormatError(path, str(exc)) from None


# ---- ITK transform files --------------------------------------------------------------------


def is_itk_transform_file(path) -> bool:
    """True for ``.tfm``/``.h5``/``.hdf5``/``.mat`` and a ``.txt`` that starts like an ITK file."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext in (".tfm", ".h5", ".hdf5", ".mat"):
        return True
    if ext == ".txt" and path.is_file():
        with open(path, encoding="latin-1") as f:
            return f.read(len(ITK_MAGIC)) == ITK_MAGIC
    return False


def _itk_matrix(path: Path, tx: sitk.Transform) -> np.ndarray:
    """4×4 of a linear SimpleITK transform (one-component composites unwrapped)."""
    if isinstance(tx, sitk.CompositeTransform):
        n = tx.GetNumberOfTransforms()
        if n != 1:
            raise FileFormatError(path, f"composite transform with {n} parts; expected one")
        tx = tx.GetNthTransform(0)
    if tx.GetDimension() != 3:
        raise FileFormatError(path, f"{tx.GetDimension()}D transform; expected 3D")
    out = np.eye(4)
    if hasattr(tx, "GetMatrix") and hasattr(tx, "GetCenter"):
        a = np.array(tx.GetMatrix(), dtype=np.float64).reshape(3, 3)
        t = np.array(tx.GetTranslation(), dtype=np.float64)
        c = np.array(tx.GetCenter(), dtype=np.float64)
        out[:3, :3] = a
        out[:3, 3] = t + c - a @ c
        return _checked(path, out)
    # Translation/Scale/identity transforms: read the map off its action, then check linearity.
    try:
        origin = np.array(tx.TransformPoint((0.0, 0.0, 0.0)))
        for i in range(3):
            e = np.zeros(3)
            e[i] = 1.0
            out[:3, i] = np.array(tx.TransformPoint(tuple(e))) - origin
        out[:3, 3] = origin
        probe = np.array([13.7, -42.1, 88.3])
        mapped = np.array(tx.TransformPoint(tuple(probe)))
    except RuntimeError:
        mapped, probe = None, None
    if mapped is None or not np.allclose(mapped, out[:3, :3] @ probe + out[:3, 3], atol=1e-6):
        raise FileFormatError(path, f"{tx.GetName()} is not a linear (matrix) transform")
    return _checked(path, out)


def read_itk_transform(path) -> np.ndarray:
    """Read an ITK transform file and return usnav's ``a_from_b`` (LPS).

    The file holds ``b_from_a`` (ITK's resampling direction); this returns its
    inverse, so ``read_itk_transform(p)`` undoes ``write_itk_transform(p, m)``.
    """
    path = Path(path)
    _require_file(path)
    try:
        tx = sitk.ReadTransform(str(path))
    except RuntimeError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        reason = lines[-1] if lines else ""
        if reason.startswith(("sitk::ERROR", "ITK ERROR")) or len(reason) > 120:
            reason = ""
        raise FileFormatError(
            path, "not a readable ITK transform file" + (f" ({reason})" if reason else "")
        ) from None
    b_from_a = _itk_matrix(path, tx)
    if abs(np.linalg.det(b_from_a[:3, :3])) < 1e-12:
        raise FileFormatError(path, "transform matrix is singular (cannot be inverted)")
    return invert(b_from_a)


def write_itk_transform(path, a_from_b, rigid: bool = False) -> None:
    """Write ``a_from_b`` as an ITK transform file that 3D Slicer loads (see module docstring).

    The file holds ``inverse(a_from_b)`` in LPS, as an ``AffineTransform``
    (exact, any invertible matrix) or, with ``rigid=True``, an
    ``Euler3DTransform`` after checking that the matrix is rigid (a
    ``ValueError`` naming the file otherwise). Format from the extension:
    ``.tfm``/``.txt`` text, ``.h5`` HDF5, ``.mat`` MATLAB.
    """
    path = Path(path)
    if path.suffix.lower() not in ITK_SUFFIXES:
        raise FileFormatError(
            path, f"not an ITK transform file name (expected {', '.join(ITK_SUFFIXES)})"
        )
    m = _checked(path, a_from_b, "a_from_b")
    if rigid:
        try:
            check_rigid(m, "a_from_b")
        except ValueError as exc:
            raise FileFormatError(path, str(exc)) from None
    if abs(np.linalg.det(m[:3, :3])) < 1e-12:
        raise FileFormatError(path, "a_from_b: matrix is singular (cannot be inverted)")
    b_from_a = invert(m)
    if rigid:
        params = euler_from_transform(b_from_a)
        tx = sitk.Euler3DTransform()
        tx.SetRotation(*params[:3])
        tx.SetTranslation(tuple(params[3:]))
    else:
        tx = sitk.AffineTransform(3)
        tx.SetMatrix(tuple(b_from_a[:3, :3].reshape(-1)))
        tx.SetTranslation(tuple(b_from_a[:3, 3]))
    with atomic_path(path) as tmp:
        try:
            sitk.WriteTransform(tx, str(tmp))
        except RuntimeError:
            raise FileFormatError(path, "SimpleITK could not write the transform") from None


# ---- plain text matrices --------------------------------------------------------------------


def _parse_matrix_text(path: Path, text: str) -> np.ndarray:
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        body = line.split("#", 1)[0].replace(",", " ").strip()
        if not body:
            continue
        try:
            rows.append([float(t) for t in body.split()])
        except ValueError:
            raise FileFormatError(path, f"line {lineno}: not a number in {body!r}") from None
    if len(rows) == 1 and len(rows[0]) == 16:
        m = np.array(rows[0]).reshape(4, 4)
    elif len(rows) == 4 and all(len(r) == 4 for r in rows):
        m = np.array(rows)
    else:
        shape = "x".join(str(len(r)) for r in rows) or "nothing"
        raise FileFormatError(
            path,
            f"expected 4 rows of 4 numbers or 16 numbers on one line, got rows of {shape} numbers",
        )
    return _checked(path, m)


def read_matrix(path) -> np.ndarray:
    """Read a 4×4 from a text file (4 rows of 4, or 16 on one line; ``#`` comments)."""
    path = Path(path)
    _require_file(path)
    return _parse_matrix_text(path, path.read_text(encoding="utf-8"))


def write_matrix(path, matrix, comment: str | None = None) -> None:
    """Write a 4×4 as 4 rows of 4 numbers (repr-exact), with an optional ``#`` comment line."""
    path = Path(path)
    m = _checked(path, matrix)
    lines = []
    if comment:
        lines += [f"# {c}" for c in str(comment).splitlines()]
    lines += [" ".join(_fmt(v) for v in row) for row in m]
    with atomic_write(path) as f:
        f.write("\n".join(lines) + "\n")


def read_matrix_dir(folder, pattern: str = "*.txt") -> dict[str, np.ndarray]:
    """Every ``pattern`` file of ``folder`` read with :func:`read_transform`, keyed by file stem."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileFormatError(folder, "no such folder")
    out = {}
    for p in sorted(folder.glob(pattern)):
        if p.is_file():
            out[_json_stem(p) if p.suffix.lower() == ".json" else p.stem] = read_transform(p)
    return out


# ---- JSON -----------------------------------------------------------------------------------


def _load_json(path: Path):
    _require_file(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FileFormatError(path, f"not valid JSON ({exc})") from None


def read_transforms_json(path) -> dict[str, np.ndarray]:
    """Read ``{"transforms": {name: {"matrix": 4x4, "units": "mm"}}}`` or ``{name: 4x4}``."""
    path = Path(path)
    data = _load_json(path)
    if not isinstance(data, Mapping):
        raise FileFormatError(path, f"expected a JSON object, got {type(data).__name__}")
    if "transforms" in data:
        entries = data["transforms"]
        if not isinstance(entries, Mapping):
            raise FileFormatError(path, "'transforms' must be an object of name: transform")
    else:
        entries = data
    out = {}
    for name, entry in entries.items():
        if isinstance(entry, Mapping):
            if "matrix" not in entry:
                raise FileFormatError(path, f"transform {name!r}: missing key 'matrix'")
            units = entry.get("units", "mm")
            if units != "mm":
                raise FileFormatError(path, f"transform {name!r}: units {units!r}, expected 'mm'")
            matrix = entry["matrix"]
        else:
            matrix = entry
        try:
            arr = np.array(matrix, dtype=np.float64)
        except (TypeError, ValueError):
            raise FileFormatError(path, f"transform {name!r}: matrix is not numbers") from None
        if arr.shape == (16,):
            arr = arr.reshape(4, 4)
        out[str(name)] = _checked(path, arr, f"transform {name!r}")
    if not out:
        raise FileFormatError(path, "no transforms in this file")
    return out


def write_transforms_json(path, transforms: Mapping, metadata: Mapping | None = None) -> None:
    """Write named 4×4 transforms (``{"a_from_b": m}``) and optional metadata as JSON."""
    path = Path(path)
    if not isinstance(transforms, Mapping) or not transforms:
        raise FileFormatError(path, "transforms: expected a non-empty mapping of name: 4x4")
    body = {}
    for name, m in transforms.items():
        arr = _checked(path, m, f"transform {name!r}")
        body[str(name)] = {"matrix": arr.tolist(), "units": "mm"}
    doc = {"transforms": body, "metadata": dict(metadata or {})}
    try:
        text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    except (TypeError, ValueError) as exc:
        raise FileFormatError(path, f"metadata cannot be written as JSON ({exc})") from None
    with atomic_write(path) as f:
        f.write(text)


# ---- dispatch -------------------------------------------------------------------------------


def _json_stem(path: Path) -> str:
    return path.name[: -len(".json")] if path.name.lower().endswith(".json") else path.stem


def read_transform(path) -> np.ndarray:
    """Read one ``a_from_b`` from any supported file, by extension.

    ``.tfm``/``.h5``/``.hdf5``/``.mat``: ITK (file holds the inverse, see the
    module docstring); ``.txt``: ITK if it starts ``#Insight Transform File``,
    else a plain matrix; ``.json``: a transforms JSON holding exactly one.
    """
    path = Path(path)
    _require_file(path)
    ext = path.suffix.lower()
    if ext == ".json":
        found = read_transforms_json(path)
        if len(found) != 1:
            raise FileFormatError(
                path,
                f"holds {len(found)} transforms ({', '.join(found)}); use read_transforms_json",
            )
        return next(iter(found.values()))
    if is_itk_transform_file(path):
        return read_itk_transform(path)
    if ext == ".txt":
        return read_matrix(path)
    raise FileFormatError(
        path, "unknown transform file type (expected .tfm, .h5, .hdf5, .mat, .txt, .json)"
    )


def write_transform(path, a_from_b, rigid: bool = False, itk_text: bool = False) -> None:
    """Write one ``a_from_b``, format from the extension (inverse of :func:`read_transform`).

    ``.txt`` is a plain matrix unless ``itk_text=True``; ``.json`` is a
    transforms JSON with one entry named after the file (``x.json`` → ``"x"``).
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".json":
        write_transforms_json(path, {_json_stem(path): a_from_b})
    elif ext == ".txt" and not itk_text:
        if rigid:
            try:
                check_rigid(_checked(path, a_from_b, "a_from_b"), "a_from_b")
            except ValueError as exc:
                raise FileFormatError(path, str(exc)) from None
        write_matrix(path, a_from_b)
    elif ext in ITK_SUFFIXES:
        write_itk_transform(path, a_from_b, rigid=rigid)
    else:
        raise FileFormatError(
            path, "unknown transform file type (expected .tfm, .h5, .hdf5, .mat, .txt, .json)"
        )
