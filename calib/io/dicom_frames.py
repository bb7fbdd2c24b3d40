"""Frame-grabber images as DICOM: seed 003's image archiving module, the file-format part.

The frame grabber on the scanner's video output gives JPG (or PNG) frames;
the scanner itself sends one DICOM image by hand. :func:`frame_dataset`
turns one frame into a DICOM *US Image Storage* instance (SOP class
1.2.840.10008.5.1.4.1.1.6.1) carrying the patient, study and equipment tags
of that template (:func:`read_template`), with its own SOP Instance UID, the
run's Series Instance UID, an Instance Number, the acquisition and content
date-time of the frame (:func:`frame_time`) and the pixel spacing in a
Sequence of Ultrasound Regions (0018,6011) covering the whole image
(PhysicalDeltaX/Y in cm, units 3), repeated as Pixel Spacing (mm) for
readers that ignore regions. :func:`write_dicom` writes it little-endian
explicit VR, atomically.

Colour: a frame is read with OpenCV (:func:`read_frame`); a grey frame (one
channel, or three identical channels, as a colour JPG of grey content
decodes) is stored MONOCHROME2, a frame with colour in it RGB, 8 bits a
sample (16-bit grey PNGs keep 16 bits). ``colour="grey"`` or ``"rgb"``
forces one form.
"""

from __future__ import annotations

import contextlib
import copy
import datetime as dt
import os
import re
import tempfile
from pathlib import Path

import cv2
import numpy as np

from calib.io.atomic import atomic_write
from calib.io.errors import FileFormatError, require_file

__all__ = ["US_IMAGE_STORAGE", "FRAME_SUFFIXES", "COLOURS", "read_template",
           "template_spacing", "read_frame", "frame_looks_complete", "frame_time",
           "frame_dataset", "write_dicom", "new_uid"]

US_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.6.1"
FRAME_SUFFIXES = (".jpg", ".jpeg", ".png")
COLOURS = ("auto", "grey", "rgb")

# the template's modules copied into every frame (PS3.3 C.7.1.1, C.7.1.3, C.7.2.1, C.7.2.2,
# C.7.5.1); the whole of group 0010 (patient) is copied as well
_COPIED = (
    "SpecificCharacterSet",
    # general study, patient study
    "StudyInstanceUID", "StudyDate", "StudyTime", "ReferringPhysicianName", "StudyID",
    "AccessionNumber", "IssuerOfAccessionNumberSequence", "StudyDescription",
    "PhysiciansOfRecord", "NameOfPhysiciansReadingStudy", "ProcedureCodeSequence",
    "ReferencedStudySequence", "AdmittingDiagnosesDescription",
    # general equipment
    "Manufacturer", "InstitutionName", "InstitutionAddress", "StationName",
    "InstitutionalDepartmentName", "ManufacturerModelName", "DeviceSerialNumber",
    "SoftwareVersions", "DateOfLastCalibration", "TimeOfLastCalibration",
)
_UNITS_CM = 3


def new_uid() -> str:
    """A fresh DICOM UID (pydicom's root and a random suffix)."""
    from pydicom.uid import generate_uid

    return str(generate_uid())


