"""PLUS tracked-sequence files: ultrasound frames with per-frame poses and timestamps.

A PLUS sequence file (``.igs.mha``, ``.seq.mha``, ``.igs.nrrd``,
``.seq.nrrd``, or plain ``.mha``/``.mhd``/``.nrrd``) is a 3D MetaImage or NRRD
image whose last axis is the frame index (in NRRD a ``list`` axis: ``kinds:
domain domain list`` in a 2D space), plus custom header fields:

- per frame ``Seq_FrameNNNN_<Name>``: ``<A>To<B>Transform`` (16 numbers,
  row-major), ``<A>To<B>TransformStatus`` (``OK``, ``INVALID``...),
  ``Timestamp`` (seconds), and others (``ImageStatus``, ``FrameNumber``,
  ``UnfilteredTimestamp``...);
- global ones such as ``UltrasoundImageOrientation`` (``MF``, ``MFA``...),
  ``UltrasoundImageType`` (``BRIGHTNESS``...) and ``Kinds``. PLUS's NRRD files
  spell them ``ultrasound image orientation``/``type`` and the image status
  ``Status``; in memory they keep their MetaImage names.

We read them through SimpleITK: its MetaImage and NRRD readers are well kept
(compression, byte order, detached data, vector pixels, PLUS's list axis),
and the PLUS keys are custom MetaIO/NRRD fields that SimpleITK keeps: the
reader lists them in ``GetMetaDataKeys()``. So no hand-written header parser.
MetaImage files are written through SimpleITK too (it puts string metadata
back into the header); NRRD files are written by hand in PLUS's layout,
because SimpleITK's NRRD writer can only make a volume of them
(:mod:`calib.io.sequence_nrrd` says why and what it writes).

The pieces: :class:`~calib.io.tracked_sequence.TrackedSequence` (the data
and its checks, re-exported here), :mod:`calib.io.sequence_header` (header
fields ↔ sequence, through SimpleITK), :mod:`calib.io.sequence_nrrd` (the
NRRD writer), and this module, the public reader and writer of the files.

Convention: PLUS's ``AToBTransform`` maps points from frame A to frame B, so
it is usnav's ``b_from_a``; ``ProbeToTrackerTransform`` is
``tracker_from_probe``. :meth:`TrackedSequence.transform` accepts either the
PLUS name or the pair ``("Probe", "Tracker")``.

Numbers are written with :func:`repr` (the shortest text that reads back to
the same float64), so a written file reads back bit-exact and re-writing an
unchanged PLUS file keeps its numbers (``-0.0215859`` stays ``-0.0215859``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from calib.io.atomic import atomic_path, full_suffix
from calib.io.errors import SequenceFormatError
from calib.io.sequence_header import _itk_reason, _open_reader, _read_header, _sequence_image
from calib.io.sequence_nrrd import _nrrd_header, _write_nrrd_sequence
from calib.io.tracked_sequence import TrackedSequence

__all__ = [
    "SEQUENCE_SUFFIXES",
    "TrackedSequence",
    "read_sequence",
    "write_sequence",
    "is_sequence_file",
]

SEQUENCE_SUFFIXES = (".igs.mha", ".seq.mha", ".igs.nrrd", ".seq.nrrd", ".mha", ".mhd", ".nrrd")


# ---- reading ------------------------------------------------------------------------------


def is_sequence_file(path) -> bool:
    """True when ``path`` has a sequence-file extension (content not checked)."""
    name = Path(path).name.lower()
    return any(name.endswith(s) for s in SEQUENCE_SUFFIXES)


def read_sequence(path) -> TrackedSequence:
    """Read a PLUS sequence file (``.igs.mha``, ``.seq.nrrd``, ``.mha``, ``.mhd``, ``.nrrd``).

    Raises :class:`SequenceFormatError` (a ``ValueError``) with a one-line
    ``"{path}: problem"`` message for a missing file, an unparsable header,
    truncated pixel data, a frame-count mismatch, a transform without 16
    numbers, a non-numeric timestamp, or a missing transform whose status is OK.
    """
    path = Path(path)
    reader = _open_reader(path)
    info = _read_header(path, reader)
    try:
        image = reader.Execute()
    except RuntimeError as exc:
        reason = _itk_reason(exc)
        raise SequenceFormatError(
            path, "pixel data truncated or corrupt" + (f" ({reason})" if reason else "")
        ) from None
    frames = sitk.GetArrayFromImage(image)
    if info.frames_in_components:
        if frames.ndim == image.GetDimension():  # one frame, given as a scalar image
            frames = frames[..., None]
        frames = np.moveaxis(frames, -1, 0)
    elif image.GetDimension() == 2:
        frames = frames[None]
    seq = info.sequence
    seq.frames = np.ascontiguousarray(frames)
    return seq


# ---- writing ------------------------------------------------------------------------------


def _check_suffix(path: Path) -> None:
    if not is_sequence_file(path):
        raise SequenceFormatError(
            path, f"not a sequence file name (expected one of {', '.join(SEQUENCE_SUFFIXES)})"
        )


def _attach_detached_data(tmp: Path, target: Path) -> None:
    """After writing ``tmp.mhd``: rename its pixel file after the target, point the header at it."""
    lines = tmp.read_text(encoding="latin-1").splitlines()
    for j, line in enumerate(lines):
        key, _, value = line.partition("=")
        if key.strip() == "ElementDataFile":
            data_tmp = tmp.parent / value.strip()
            data_name = target.name[: -len(".mhd")] + data_tmp.suffix
            os.replace(data_tmp, target.parent / data_name)
            lines[j] = f"ElementDataFile = {data_name}"
            break
    tmp.write_text("\n".join(lines) + "\n", encoding="latin-1")


def write_sequence(path, seq: TrackedSequence, compress: bool = True) -> None:
    """Write ``seq`` as a PLUS sequence file; the format follows the extension.

    Every transform is written with its status for every frame (a frame whose
    matrix is all NaN gets only the status), timestamps where finite, the
    other per-frame fields where not empty, and the global header fields
    (``UltrasoundImageOrientation``...). The file appears only once complete.

    ``.nrrd`` files (``.seq.nrrd``, ``.igs.nrrd``) are written in PLUS's NRRD
    layout (:mod:`calib.io.sequence_nrrd`: a ``list`` frame axis in a 2D
    space); ``compress`` picks ``encoding: gz`` or ``raw``.
    """
    path = Path(path)
    _check_suffix(path)
    if not isinstance(seq, TrackedSequence):
        raise ValueError(f"seq: expected a TrackedSequence, got {type(seq).__name__}")
    if path.name.lower().endswith(".nrrd"):
        header = _nrrd_header(seq, bool(compress))
        with atomic_path(path) as tmp:
            try:
                _write_nrrd_sequence(tmp, header, seq.frames, bool(compress))
            except OSError as exc:
                raise SequenceFormatError(
                    path, f"could not write the image ({exc.strerror or exc})"
                ) from None
        return
    image = _sequence_image(seq)
    detached = full_suffix(path).lower().endswith(".mhd")
    with atomic_path(path) as tmp:
        try:
            sitk.WriteImage(image, str(tmp), bool(compress))
            if detached:
                _attach_detached_data(tmp, path)
        except RuntimeError as exc:
            reason = _itk_reason(exc)
            raise SequenceFormatError(
                path, "could not write the image" + (f" ({reason})" if reason else "")
            ) from None
        finally:
            if detached:  # a pixel file left under the temporary name: the write failed
                for ext in (".raw", ".zraw"):
                    leftover = tmp.with_name(tmp.name[: -len(".mhd")] + ext)
                    if leftover.exists():
                        leftover.unlink()
