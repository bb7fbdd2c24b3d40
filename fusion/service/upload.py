"""A strict reader of the 2D frames uploaded to the HTTP service (MHA and NRRD bytes).

An upload comes from the network, so nothing in it may make the server open a
file, allocate without bound or read a frame wrongly oriented. This reader
decodes the two formats itself (numpy, :mod:`zlib`, :mod:`bz2`), with no
general image library in between whose header parser could disagree with the
checks:

- the whole header is read, up to :data:`MAX_HEADER_BYTES` (a longer one is
  refused), and every key is parsed exactly: MetaImage keys are
  case-sensitive, the last one must be exactly ``ElementDataFile = LOCAL``
  and data follow it; NRRD field names are compared in any case and spacing,
  so ``data file``, ``datafile`` or ``Data File`` are all a detached data file,
  which is refused, as are unknown fields, duplicated keys, line or byte skips
  and encodings other than raw, gzip and bzip2;
- the pixel bytes the header declares (dimensions × element size ×
  components) are checked against the expected frame size and
  ``max_bytes`` *before* anything is inflated, and inflation is bounded to
  that many bytes, so a header that lies about a compressed stream cannot
  make it expand further; raw or inflated data of any other length is
  refused;
- an RGB or vector image is refused, and the direction and spacing go
  through :func:`fusion.slice_io.image_order` (axis flips honoured, anything
  else refused), as for ``usnav register slice``.

Errors are :class:`UploadError` (a ``ValueError``) with a one-line message
starting ``image:`` and the HTTP status the service answers with.
"""

from __future__ import annotations

import bz2
import re
import zlib
from typing import NoReturn

import numpy as np

from fusion.slice_io import image_order

__all__ = ["MAX_HEADER_BYTES", "MAX_PIXEL_BYTES", "UploadError", "decode_upload"]

MAX_HEADER_BYTES = 64 * 1024
MAX_PIXEL_BYTES = 64 * 1024 * 1024  # a decoded frame, when no frame size is imposed

WHAT = "image"


class UploadError(ValueError):
    """A refused upload: ``str(error)`` is the one-line message, ``code`` the HTTP status."""

    def __init__(self, message: str, code: int = 400):
        super().__init__(message)
        self.code = code


def _fail(problem: str, code: int = 400) -> NoReturn:
    raise UploadError(f"{WHAT}: {problem}", code)


# ---- shared ----------------------------------------------------------------------------------


def _ints(text: str, what: str, n: int | None = None) -> list[int]:
    try:
        values = [int(v) for v in text.split()]
    except ValueError:
        _fail(f"{what} {text[:60]!r} is not a list of integers")
    if (n is not None and len(values) != n) or not values:
        _fail(f"{what} {text[:60]!r}: expected {n} integers")
    return values


def _floats(text: str, what: str, n: int) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.replace(",", " ").split()])
    except ValueError:
        _fail(f"{what} {text[:60]!r} is not a list of numbers")
    if values.size != n or not np.all(np.isfinite(values)):
        _fail(f"{what} {text[:60]!r}: expected {n} finite numbers")
    return values


def _inflate(data: bytes, codec: str, expected: int, fmt: str) -> bytes:
    """Exactly ``expected`` bytes from a zlib/gzip or bzip2 stream, never inflating more."""
    if codec == "bzip2":
        d = bz2.BZ2Decompressor()
    else:
        d = zlib.decompressobj(32 + zlib.MAX_WBITS)  # zlib or gzip header, detected
    try:  # short of max_length, the decompressor has used all its input or met the end
        out = d.decompress(data, expected + 1)
    except (zlib.error, OSError, EOFError, ValueError) as exc:
        _fail(f"cannot read the {fmt} file (compressed pixel data is corrupt: {exc})")
    if len(out) > expected:
        _fail(f"cannot read the {fmt} file (compressed pixel data expands to more than the "
              f"{expected} bytes its header declares)")
    if len(out) < expected or not d.eof:
        _fail(f"cannot read the {fmt} file (compressed pixel data ends after {len(out)} of "
              f"the {expected} bytes its header declares)")
    if d.unused_data:
        _fail(f"cannot read the {fmt} file ({len(d.unused_data)} bytes after the compressed "
              "pixel data)")
    return out