def read_template(path, flag: str = "--template"):
    """The scanner's DICOM image whose tags the frames carry, without its pixels.

    Raises :class:`FileFormatError` (``"--template T: not a DICOM file ..."``)
    for a missing file, a file that is not DICOM, or one without a Study
    Instance UID (the frames could not join the scanner's study).
    """
    from pydicom import dcmread
    from pydicom.errors import InvalidDicomError

    p = require_file(path)
    try:
        ds = dcmread(p, stop_before_pixels=True)
    except InvalidDicomError:
        raise FileFormatError(p, "not a DICOM file (no DICM preamble)", flag) from None
    except (OSError, ValueError, EOFError, KeyError, TypeError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise FileFormatError(p, f"not a readable DICOM file ({first[:160]})", flag) from None
    if not str(ds.get("StudyInstanceUID", "") or ""):
        raise FileFormatError(p, "DICOM file without a Study Instance UID (0020,000D): the "
                              "frames would join no study", flag)
    return ds


def template_spacing(template) -> tuple[float, float] | None:
    """(x, y) pixel spacing in mm from the template's ultrasound regions, or Pixel Spacing.

    The first region of (0018,6011) whose physical units are cm in both
    directions counts; else (0028,0030) Pixel Spacing (row, column order in
    DICOM); None when neither is there.
    """
    for region in template.get("SequenceOfUltrasoundRegions", None) or []:
        ux, uy = region.get("PhysicalUnitsXDirection"), region.get("PhysicalUnitsYDirection")
        dx, dy = region.get("PhysicalDeltaX"), region.get("PhysicalDeltaY")
        if ux == _UNITS_CM and uy == _UNITS_CM and dx and dy and dx > 0 and dy > 0:
            return float(dx) * 10.0, float(dy) * 10.0
    spacing = template.get("PixelSpacing", None)
    if spacing is not None and len(spacing) == 2 and all(float(s) > 0 for s in spacing):
        return float(spacing[1]), float(spacing[0])
    return None


def frame_looks_complete(data: bytes, suffix: str) -> bool:
    """Whether a JPG ends with its EOI marker, a PNG with its IEND chunk (a writer has finished)."""
    if suffix.lower() == ".png":
        return b"IEND" in data[-16:]
    return data.rstrip(b"\x00\r\n ").endswith(b"\xff\xd9")


@contextlib.contextmanager
def _stderr_into(sink: list[str]):
    """Collect what is written on file descriptor 2 meanwhile (libjpeg's complaints)."""
    try:
        saved = os.dup(2)
    except OSError:  # no stderr at all
        yield
        return
    with tempfile.TemporaryFile() as tmp:
        try:
            os.dup2(tmp.fileno(), 2)
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            sink.extend(tmp.read().decode("utf-8", "replace").splitlines())


_DECODER_WORDS = re.compile(r"jpeg|jpg|png|marker|huffman|libpng|imgcodecs", re.IGNORECASE)


def _decode(data: bytes) -> tuple[np.ndarray | None, str | None]:
    """OpenCV's decoding of ``data`` and the decoder's first complaint, if it failed.

    What other threads wrote on stderr meanwhile (and the decoder's warnings
    when it succeeded) is written out again, so nothing is lost.
    """
    lines: list[str] = []
    with _stderr_into(lines):
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    why = None
    if image is None:
        ours = [ln.strip() for ln in lines if ln.strip() and _DECODER_WORDS.search(ln)]
        why = ours[0][:160] if ours else None
        lines = [ln for ln in lines if not (ln.strip() and _DECODER_WORDS.search(ln))]
    if any(ln.strip() for ln in lines):
        with contextlib.suppress(OSError):
            os.write(2, ("\n".join(lines) + "\n").encode("utf-8", "replace"))
    return image, why


def read_frame(path, colour: str = "auto", data: bytes | None = None) -> np.ndarray:
    """One frame-grabber image: (rows, cols) grey or (rows, cols, 3) RGB, uint8 (or uint16 grey).

    ``data`` is the file's bytes when already read. A file that is not a
    complete, decodable JPG/PNG is a one-line :class:`FileFormatError` naming
    it (with libjpeg's complaint when it made one).
    """
    if colour not in COLOURS:
        raise ValueError(f"colour: expected one of {', '.join(COLOURS)}, got {colour!r}")
    p = Path(path)
    if data is None:
        try:
            data = require_file(p).read_bytes()
        except OSError as exc:
            raise FileFormatError(p, f"cannot be read ({exc.strerror})") from None
    kind = "PNG" if p.suffix.lower() == ".png" else "JPG"
    if not data:
        raise FileFormatError(p, f"empty file, not a {kind} image")
    if not frame_looks_complete(data, p.suffix):
        raise FileFormatError(p, f"corrupt or truncated {kind} image (no end marker)")
    image, why = _decode(data)
    if image is None:
        why = f" ({why})" if why else ""
        raise FileFormatError(p, f"corrupt {kind} image, OpenCV cannot decode it{why}")
    if image.dtype not in (np.uint8, np.uint16):
        raise FileFormatError(p, f"{image.dtype} samples; expected 8- or 16-bit")
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[:, :, :3]  # alpha dropped
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3:
        if image.dtype != np.uint8:
            image = (image >> 8).astype(np.uint8)
        grey = bool(np.array_equal(image[:, :, 0], image[:, :, 1])
                    and np.array_equal(image[:, :, 0], image[:, :, 2]))
        if colour == "grey" or (colour == "auto" and grey):
            image = image[:, :, 0].copy() if grey else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        else:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    elif colour == "rgb":
        if image.dtype != np.uint8:
            image = (image >> 8).astype(np.uint8)
        image = np.repeat(image[:, :, None], 3, axis=2)
    return np.ascontiguousarray(image)


_NAME_TIME = re.compile(r"(?<!\d)(\d{4})-?(\d{2})-?(\d{2})[T_ -]?(\d{2})[-:]?(\d{2})[-:]?(\d{2})"
                        r"(?:[.,](\d{1,6}))?(?!\d)")


def frame_time(path, stat: os.stat_result | None = None) -> dt.datetime:
    """When the frame was grabbed, local time with its UTC offset.

    A date-time in the name (``20250312T101530.250``, ``2025-03-12_10-15-30``,
    ``20250312101530``) wins; else the file's modification time.
    """
    p = Path(path)
    for m in _NAME_TIME.finditer(p.name):
        y, mo, d, h, mi, s, frac = m.groups()
        try:
            when = dt.datetime(int(y), int(mo), int(d), int(h), int(mi), int(s),
                               int((frac or "0").ljust(6, "0")))
        except ValueError:
            continue
        if 1900 <= when.year <= 2999:
            return when.astimezone()
    mtime = (stat or p.stat()).st_mtime
    return dt.datetime.fromtimestamp(mtime).astimezone()


def _da(when: dt.datetime) -> str:
    return when.strftime("%Y%m%d")


def _tm(when: dt.datetime) -> str:
    return when.strftime("%H%M%S.%f")


def _offset(when: dt.datetime) -> str:
    minutes = int((when.utcoffset() or dt.timedelta()).total_seconds() // 60)
    sign = "-" if minutes < 0 else "+"
    return f"{sign}{abs(minutes) // 60:02d}{abs(minutes) % 60:02d}"


def _region(cols: int, rows: int, spacing_mm) -> object:
    from pydicom.dataset import Dataset

    r = Dataset()
    r.RegionSpatialFormat = 1  # 2D
    r.RegionDataType = 1  # tissue
    r.RegionFlags = 0
    r.RegionLocationMinX0 = 0
    r.RegionLocationMinY0 = 0
    r.RegionLocationMaxX1 = cols - 1
    r.RegionLocationMaxY1 = rows - 1
    r.PhysicalUnitsXDirection = _UNITS_CM
    r.PhysicalUnitsYDirection = _UNITS_CM
    r.PhysicalDeltaX = float(spacing_mm[0]) / 10.0
    r.PhysicalDeltaY = float(spacing_mm[1]) / 10.0
    return r


def frame_dataset(pixels: np.ndarray, template, *, series_uid: str, instance: int,
                  spacing_mm, acquired: dt.datetime, series_number: int | None = None,
                  series_time: dt.datetime | None = None, source: str | None = None,
                  lossy: bool = False):
    """The DICOM US Image Storage dataset of one frame (see the module's docstring).

    ``pixels`` as :func:`read_frame` gives them, ``template`` a pydicom
    dataset (:func:`read_template`), ``spacing_mm`` (x, y) in mm, ``source``
    the frame's file name (kept in Derivation Description), ``lossy`` whether
    the pixels went through JPEG compression.
    """
    from pydicom.dataset import Dataset, FileDataset, FileMetaDataset
    from pydicom.uid import PYDICOM_IMPLEMENTATION_UID, ExplicitVRLittleEndian

    pixels = np.ascontiguousarray(pixels)
    if pixels.dtype not in (np.uint8, np.uint16) or pixels.ndim not in (2, 3) or (
            pixels.ndim == 3 and (pixels.shape[2] != 3 or pixels.dtype != np.uint8)):
        raise ValueError(f"pixels: expected (rows, cols) uint8/uint16 or (rows, cols, 3) uint8, "
                         f"got {pixels.shape} {pixels.dtype}")
    sx, sy = (float(v) for v in spacing_mm)
    if not (sx > 0 and sy > 0 and np.isfinite(sx) and np.isfinite(sy)):
        raise ValueError(f"spacing_mm: expected two positive numbers, got {spacing_mm!r}")
    if instance < 1:
        raise ValueError(f"instance: expected a number from 1, got {instance}")
    sop_uid = new_uid()
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = US_IMAGE_STORAGE
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    meta.ImplementationVersionName = "USNAV_ARCHIVE"
    ds = FileDataset(None, Dataset(), file_meta=meta, preamble=b"\0" * 128)
    for element in template:
        if element.tag.group == 0x0010:
            ds.add(copy.deepcopy(element))
    for keyword in _COPIED:
        if keyword in template:
            ds.add(copy.deepcopy(template[keyword]))
    now = dt.datetime.now().astimezone()
    started = series_time or acquired
    ds.SOPClassUID = US_IMAGE_STORAGE
    ds.SOPInstanceUID = sop_uid
    ds.InstanceCreationDate, ds.InstanceCreationTime = _da(now), _tm(now)
    ds.TimezoneOffsetFromUTC = _offset(acquired)
    ds.Modality = "US"
    ds.SeriesInstanceUID = series_uid
    ds.SeriesNumber = series_number if series_number is not None else \
        int(template.get("SeriesNumber", 0) or 0) + 1
    ds.SeriesDate, ds.SeriesTime = _da(started), _tm(started)
    ds.SeriesDescription = "frame grabber (usnav archive)"
    ds.InstanceNumber = int(instance)
    ds.ImageType = ["DERIVED", "SECONDARY"]
    ds.AcquisitionDate, ds.AcquisitionTime = _da(acquired), _tm(acquired)
    ds.AcquisitionDateTime = acquired.strftime("%Y%m%d%H%M%S.%f") + _offset(acquired)
    ds.ContentDate, ds.ContentTime = _da(acquired), _tm(acquired)
    ds.DerivationDescription = ("frame grabber capture of the scanner's video output"
                                + (f" ({source})" if source else ""))[:1024]
    if lossy:
        ds.LossyImageCompression = "01"
        ds.LossyImageCompressionMethod = "ISO_10918_1"
    rows, cols = pixels.shape[:2]
    ds.Rows, ds.Columns = rows, cols
    if pixels.ndim == 3:
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 3, "RGB"
        ds.PlanarConfiguration = 0
    else:
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    bits = 8 * pixels.dtype.itemsize
    ds.BitsAllocated, ds.BitsStored, ds.HighBit = bits, bits, bits - 1
    ds.PixelRepresentation = 0
    ds.SequenceOfUltrasoundRegions = [_region(cols, rows, (sx, sy))]
    ds.PixelSpacing = [sy, sx]
    data = pixels.astype(pixels.dtype.newbyteorder("<"), copy=False).tobytes()
    ds.PixelData = data + b"\0" if len(data) % 2 else data
    ds["PixelData"].VR = "OB" if bits == 8 else "OW"
    return ds


def _dcmwrite(fh, ds) -> None:
    from pydicom.filewriter import dcmwrite

    # pydicom 3: the encoding follows the file meta's transfer syntax
    dcmwrite(fh, ds, enforce_file_format=True)


def write_dicom(path, ds) -> Path:
    """Write ``ds`` as a DICOM file (preamble, file meta, little-endian explicit VR), atomically."""
    with atomic_write(path, "wb") as fh:
        _dcmwrite(fh, ds)
    return Path(path)
