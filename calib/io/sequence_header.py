"""PLUS sequence headers through SimpleITK: read them into a sequence, write one back.

Reading (:func:`_open_reader`, :func:`_read_header`): SimpleITK reads the
image information only, its ``GetMetaDataKeys()`` lists the custom PLUS
fields, and they are sorted into a :class:`~calib.io.tracked_sequence.TrackedSequence`
without pixels (per-frame ``Seq_FrameNNNN_*`` transforms, statuses,
timestamps and other fields; global fields), with a one-line
:class:`~calib.io.errors.SequenceFormatError` for whatever does not fit (a
MetaImage header missing a required field, a frame-count mismatch, a
transform without 16 numbers...). :func:`calib.io.describe.describe_file`
uses the same two to summarise a sequence without decoding a pixel. In an
NRRD file, PLUS's ``ultrasound image orientation`` / ``ultrasound image type``
and per-frame ``Status`` are read under their MetaImage names
(``UltrasoundImageOrientation``, ``UltrasoundImageType``, ``ImageStatus``).

Writing (:func:`_frame_fields`, the per-frame fields of both formats;
:func:`_sequence_image`, a MetaImage file): the frames as a SimpleITK image with
every field as string metadata, which its MetaImage writer puts back into the
header (NRRD files are written by :mod:`calib.io.sequence_nrrd`). Numbers
are written with :func:`repr` (the shortest text that reads back to the same
float64), so a written file reads back bit-exact and re-writing an unchanged
PLUS file keeps its numbers (``-0.0215859`` stays ``-0.0215859``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from calib.io.errors import SequenceFormatError, require_file
from calib.io.tracked_sequence import (
    _FRAME_KEY,
    _IMAGE_STATUS,
    _NRRD_GLOBAL_KEYS,
    _NRRD_IMAGE_STATUS,
    _OK,
    _READER_KEY_PREFIXES,
    _STATUS,
    _TIMESTAMP,
    TrackedSequence,
    _usable_header_key,
)

__all__: list[str] = []  # package-internal: used by calib.io.sequence and calib.io.describe

_MHA_REQUIRED = ("NDims", "DimSize", "ElementType", "ElementDataFile")


def _fmt(value: float) -> str:
    """Shortest text that reads back to the same float64; integers without ``.0``."""
    s = repr(float(value))
    return s[:-2] if s.endswith(".0") else s


def _fmt_matrix(m: np.ndarray) -> str:
    return " ".join(_fmt(v) for v in m.reshape(-1))


# ---- reading ------------------------------------------------------------------------------


def _itk_reason(exc: Exception) -> str:
    """The informative last line of an ITK error, or ''."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    for ln in reversed(lines):
        if ln.startswith("[nrrd]") and not ln.endswith("trouble") and not ln.endswith(":"):
            return ln.split(":", 1)[-1].strip() if ":" in ln else ln
    return ""


def _mha_header_fields(path: Path) -> set[str] | None:
    """Field names of a MetaImage header (None if it does not look like one)."""
    names: set[str] = set()
    try:
        with open(path, "rb") as f:
            for i, raw in enumerate(f):
                line = raw.decode("latin-1").strip()
                if "=" not in line:
                    return names if names else None
                names.add(line.split("=", 1)[0].strip())
                if line.startswith("ElementDataFile") or i > 2_000_000:
                    break
    except OSError:
        return None
    return names


def _header_problem(path: Path, exc: Exception) -> str:
    text = str(exc)
    if "Unable to determine ImageIO" in text:
        return "not an image file SimpleITK can read (unrecognised content)"
    if path.suffix.lower() in (".mha", ".mhd"):
        names = _mha_header_fields(path)
        if names is None:
            return "not a MetaImage file (no 'Key = value' header)"
        missing = [k for k in _MHA_REQUIRED if k not in names]
        if missing:
            return f"MetaImage header has no {', '.join(missing)} field"
        return "MetaImage header could not be parsed"
    reason = _itk_reason(exc)
    return "header could not be parsed" + (f" ({reason})" if reason else "")


def _open_reader(path: Path) -> sitk.ImageFileReader:
    require_file(path, SequenceFormatError)
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    try:
        reader.ReadImageInformation()
    except RuntimeError as exc:
        raise SequenceFormatError(path, _header_problem(path, exc)) from None
    return reader