def _check_size(dims: list[int], itemsize: int, size, max_bytes: int) -> int:
    """The declared pixel bytes of a (cols, rows) frame, refused before any decoding."""
    cols, rows = dims[0], dims[1]
    if size is not None and (cols, rows) != (int(size[0]), int(size[1])):
        _fail(f"frame of {cols}×{rows} pixels, the session expects {size[0]}×{size[1]}", 422)
    nbytes = cols * rows * itemsize
    if nbytes > max_bytes:
        _fail(f"the header declares {cols}×{rows} pixels of {itemsize} bytes ({nbytes} bytes), "
              f"more than the limit of {max_bytes}", 413)
    return nbytes


def _frame(raw: bytes, dtype: np.dtype, dims: list[int], spacing, direction) -> tuple:
    pixels = np.frombuffer(raw, dtype=dtype).reshape(dims[1], dims[0]).astype(np.float32)
    if not np.all(np.isfinite(pixels)):
        _fail("pixels contain NaN or infinite values")
    try:
        return image_order(pixels, spacing, direction, WHAT)
    except ValueError as exc:
        raise UploadError(str(exc)) from None


def _header_lines(data: bytes, fmt: str, stop, pos: int = 0) -> int:
    """Feed the header lines from ``pos`` to ``stop`` until it accepts one; the data's offset."""
    while True:
        end = data.find(b"\n", pos, MAX_HEADER_BYTES)
        if end < 0:
            if len(data) >= MAX_HEADER_BYTES:
                _fail(f"the {fmt} header is longer than the limit of {MAX_HEADER_BYTES} bytes")
            _fail(f"cannot read the {fmt} file (the header ends before its last line: "
                  + ("no 'ElementDataFile = LOCAL' line)" if fmt == "MHA" else "no blank line)"))
        line, pos = data[pos:end], end + 1
        if stop(line.decode("latin-1").rstrip("\r")):
            return pos


# ---- MetaImage -------------------------------------------------------------------------------

_MET_TYPES = {"MET_CHAR": "i1", "MET_UCHAR": "u1", "MET_SHORT": "i2", "MET_USHORT": "u2",
              "MET_INT": "i4", "MET_UINT": "u4", "MET_LONG": "i4", "MET_ULONG": "u4",
              "MET_LONG_LONG": "i8", "MET_ULONG_LONG": "u8", "MET_FLOAT": "f4",
              "MET_DOUBLE": "f8"}
_MET_KEYS = ("Comment", "ObjectType", "ObjectSubType", "TransformType", "NDims", "Name", "ID",
             "ParentID", "Color", "Position", "Origin", "Offset", "Orientation", "Rotation",
             "TransformMatrix", "CenterOfRotation", "AnatomicalOrientation", "ElementSpacing",
             "ElementSize", "DimSize", "HeaderSize", "Modality", "SequenceID", "ElementMin",
             "ElementMax", "ElementNumberOfChannels", "ElementType", "BinaryData",
             "BinaryDataByteOrderMSB", "ElementByteOrderMSB", "CompressedData",
             "CompressedDataSize", "ElementDataFile")
_MET_LOWER = {k.lower(): k for k in _MET_KEYS}
_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _bool(fields: dict, key: str, default: bool) -> bool:
    value = fields.get(key)
    if value is None:
        return default
    if value.lower() not in ("true", "false"):
        _fail(f"MHA {key} = {value[:40]!r}, expected True or False")
    return value.lower() == "true"


