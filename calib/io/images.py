"""Read images and volumes through SimpleITK: NIfTI, NRRD, MHA, … or a DICOM series folder.

One reader for every command, so a missing or unreadable file always gives
the same one-line error naming the file and what it was meant to be.
"""

from __future__ import annotations

from pathlib import Path

import SimpleITK as sitk

from calib.io.errors import FileFormatError, file_kind

__all__ = ["read_image"]


def read_image(path, what: str = "image", dimension: int | None = None) -> sitk.Image:
    """An image file, or a folder holding one DICOM series; ``dimension`` is checked if given."""
    p = Path(path)
    kind = file_kind(p)
    if kind is None:
        raise FileFormatError(p, f"no such {what} file or folder")
    if kind not in ("a regular file", "a folder"):  # SimpleITK would block on a FIFO
        raise FileFormatError(p, f"is {kind}, not an image file or a DICOM folder ({what})")
    try:
        if p.is_dir():
            reader = sitk.ImageSeriesReader()
            names = reader.GetGDCMSeriesFileNames(str(p))
            if not names:
                raise FileFormatError(p, f"no DICOM series in this folder ({what})")
            reader.SetFileNames(names)
            image = reader.Execute()
        else:
            image = sitk.ReadImage(str(p))
    except RuntimeError as exc:
        first = (str(exc).strip().splitlines() or ["unreadable"])[0]
        raise FileFormatError(p, f"cannot read the {what} ({first[:160]})") from None
    if dimension is not None and image.GetDimension() != dimension:
        raise FileFormatError(p, f"the {what} must be {dimension}D, got "
                              f"{image.GetDimension()}D")
    return image