def _numbers(text: str, key: str, path: Path) -> list[float]:
    try:
        return [float(t) for t in text.split()]
    except ValueError:
        short = text if len(text) <= 60 else text[:57] + "..."
        raise SequenceFormatError(path, f"{key}: not a list of numbers ({short!r})") from None


@dataclass
class _Header:
    """What the header says, before any pixel is read."""

    n_frames: int
    size: tuple[int, int]  # (cols, rows)
    components: int
    pixel_type: str
    frames_in_components: bool  # NRRD "kinds: domain domain list" read as a vector image
    sequence: TrackedSequence  # frames is a (N, 0, 0) placeholder


def _read_header(path: Path, reader: sitk.ImageFileReader) -> _Header:
    size = reader.GetSize()
    dim = reader.GetDimension()
    ncomp = reader.GetNumberOfComponents()
    keys = reader.GetMetaDataKeys()
    values = {k: reader.GetMetaData(k) for k in keys}

    # one frame is a list of one (SimpleITK 2.6 reads it as a 1-component vector image)
    list_axis = values.get("NRRD_kinds[pixel]", "").strip() == "list"
    frames_in_components = dim == 2 and list_axis
    if dim == 3 and list_axis:
        raise SequenceFormatError(
            path, f"a sequence of {ncomp} 3D volumes (NRRD list axis); expected 2D frames"
        )
    if frames_in_components:
        n, comps = ncomp, 1
    elif dim == 3:
        n, comps = size[2], ncomp
    elif dim == 2:
        n, comps = 1, ncomp
    else:
        raise SequenceFormatError(
            path, f"expected 2D frames stacked along a third axis, got {dim}D"
        )

    nrrd = values.get("ITK_InputFilterName") == "NrrdImageIO"
    nrrd_names = {key: name for name, key in _NRRD_GLOBAL_KEYS.items()} if nrrd else {}
    per_frame: dict[int, dict[str, str]] = {}
    prefixes: dict[int, str] = {}
    header: dict[str, str] = {}
    for key, value in values.items():
        m = _FRAME_KEY.match(key)
        if m:
            idx = int(m[1])
            per_frame.setdefault(idx, {})[m[2]] = value.strip()
            prefixes[idx] = f"Seq_Frame{m[1]}_"
        elif key.startswith(_READER_KEY_PREFIXES):
            continue
        elif key.strip().lower() in nrrd_names:  # "ultrasound image orientation" in an NRRD
            header[nrrd_names[key.strip().lower()]] = value.strip()
        elif key == "Modality" and value.strip() == "MET_MOD_UNKNOWN":
            continue  # MetaImageIO's default, not in the file
        elif not _usable_header_key(key):
            continue  # e.g. an NRRD key with spaces: we could not write it back
        else:
            header[key] = value.strip()

    if per_frame:
        indices = sorted(per_frame)
        if indices[-1] >= n or len(indices) != n:
            raise SequenceFormatError(
                path,
                f"image has {n} frames but per-frame fields are given for {len(indices)} frames "
                f"(numbers {indices[0]} to {indices[-1]})",
            )
    if nrrd and not any(_IMAGE_STATUS in f for f in per_frame.values()):
        for fields in per_frame.values():  # PLUS's NRRD "Seq_FrameNNNN_Status" is ImageStatus
            if _NRRD_IMAGE_STATUS in fields:
                fields[_IMAGE_STATUS] = fields.pop(_NRRD_IMAGE_STATUS)

    names: list[str] = []
    for idx in sorted(per_frame):
        for name in per_frame[idx]:
            if name not in names:
                names.append(name)

    transform_names: list[str] = []
    for name in names:
        base = name[: -len(_STATUS)] if name.endswith("Transform" + _STATUS) else name
        if base.endswith("Transform") and base not in transform_names:
            transform_names.append(base)

    timestamps = np.full(n, np.nan)
    if _TIMESTAMP in names:
        for i in range(n):
            text = per_frame[i].get(_TIMESTAMP)
            if text is None:
                continue
            nums = _numbers(text, prefixes[i] + _TIMESTAMP, path)
            if len(nums) != 1:
                raise SequenceFormatError(
                    path, f"{prefixes[i]}{_TIMESTAMP}: expected one number, got {text!r}"
                )
            timestamps[i] = nums[0]

    transforms: dict[str, np.ndarray] = {}
    statuses: dict[str, np.ndarray] = {}
    for name in transform_names:
        mats = np.full((n, 4, 4), np.nan)
        st = []
        for i in range(n):
            fields = per_frame[i]
            status = fields.get(name + _STATUS, _OK) or _OK
            st.append(status)
            text = fields.get(name)
            if text is None:
                if status == _OK:
                    raise SequenceFormatError(
                        path, f"{prefixes[i]}{name}: missing (and its status is OK)"
                    )
                continue
            nums = _numbers(text, prefixes[i] + name, path)
            if len(nums) != 16:
                raise SequenceFormatError(
                    path, f"{prefixes[i]}{name}: expected 16 numbers, got {len(nums)}"
                )
            mats[i] = np.reshape(nums, (4, 4))
        transforms[name] = mats
        statuses[name] = np.array(st, dtype=str)

    other = [
        nm for nm in names if nm != _TIMESTAMP and not nm.endswith(("Transform", "TransformStatus"))
    ]
    frame_fields = {nm: [per_frame[i].get(nm, "") for i in range(n)] for nm in other}

    spacing = reader.GetSpacing()
    origin = tuple(reader.GetOrigin())[:3]
    try:
        seq = TrackedSequence(
            frames=np.zeros((n, 0, 0), dtype=np.uint8),
            spacing=spacing[:2],
            origin=origin,
            timestamps=timestamps,
            transforms=transforms,
            statuses=statuses,
            frame_fields=frame_fields,
            header=header,
            path=path,
        )
    except ValueError as exc:
        raise SequenceFormatError(path, str(exc)) from None
    pixel_type = sitk.GetPixelIDValueAsString(reader.GetPixelID())
    if frames_in_components:  # ITK's "vector" is the list of frames: each frame is scalar
        pixel_type = pixel_type.removeprefix("vector of ")
    return _Header(
        n_frames=n,
        size=(int(size[0]), int(size[1])),
        components=comps,
        pixel_type=pixel_type,
        frames_in_components=frames_in_components,
        sequence=seq,
    )