def _decode_mha(data: bytes, size, max_bytes: int) -> tuple:
    fields: dict[str, str] = {}

    def stop(text: str) -> bool:
        key, eq, value = text.partition("=")
        key, value = key.strip(), value.strip()
        if not eq or not _KEY.match(key):
            _fail(f"MHA header line {text[:60]!r} is not 'Key = Value'")
        known = _MET_LOWER.get(key.lower())
        if known is not None and known != key:
            _fail(f"MHA header key {key!r} is not spelled {known!r}")
        if key in fields:
            _fail(f"MHA header key {key!r} appears twice")
        fields[key] = value
        return key == "ElementDataFile"

    start = _header_lines(data, "MHA", stop)
    if fields["ElementDataFile"] != "LOCAL":
        _fail(f"MHA header names a separate data file ({fields['ElementDataFile'][:40]!r}); "
              "upload an .mha with LOCAL data")
    if fields.get("ObjectType", "Image") != "Image":
        _fail(f"MHA ObjectType {fields['ObjectType'][:40]!r}, expected Image")
    if fields.get("HeaderSize", "0").strip() != "0":
        _fail("MHA HeaderSize is not supported in an upload (the data follow the header)")
    if not _bool(fields, "BinaryData", True):
        _fail("MHA with text (BinaryData = False) pixels is not accepted; upload binary data")
    comps = _ints(fields.get("ElementNumberOfChannels", "1"), "MHA ElementNumberOfChannels", 1)[0]
    if comps != 1:
        _fail(f"{comps} components per pixel (an RGB or vector image); convert the frame to "
              "greyscale")
    if "NDims" not in fields or "DimSize" not in fields or "ElementType" not in fields:
        _fail("MHA header lacks NDims, DimSize or ElementType")
    ndims = _ints(fields["NDims"], "MHA NDims", 1)[0]
    if ndims not in (2, 3):
        _fail(f"MHA NDims = {ndims}, expected one 2D frame")
    dims = _ints(fields["DimSize"], "MHA DimSize", ndims)
    if min(dims) < 1 or (ndims == 3 and dims[2] != 1):
        _fail(f"size {dims}, expected one 2D frame")
    if fields["ElementType"] not in _MET_TYPES:
        _fail(f"MHA ElementType {fields['ElementType'][:40]!r} is not a known pixel type")
    msb = [_bool(fields, k, False) for k in ("BinaryDataByteOrderMSB", "ElementByteOrderMSB")
           if k in fields]
    if len(set(msb)) > 1:
        _fail("MHA BinaryDataByteOrderMSB and ElementByteOrderMSB disagree")
    dtype = np.dtype(_MET_TYPES[fields["ElementType"]]).newbyteorder(">" if any(msb) else "<")
    spacing = _floats(fields.get("ElementSpacing", fields.get("ElementSize", " ".join(
        ["1"] * ndims))), "MHA ElementSpacing", ndims)
    given = [k for k in ("TransformMatrix", "Rotation", "Orientation") if k in fields]
    if len(given) > 1:
        _fail(f"MHA header gives the direction twice ({' and '.join(given)})")
    direction = (_floats(fields[given[0]], f"MHA {given[0]}", ndims * ndims)
                 .reshape(ndims, ndims).T if given else np.eye(ndims))  # MetaIO lists columns
    nbytes = _check_size(dims, dtype.itemsize, size, max_bytes)
    body = data[start:]
    if _bool(fields, "CompressedData", False):
        if "CompressedDataSize" in fields:
            declared = _ints(fields["CompressedDataSize"], "MHA CompressedDataSize", 1)[0]
            if declared != len(body):
                _fail(f"cannot read the MHA file (CompressedDataSize = {declared}, "
                      f"{len(body)} bytes follow the header)")
        raw = _inflate(body, "zlib", nbytes, "MHA")
    else:
        if "CompressedDataSize" in fields:
            _fail("MHA CompressedDataSize without CompressedData = True")
        if len(body) != nbytes:
            _fail(f"cannot read the MHA file ({len(body)} bytes of pixels follow the header, "
                  f"it declares {nbytes})")
        raw = body
    return _frame(raw, dtype, dims, spacing[:2], direction)


# ---- NRRD ------------------------------------------------------------------------------------

_NRRD_TYPES = {}
for _code, _names in (
        ("i1", "signed char, int8, int8_t"), ("u1", "uchar, unsigned char, uint8, uint8_t"),
        ("i2", "short, short int, signed short, signed short int, int16, int16_t"),
        ("u2", "ushort, unsigned short, unsigned short int, uint16, uint16_t"),
        ("i4", "int, signed int, int32, int32_t"), ("u4", "uint, unsigned int, uint32, uint32_t"),
        ("i8", "longlong, long long, long long int, signed long long, signed long long int, "
               "int64, int64_t"),
        ("u8", "ulonglong, unsigned long long, unsigned long long int, uint64, uint64_t"),
        ("f4", "float"), ("f8", "double")):
    for _name in _names.split(", "):
        _NRRD_TYPES[_name] = _code
