"""PLUS's NRRD sequence layout (``.seq.nrrd``, ``.igs.nrrd``), written by hand.

PLUS (``vtkIGSIONrrdSequenceIO``, formerly ``vtkPlusNrrdSequenceIO``) stores
tracked 2D frames as an NRRD image whose last axis is the ``list`` of frames,
in a 2D space, and so does our writer::

    NRRD0004
    # Complete NRRD file format specification at:
    # http://teem.sourceforge.net/nrrd/format.html
    dimension: 3
    encoding: gz
    endian: little
    kinds: domain domain                list
    sizes: 820 616                        97
    space dimension: 2
    space directions: (1,0) (0,1) none
    space origin: (0,0)
    type: uint8
    ultrasound image orientation:=MFA
    ultrasound image type:=BRIGHTNESS
    Seq_Frame0000_ProbeToTrackerTransform:=0.956683 -0.263308 ... 0 0 0 1
    Seq_Frame0000_ProbeToTrackerTransformStatus:=OK
    Seq_Frame0000_Timestamp:=345.627957
    Seq_Frame0000_Status:=OK
    ...
    (an empty line, then the pixels frame after frame, gzip-compressed)

Vector pixels (RGB) add a leading ``vector`` axis: ``dimension: 4``, ``kinds:
vector domain domain list``, ``space directions: none (sx,0) (0,sy) none``.

Why by hand: SimpleITK's NRRD writer cannot produce this layout. Our (N,
rows, cols) frames come out of it as a volume (``kinds: domain domain
domain``, ``space: left-posterior-superior``, a 1 mm third axis), and a
vector image puts its components on the fastest axis (``vector domain
domain``: the frames interleaved pixel by pixel); it has no way to make an
axis a ``list`` with direction ``none``, nor to spell PLUS's fields. Reading
stays with SimpleITK (:mod:`calib.io.sequence_header`): ITK reads this layout,
the list axis as pixel components.

PLUS's formatting is kept byte for byte: the three opening lines, the fields
in its order, ``kinds`` and ``sizes`` padded to 40 characters (PLUS rewrites
them in place while recording), key/value fields written ``key:=value``, per
frame the fields in name order (PLUS keeps them in a ``std::map``) and then
``Status``, timestamps with six decimals when that is exact
(``345.706100``), gzip at zlib's default level (``encoding: raw`` with
``compress=False``). Matrices, spacing and origin are written as the
shortest text that reads back to the same float64: the text PLUS wrote (6
significant digits) except a Windows build's 3-digit exponent
(``-8.43482e-005`` becomes ``-8.43482e-05``), so a file reads back bit-exact.

Where we differ from PLUS, to stay valid and lossless:

- a single frame keeps its ``list`` axis of size 1 (PLUS drops it from
  ``kinds`` and ``sizes`` but not from ``dimension`` or ``space directions``,
  which no NRRD reader accepts);
- ``ultrasound image orientation``/``type`` and the per-frame ``Status`` are
  written only when the sequence has them (PLUS always writes them; it reads
  their absence as ``MF``, ``BRIGHTNESS``, ``OK``); other global fields follow
  as ``Key:=value``;
- the origin is 2D (PLUS's ``space dimension: 2``): a sequence whose origin
  has a non-zero z is refused (``.igs.mha`` keeps it), as is a per-frame field
  named ``Status`` (the name the image status takes here).
"""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from calib.io.sequence_header import _check_frames, _fmt, _frame_fields
from calib.io.tracked_sequence import (
    _IMAGE_STATUS,
    _NRRD_GLOBAL_KEYS,
    _NRRD_IMAGE_STATUS,
    TrackedSequence,
)

__all__: list[str] = []  # package-internal: used by calib.io.sequence

_OPENING = (
    "NRRD0004\n"
    "# Complete NRRD file format specification at:\n"
    "# http://teem.sourceforge.net/nrrd/format.html\n"
)
_PADDED_LINE_LENGTH = 40  # PLUS's SEQUENCE_FIELD_PADDED_LINE_LENGTH
_GZIP_LEVEL = 6  # zlib's default, what PLUS's gzopen(..., "ab") uses
_NRRD_TYPES = {
    "i1": "int8", "u1": "uint8", "i2": "int16", "u2": "uint16", "i4": "int32",
    "u4": "uint32", "i8": "int64", "u8": "uint64", "f4": "float", "f8": "double",
}  # fmt: skip