# ---- writing ------------------------------------------------------------------------------


def _check_frames(frames: np.ndarray) -> None:
    if frames.shape[0] == 0 or 0 in frames.shape[1:3]:
        raise ValueError(f"frames: nothing to write (shape {frames.shape})")
    if frames.dtype == np.bool_ or frames.dtype.kind not in "uif":
        raise ValueError(
            f"frames: pixel type {frames.dtype} cannot be written; use uint8 or similar"
        )


def _frame_fields(seq: TrackedSequence, fmt_time=_fmt) -> list[dict[str, str]]:
    """Per frame, the ``Seq_FrameNNNN_<name>`` fields to write: name → text.

    Every transform with its status (a frame whose matrix is all NaN gets only
    the status), the timestamp where finite (formatted by ``fmt_time``), the
    other per-frame fields where not empty.
    """
    n = len(seq)
    fields: list[dict[str, str]] = [{} for _ in range(n)]
    for name, mats in seq.transforms.items():
        status = seq.statuses[name]
        for i in range(n):
            m = mats[i]
            if np.isnan(m).all():
                if status[i] == _OK:
                    raise ValueError(f"transforms[{name!r}]: frame {i} has no matrix but status OK")
            else:
                if status[i] == _OK and not np.all(np.isfinite(m)):
                    raise ValueError(f"transforms[{name!r}]: frame {i} is not finite but status OK")
                fields[i][name] = _fmt_matrix(m)
            fields[i][name + _STATUS] = str(status[i])
    for i, t in enumerate(seq.timestamps):
        if np.isfinite(t):
            fields[i][_TIMESTAMP] = fmt_time(t)
    for name, values in seq.frame_fields.items():
        for i, v in enumerate(values):
            if v:
                fields[i][name] = v
    return fields


def _sequence_image(seq: TrackedSequence) -> sitk.Image:
    frames = seq.frames
    _check_frames(frames)
    image = sitk.GetImageFromArray(np.ascontiguousarray(frames), isVector=frames.ndim == 4)
    image.SetSpacing((*seq.spacing, 1.0))
    image.SetOrigin(seq.origin)
    for key, value in seq.header.items():
        if value:  # MetaImageIO cannot write an empty field
            image.SetMetaData(key, value)
    for i, fields in enumerate(_frame_fields(seq)):
        for name, text in fields.items():
            image.SetMetaData(f"Seq_Frame{i:04d}_{name}", text)
    return image