_NRRD_FIELDS = {"type", "dimension", "sizes", "encoding", "endian", "spacings",
                "spacedirections", "space", "spacedimension", "spaceorigin", "spaceunits",
                "kinds", "centers", "centerings", "thicknesses", "axismins", "axismaxs",
                "labels", "units", "content", "min", "max", "oldmin", "oldmax",
                "measurementframe", "sampleunits", "blocksize", "number", "lineskip",
                "byteskip", "datafile"}
_ENCODINGS = {"raw": "raw", "gzip": "zlib", "gz": "zlib", "bzip2": "bzip2", "bz2": "bzip2"}
_TEXT_ENCODINGS = {"ascii", "text", "txt", "hex", "zrl"}
# ITK's reading of the NRRD space into its LPS frame: the signs of x and y.
_SPACES = {"left-posterior-superior": (1, 1), "lps": (1, 1), "right-anterior-superior": (-1, -1),
           "ras": (-1, -1), "left-anterior-superior": (1, -1), "las": (1, -1),
           "scanner-xyz": (1, 1), "3d-right-handed": (1, 1)}
_DOMAIN_KINDS = {"domain", "space", "time", "???", "none"}


def _vectors(text: str, n_axes: int) -> list[np.ndarray | None]:
    """NRRD ``space directions``: one ``(a,b,...)`` vector or ``none`` per axis."""
    items = re.findall(r"\([^()]*\)|none", text.strip())
    if len(items) != n_axes or re.sub(r"\([^()]*\)|none|\s", "", text):
        _fail(f"NRRD space directions {text[:60]!r}: expected {n_axes} vectors or 'none'")
    out = []
    for item in items:
        if item == "none":
            out.append(None)
            continue
        out.append(_floats(item.strip("()"), "NRRD space directions",
                           item.count(",") + 1))
    return out