def _fmt_timestamp(t: float) -> str:
    """PLUS's six decimals (``345.706100``) where they are exact, else the shortest exact text."""
    text = f"{t:.6f}"
    return text if abs(t) < 1e12 and float(text) == t else _fmt(t)


def _padded(name: str, head: str, last: str) -> str:
    """A ``kinds``/``sizes`` line as PLUS pads it: ``name: head`` + spaces + ``last``, 40 wide."""
    pad = _PADDED_LINE_LENGTH - (len(name) + 2 + len(head) + len(last))
    return f"{name}: {head}{' ' * max(pad, 0)}{last}"


def _nrrd_type(frames: np.ndarray) -> str:
    name = _NRRD_TYPES.get(f"{frames.dtype.kind}{frames.dtype.itemsize}")
    if name is None:
        raise ValueError(
            f"frames: pixel type {frames.dtype} cannot be written to NRRD; use uint8 or similar"
        )
    return name


def _nrrd_header(seq: TrackedSequence, compress: bool) -> str:
    """The header text, up to and including the empty line before the pixels.

    Raises ``ValueError`` for a sequence this layout cannot hold (see the
    module docstring) or that cannot be written at all (no frames, a frame
    without a matrix whose status is OK...).
    """
    frames = seq.frames
    _check_frames(frames)
    pixel_type = _nrrd_type(frames)
    sx, sy = seq.spacing
    ox, oy, oz = seq.origin
    if oz != 0:
        raise ValueError(
            f"origin: z = {oz!r}, but an NRRD sequence of 2D frames has a 2D origin (PLUS's "
            "layout); write .igs.mha to keep it"
        )
    if _NRRD_IMAGE_STATUS in seq.frame_fields:
        raise ValueError(
            f"frame_fields[{_NRRD_IMAGE_STATUS!r}]: an NRRD sequence keeps {_IMAGE_STATUS} "
            "under that name (Seq_FrameNNNN_Status); rename the field"
        )
    n, rows, cols = frames.shape[:3]
    vector = frames.ndim == 4
    kinds = ("vector " if vector else "") + "domain domain "
    sizes = (f"{frames.shape[3]} " if vector else "") + f"{cols} {rows} "
    directions = f"({_fmt(sx)},0) (0,{_fmt(sy)}) none"
    lines = [
        f"dimension: {4 if vector else 3}",
        f"encoding: {'gz' if compress else 'raw'}",
        "endian: little",
        _padded("kinds", kinds, "list"),
        _padded("sizes", sizes, str(n)),
        "space dimension: 2",
        f"space directions: {'none ' if vector else ''}{directions}",
        f"space origin: ({_fmt(ox)},{_fmt(oy)})",
        f"type: {pixel_type}",
    ]
    for name, key in _NRRD_GLOBAL_KEYS.items():
        if seq.header.get(name):
            lines.append(f"{key}:={seq.header[name]}")
    lines += [f"{k}:={v}" for k, v in seq.header.items() if v and k not in _NRRD_GLOBAL_KEYS]
    for i, fields in enumerate(_frame_fields(seq, fmt_time=_fmt_timestamp)):
        image_status = fields.pop(_IMAGE_STATUS, None)
        prefix = f"Seq_Frame{i:04d}_"
        lines += [f"{prefix}{name}:={fields[name]}" for name in sorted(fields)]
        if image_status is not None:
            lines.append(f"{prefix}{_NRRD_IMAGE_STATUS}:={image_status}")
    return _OPENING + "".join(line + "\n" for line in lines) + "\n"


def _write_nrrd_sequence(path: Path, header: str, frames: np.ndarray, compress: bool) -> None:
    """Write ``header`` (from :func:`_nrrd_header`) and ``frames`` to ``path``.

    The caller makes it atomic; ``OSError`` from the disk passes through.
    """
    little = np.ascontiguousarray(frames, dtype=frames.dtype.newbyteorder("<"))
    with open(path, "wb") as f:
        f.write(header.encode("utf-8"))
        if compress:
            z = zlib.compressobj(_GZIP_LEVEL, zlib.DEFLATED, 16 + zlib.MAX_WBITS)
            for frame in little:
                f.write(z.compress(frame.tobytes()))
            f.write(z.flush())
        else:
            for frame in little:
                f.write(frame.tobytes())
