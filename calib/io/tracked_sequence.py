"""The in-memory PLUS tracked sequence: frames with per-frame poses, statuses and timestamps.

:class:`TrackedSequence` holds what a PLUS sequence file holds and checks it
on construction (shapes, one-word statuses, field names a MetaImage or NRRD
header can store), so anything it holds can be written back
(:func:`calib.io.sequence.write_sequence`). The PLUS field-name conventions
live here too: per-frame fields are ``Seq_FrameNNNN_<Name>``, a transform is
``<A>To<B>Transform`` with its ``<A>To<B>TransformStatus``. In memory the
names are those of PLUS's MetaImage files (``UltrasoundImageOrientation``,
``UltrasoundImageType``, per-frame ``ImageStatus``); its NRRD files spell them
``ultrasound image orientation``, ``ultrasound image type`` and ``Status``,
and the NRRD reader and writer translate.

Convention: PLUS's ``AToBTransform`` maps points from frame A to frame B, so
it is usnav's ``b_from_a``; ``ProbeToTrackerTransform`` is
``tracker_from_probe``. :meth:`TrackedSequence.transform` accepts either the
PLUS name or the pair ``("Probe", "Tracker")``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["TrackedSequence"]

_FRAME_KEY = re.compile(r"^Seq_Frame(\d+)_(.+)$")
_TIMESTAMP = "Timestamp"
_STATUS = "Status"
_OK = "OK"
# Metadata that SimpleITK's readers add by themselves; not part of the PLUS header.
_READER_KEY_PREFIXES = ("ITK_", "NRRD_")
# PLUS's NRRD writer spells three fields differently from its MetaImage writer:
# global fields (MetaImage name -> NRRD key) and the per-frame image status.
_NRRD_GLOBAL_KEYS = {
    "UltrasoundImageOrientation": "ultrasound image orientation",
    "UltrasoundImageType": "ultrasound image type",
}
_IMAGE_STATUS = "ImageStatus"  # Seq_FrameNNNN_ImageStatus in .igs.mha
_NRRD_IMAGE_STATUS = "Status"  # Seq_FrameNNNN_Status in .igs.nrrd / .seq.nrrd


def _transform_key(name) -> str:
    """PLUS field name for ``"ProbeToTrackerTransform"``, ``"ProbeToTracker"`` or (from, to)."""
    if isinstance(name, tuple | list):
        if len(name) != 2 or not all(isinstance(n, str) and n for n in name):
            raise ValueError(f"transform: expected a (from, to) pair of frame names, got {name!r}")
        return f"{name[0]}To{name[1]}Transform"
    if not isinstance(name, str) or not name:
        raise ValueError(f"transform: expected a name or a (from, to) pair, got {name!r}")
    return name if name.endswith("Transform") else name + "Transform"


def _usable_header_key(key) -> bool:
    """A global field both MetaImage and NRRD headers can hold, and not a per-frame one."""
    return (
        isinstance(key, str)
        and bool(key)
        and not _FRAME_KEY.match(key)
        and not key.startswith(_READER_KEY_PREFIXES)
        and not any(c.isspace() or c in "=:" for c in key)
    )


def _check_text(value, what: str) -> str:
    text = str(value)
    if "\n" in text or "\r" in text:
        raise ValueError(f"{what}: value must be one line, got {text!r}")
    return text


@dataclass(eq=False)
class TrackedSequence:
    """Tracked ultrasound frames, as stored in a PLUS sequence file.

    Attributes:
        frames: (N, rows, cols) pixels, or (N, rows, cols, C) for vector pixels.
        spacing: (sx, sy) pixel spacing, as in the file (PLUS writes 1 1: the
            mm scale lives in the Image→Probe calibration).
        origin: (ox, oy, oz) image origin.
        timestamps: (N,) seconds; NaN where a frame has none.
        transforms: PLUS name (``"ProbeToTrackerTransform"``) → (N, 4, 4); the
            ``AToBTransform`` array is usnav's ``b_from_a``. NaN where a frame
            has no matrix (allowed only when its status is not OK).
        statuses: same keys → (N,) strings (``"OK"``, ``"INVALID"``...); a
            frame without a status field is ``"OK"``.
        frame_fields: other per-frame fields (``ImageStatus``, ``FrameNumber``,
            ...) → N strings, ``""`` where a frame lacks the field.
        header: global custom fields (``UltrasoundImageOrientation``, ``Kinds``).
        path: the file it was read from, if any.
    """

    frames: np.ndarray
    spacing: tuple[float, float] = (1.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    timestamps: np.ndarray | None = None
    transforms: dict[str, np.ndarray] = field(default_factory=dict)
    statuses: dict[str, np.ndarray] = field(default_factory=dict)
    frame_fields: dict[str, list[str]] = field(default_factory=dict)
    header: dict[str, str] = field(default_factory=dict)
    path: Path | None = None

    def __post_init__(self):
        frames = np.asarray(self.frames)
        if frames.ndim == 4 and frames.shape[-1] == 1:
            frames = frames[..., 0]
        if frames.ndim not in (3, 4):
            raise ValueError(
                f"frames: expected (N, rows, cols) or (N, rows, cols, C), got shape {frames.shape}"
            )
        self.frames = frames
        n = frames.shape[0]

        spacing = tuple(float(s) for s in np.asarray(self.spacing, dtype=np.float64).reshape(-1))
        if len(spacing) != 2 or not all(np.isfinite(spacing)) or min(spacing) <= 0:
            raise ValueError(f"spacing: expected two positive numbers (sx, sy), got {spacing}")
        self.spacing = spacing
        origin = tuple(float(o) for o in np.asarray(self.origin, dtype=np.float64).reshape(-1))
        if len(origin) == 2:
            origin = (*origin, 0.0)
        if len(origin) != 3 or not all(np.isfinite(origin)):
            raise ValueError(f"origin: expected three finite numbers, got {origin}")
        self.origin = origin

        if self.timestamps is None:
            ts = np.full(n, np.nan)
        else:
            ts = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
            if ts.shape != (n,):
                raise ValueError(f"timestamps: expected {n} values (one per frame), got {ts.size}")
        self.timestamps = ts

        transforms = {}
        for name, mats in self.transforms.items():
            if not isinstance(name, str) or not name.endswith("Transform"):
                raise ValueError(
                    f"transforms: name {name!r} must end with 'Transform' "
                    "(PLUS names look like 'ProbeToTrackerTransform')"
                )
            arr = np.asarray(mats, dtype=np.float64)
            if arr.shape != (n, 4, 4):
                raise ValueError(
                    f"transforms[{name!r}]: expected shape ({n}, 4, 4), got {arr.shape}"
                )
            transforms[name] = arr
        self.transforms = transforms

        statuses = {}
        for name, st in self.statuses.items():
            if name not in transforms:
                raise ValueError(f"statuses[{name!r}]: no transform of that name")
            arr = np.asarray(st, dtype=str).reshape(-1)
            if arr.shape != (n,):
                raise ValueError(f"statuses[{name!r}]: expected {n} values, got {arr.size}")
            for s in arr:
                if not s or s != s.strip() or " " in s:
                    raise ValueError(f"statuses[{name!r}]: status {s!r} must be one word")
            statuses[name] = arr
        for name in transforms:
            statuses.setdefault(name, np.full(n, _OK))
        self.statuses = {name: statuses[name] for name in transforms}

        fields = {}
        for name, values in self.frame_fields.items():
            if (
                not isinstance(name, str)
                or not name
                or name == _TIMESTAMP
                or name.endswith("Transform")
                or name.endswith("Transform" + _STATUS)
                or any(c.isspace() or c == "=" for c in name)
            ):
                raise ValueError(
                    f"frame_fields: {name!r} is not a usable field name (Timestamp, transforms and "
                    "their statuses have their own attributes; no spaces or '=')"
                )
            vals = [_check_text(v, f"frame_fields[{name!r}]").strip() for v in values]
            if len(vals) != n:
                raise ValueError(f"frame_fields[{name!r}]: expected {n} values, got {len(vals)}")
            fields[name] = vals
        self.frame_fields = fields

        header = {}
        for key, value in self.header.items():
            if not _usable_header_key(key):
                raise ValueError(f"header: {key!r} is not a usable global field name")
            header[key] = _check_text(value, f"header[{key!r}]").strip()
        self.header = header
        if self.path is not None:
            self.path = Path(self.path)

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    @property
    def n_frames(self) -> int:
        """Number of frames N."""
        return len(self)

    @property
    def image_size(self) -> tuple[int, int]:
        """Frame size as (cols, rows), the order PLUS and SimpleITK print."""
        return int(self.frames.shape[2]), int(self.frames.shape[1])

    @property
    def transform_names(self) -> list[str]:
        """PLUS names of the transforms, in file order."""
        return list(self.transforms)

    def transform(self, name_or_from_to) -> np.ndarray:
        """(N, 4, 4) matrices of one transform, by PLUS name or ``("Probe", "Tracker")`` pair.

        The result maps points from the first frame to the second:
        ``seq.transform(("Probe", "Tracker"))`` is ``tracker_from_probe``.
        """
        key = _transform_key(name_or_from_to)
        if key not in self.transforms:
            have = ", ".join(self.transforms) or "none"
            raise ValueError(f"transform {key!r}: not in this sequence (has: {have})")
        return self.transforms[key]

    def valid(self, name_or_from_to) -> np.ndarray:
        """(N,) bool mask of the frames whose status for that transform is ``OK``."""
        key = _transform_key(name_or_from_to)
        self.transform(key)
        return self.statuses[key] == _OK