def _decode_nrrd(data: bytes, size, max_bytes: int) -> tuple:
    fields: dict[str, str] = {}

    def stop(text: str) -> bool:
        if not text.strip():
            return True
        if text.startswith("#"):
            return False
        if ":=" in text:
            key = text.split(":=", 1)[0]
            if "".join(key.split()).lower() == "datafile":
                _fail("NRRD header names a separate data file; upload an NRRD with its data "
                      "attached")
            return False  # a key/value pair: metadata, not a field
        name, sep, value = text.partition(":")
        key = "".join(name.split()).lower()
        if not sep:
            _fail(f"NRRD header line {text[:60]!r} is not 'field: value'")
        if key == "datafile":
            _fail("NRRD header names a separate data file; upload an NRRD with its data "
                  "attached")
        if key not in _NRRD_FIELDS:
            _fail(f"NRRD header field {name.strip()[:40]!r} is not a NRRD field")
        if key in fields:
            _fail(f"NRRD header field {name.strip()[:40]!r} appears twice")
        fields[key] = value.strip()
        return False

    magic = re.match(rb"NRRD000[1-5]\r?\n", data[:10])
    if not magic:
        _fail("cannot read the NRRD file (the first line is not NRRD0001 to NRRD0005)")
    start = _header_lines(data, "NRRD", stop, magic.end())
    for key in ("type", "dimension", "sizes", "encoding"):
        if key not in fields:
            _fail(f"NRRD header lacks the {key!r} field")
    for key in ("lineskip", "byteskip"):
        if fields.get(key, "0") != "0":
            _fail(f"NRRD {key} is not supported in an upload (the data follow the header)")
    encoding = fields["encoding"].lower()
    if encoding in _TEXT_ENCODINGS:
        _fail(f"NRRD encoding {encoding!r} is not accepted; upload raw or gzip data")
    if encoding not in _ENCODINGS:
        _fail(f"NRRD encoding {encoding[:40]!r} is unknown (accepted: raw, gzip, bzip2)")
    type_name = " ".join(fields["type"].lower().split())
    if type_name not in _NRRD_TYPES:
        _fail(f"NRRD type {fields['type'][:40]!r} is not a known pixel type")
    dtype = np.dtype(_NRRD_TYPES[type_name])
    if dtype.itemsize > 1:
        endian = fields.get("endian", "").lower()
        if endian not in ("little", "big"):
            _fail("NRRD header needs 'endian: little' or 'endian: big' for this type")
        dtype = dtype.newbyteorder("<" if endian == "little" else ">")
    ndim = _ints(fields["dimension"], "NRRD dimension", 1)[0]
    if ndim not in (2, 3):
        _fail(f"NRRD dimension {ndim}, expected one 2D frame")
    sizes = _ints(fields["sizes"], "NRRD sizes", ndim)
    if min(sizes) < 1:
        _fail(f"NRRD sizes {sizes} must be positive")
    kinds = fields.get("kinds", " ".join(["domain"] * ndim)).lower().split()
    if len(kinds) != ndim:
        _fail(f"NRRD kinds {fields['kinds'][:60]!r}: expected {ndim}")
    directions = (_vectors(fields["spacedirections"], ndim) if "spacedirections" in fields
                  else [None] * ndim)
    spatial = [d is not None or (k in _DOMAIN_KINDS and "spacedirections" not in fields)
               for d, k in zip(directions, kinds, strict=True)]
    comps = 1
    if not spatial[0]:  # the fastest axis holds the components of a vector image
        comps = sizes[0]
        sizes, directions, spatial = sizes[1:], directions[1:], spatial[1:]
    if comps != 1:
        _fail(f"{comps} components per pixel (an RGB or vector image); convert the frame to "
              "greyscale")
    if not all(spatial) or len(sizes) not in (2, 3) or (len(sizes) == 3 and sizes[2] != 1):
        _fail(f"NRRD sizes {_ints(fields['sizes'], 'NRRD sizes')} with kinds {kinds}: expected "
              "one 2D frame")
    n = len(sizes)
    if "spacedirections" in fields:
        space = fields.get("space", "").lower()
        if space and space not in _SPACES:
            _fail(f"NRRD space {fields['space'][:40]!r} is not accepted (use "
                  "left-posterior-superior or a 'space dimension')")
        dim = directions[0].size
        if any(d.size != dim for d in directions) or dim != n:
            _fail(f"NRRD space directions of {dim} components for a {n}-axis frame")
        cols = np.stack(directions, axis=1)
        if space:
            cols[:2] *= np.array(_SPACES[space], dtype=np.float64)[:, None]
        spacing = np.linalg.norm(cols, axis=0)
        if np.any(spacing == 0):
            _fail("NRRD space directions has a zero vector")
        direction = cols / spacing
    else:
        spacing = np.ones(n)
        if "spacings" in fields:
            values = fields["spacings"].split()
            if len(values) != ndim:
                _fail(f"NRRD spacings {fields['spacings'][:60]!r}: expected {ndim} numbers")
            spacing = np.array([1.0 if v.lower() == "nan" else _floats(v, "NRRD spacings", 1)[0]
                                for v in values[ndim - n:]])  # a vector axis comes first
        direction = np.eye(n)
    nbytes = _check_size(sizes, dtype.itemsize, size, max_bytes)
    body = data[start:]
    if _ENCODINGS[encoding] == "raw":
        if len(body) != nbytes:
            _fail(f"cannot read the NRRD file ({len(body)} bytes of pixels follow the header, "
                  f"it declares {nbytes})")
        raw = body
    else:
        raw = _inflate(body, _ENCODINGS[encoding], nbytes, "NRRD")
    return _frame(raw, dtype, sizes, spacing[:2], direction)


# ---- entry -----------------------------------------------------------------------------------


def decode_upload(data: bytes, size=None, max_bytes: int = MAX_PIXEL_BYTES) -> tuple:
    """Pixels (rows, cols) float32 and spacing (sx, sy) of an uploaded MHA or NRRD frame.

    ``size`` (cols, rows), when given, is the only frame size accepted (refused
    with 422 from the header, before decoding); ``max_bytes`` bounds the
    decoded pixel bytes in any case. Raises :class:`UploadError`.
    """
    if not data:
        _fail("empty file")
    if data.startswith(b"NRRD000"):
        return _decode_nrrd(data, size, max_bytes)
    first = data[:200].split(b"\n", 1)[0]
    key = first.split(b"=", 1)[0].strip().decode("latin-1")
    if b"=" in first and key.lower() in _MET_LOWER:
        return _decode_mha(data, size, max_bytes)
    _fail("not an NRRD or MHA file (expected the NRRD0004 magic or a MetaImage header)", 415)
