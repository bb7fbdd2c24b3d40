"""OpenIGTLink framing and the three message bodies the service speaks: TRANSFORM, IMAGE, STRING.

The protocol (Tokuda et al., "OpenIGTLink: an open network protocol for
image-guided therapy environment", Int J Med Robot Comput Assist Surg 5(4),
2009, doi:10.1002/rcs.274; message specifications at openigtlink.org,
protocol versions 1–3) frames every message with a 58-byte big-endian header
``version:u16, type:char[12], device:char[20], timestamp:u32+u32 (seconds,
2⁻³² fractions), body_size:u64, crc:u64`` where the CRC is ECMA-182 CRC-64
of the body. Header version 2 (protocol 3) puts a 12-byte extended header
before the content and a metadata block after it.

Receiving is hand-written here rather than taken from pyigtl because the
service must survive any byte stream: pyigtl's ``unpack`` never checks the
CRC, trusts every length it reads (a short TRANSFORM body raises
``struct.error``, an IMAGE whose declared size disagrees with its data raises
in ``reshape``, a sub-volume raises ``NotImplementedError``, a non-UTF-8
device name raises ``UnicodeDecodeError``) and its socket reader drops a
partial header on a timeout. :class:`FrameDecoder` is incremental (bytes in,
whole messages or errors out), bounds the body size before buffering it,
and reports every problem as a :class:`ProtocolError` saying whether the
stream can continue. Sending reuses pyigtl's message classes (``pack()``),
whose output 3D Slicer and PLUS read; their CRC function is reused too.

3D Slicer (OpenIGTLinkIO's converters) reads a TRANSFORM as the node's RAS
"to parent" matrix and an IMAGE's matrix as IJK→RAS, ignoring the IMAGE
coordinate field; :func:`parse_image` therefore takes the spacing from the
column norms of that matrix, as Slicer does.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
import time
from dataclasses import dataclass, field

import numpy as np
from pyigtl.messages import CRC64, ImageMessage, StringMessage, TransformMessage

__all__ = [
    "HEADER_SIZE",
    "DEFAULT_PORT",
    "DEFAULT_MAX_BODY_BYTES",
    "Header",
    "RawMessage",
    "ProtocolError",
    "MessageError",
    "FrameDecoder",
    "parse_header",
    "content_of",
    "parse_transform",
    "parse_image",
    "parse_string",
    "ImageContent",
    "pack_transform",
    "pack_string",
    "pack_json_string",
    "pack_image",
    "checksum",
]

HEADER_SIZE = 58
DEFAULT_PORT = 18944
DEFAULT_MAX_BODY_BYTES = 16 * 1024 * 1024
_HEADER = struct.Struct(">H12s20sIIQQ")
_EXT_HEADER = struct.Struct(">HHII")
_TRANSFORM = struct.Struct(">12f")
_IMAGE_HEADER = struct.Struct(">HBBBBHHH12fHHHHHH")
_STRING_HEADER = struct.Struct(">HH")
_SCALAR_TYPES = {2: np.int8, 3: np.uint8, 4: np.int16, 5: np.uint16, 6: np.int32, 7: np.uint32,
                 10: np.float32, 11: np.float64}
_CHARSETS = {3: "ascii", 106: "utf-8"}
_TYPE_CHARS = set(b"ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_")


class MessageError(ValueError):
    """A whole message arrived but its content is wrong (the stream itself is fine)."""


@dataclass(frozen=True)
class ProtocolError:
    """A problem in the byte stream; ``fatal`` when framing is lost and the connection closes."""

    message: str
    fatal: bool
    message_type: str = ""
    device_name: str = ""
    checksum: str = ""


@dataclass(frozen=True)
class Header:
    version: int
    message_type: str
    device_name: str
    timestamp: float
    body_size: int
    crc: int


@dataclass(frozen=True)
class RawMessage:
    """A message whose header parsed and whose body matched its CRC."""

    header: Header
    body: bytes
    received: float = field(default_factory=time.monotonic)

    @property
    def checksum(self) -> str:
        return checksum(self.body)


def checksum(data: bytes) -> str:
    """SHA-256 hex digest, the checksum the store keeps for every input."""
    return hashlib.sha256(data).hexdigest()


def _frac_to_seconds(frac: int) -> float:
    return frac / 2.0**32


def _c_string(raw: bytes, what: str) -> str:
    text = raw.split(b"\0", 1)[0]
    try:
        return text.decode("ascii").rstrip(" \t\r\n")
    except UnicodeDecodeError:
        raise MessageError(f"{what}: not ASCII ({text[:20]!r})") from None


def parse_header(data: bytes) -> Header:
    """The 58-byte header; raises :class:`MessageError` when it cannot be a valid one."""
    if len(data) != HEADER_SIZE:
        raise MessageError(f"header: expected {HEADER_SIZE} bytes, got {len(data)}")
    version, mtype, device, sec, frac, size, crc = _HEADER.unpack(data)
    if version not in (1, 2):
        raise MessageError(f"header: version {version}, expected 1 or 2")
    type_bytes = mtype.split(b"\0", 1)[0]
    if not type_bytes or not set(type_bytes) <= _TYPE_CHARS:
        raise MessageError(f"header: message type {type_bytes[:12]!r} is not an OpenIGTLink type")
    message_type = type_bytes.decode("ascii")
    try:
        device_name = device.split(b"\0", 1)[0].decode("utf-8").rstrip(" \t\r\n")
    except UnicodeDecodeError:
        raise MessageError(f"header: device name of {message_type} is not UTF-8") from None
    return Header(version, message_type, device_name, sec + _frac_to_seconds(frac), size, crc)


class FrameDecoder:
    """Incremental OpenIGTLink reader: :meth:`feed` bytes, get whole messages and errors.

    A header that cannot be parsed, or that announces a body over
    ``max_body_bytes``, is fatal (the stream has no other way to find the next
    message). A body whose CRC fails is skipped and reported; the stream
    continues with the next header.
    """

    def __init__(self, max_body_bytes: int = DEFAULT_MAX_BODY_BYTES):
        if max_body_bytes < 0:
            raise ValueError(f"max_body_bytes: expected >= 0, got {max_body_bytes}")
        self.max_body_bytes = int(max_body_bytes)
        self._buf = bytearray()
        self._header: Header | None = None
        self._broken = False
        self.last_progress = time.monotonic()

    @property
    def pending(self) -> bool:
        """True while part of a message has been received but not all of it."""
        return bool(self._buf) or self._header is not None

    @property
    def pending_description(self) -> str:
        h = self._header
        if h is None:
            return f"{len(self._buf)} of {HEADER_SIZE} header bytes"
        return f"{h.message_type} {h.device_name!r}: {len(self._buf)} of {h.body_size} body bytes"

    def feed(self, data: bytes) -> list[RawMessage | ProtocolError]:
        if self._broken:
            return []
        if data:
            self._buf += data
            self.last_progress = time.monotonic()
        out: list[RawMessage | ProtocolError] = []
        while True:
            if self._header is None:
                if len(self._buf) < HEADER_SIZE:
                    return out
                raw = bytes(self._buf[:HEADER_SIZE])
                try:
                    header = parse_header(raw)
                except MessageError as exc:
                    self._broken = True
                    self._buf.clear()
                    out.append(ProtocolError(f"{exc}; closing the connection", fatal=True))
                    return out
                if header.body_size > self.max_body_bytes:
                    self._broken = True
                    self._buf.clear()
                    out.append(ProtocolError(
                        f"{header.message_type} {header.device_name!r}: body of "
                        f"{header.body_size} bytes exceeds the limit of {self.max_body_bytes}; "
                        "closing the connection", fatal=True,
                        message_type=header.message_type, device_name=header.device_name))
                    return out
                del self._buf[:HEADER_SIZE]
                self._header = header
            header = self._header
            if len(self._buf) < header.body_size:
                return out
            body = bytes(self._buf[:header.body_size])
            del self._buf[:header.body_size]
            self._header = None
            crc = CRC64(body)
            if crc != header.crc:
                out.append(ProtocolError(
                    f"{header.message_type} {header.device_name!r}: CRC mismatch (header "
                    f"{header.crc:#018x}, body {crc:#018x}); message ignored", fatal=False,
                    message_type=header.message_type, device_name=header.device_name,
                    checksum=checksum(body)))
                continue
            out.append(RawMessage(header, body))


def content_of(message: RawMessage) -> bytes:
    """The message content: the body without the version-2 extended header and metadata."""
    body = message.body
    if message.header.version < 2:
        return body
    what = f"{message.header.message_type} {message.header.device_name!r}"
    if len(body) < _EXT_HEADER.size:
        raise MessageError(f"{what}: body of {len(body)} bytes is shorter than the extended header")
    ext_size, meta_header_size, meta_size, _msg_id = _EXT_HEADER.unpack_from(body)
    end = len(body) - meta_header_size - meta_size
    if ext_size < _EXT_HEADER.size or end < ext_size:
        raise MessageError(f"{what}: extended header sizes ({ext_size}, {meta_header_size}, "
                           f"{meta_size}) do not fit a body of {len(body)} bytes")
    return body[ext_size:end]


def parse_transform(message: RawMessage) -> np.ndarray:
    """A TRANSFORM's 4×4 (float64); raises :class:`MessageError` unless finite and rigid."""
    what = f"TRANSFORM {message.header.device_name!r}"
    content = content_of(message)
    if len(content) != _TRANSFORM.size:
        raise MessageError(f"{what}: content of {len(content)} bytes, expected {_TRANSFORM.size}")
    v = _TRANSFORM.unpack(content)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = v[0:3], v[3:6], v[6:9], v[9:12]
    if not np.all(np.isfinite(m)):
        raise MessageError(f"{what}: matrix has NaN or infinite entries")
    r = m[:3, :3]
    # float32 on the wire: 1e-4 is ~50× its rounding of a unit rotation.
    dev = float(np.max(np.abs(r.T @ r - np.eye(3))))
    det = float(np.linalg.det(r))
    if dev > 1e-4 or det <= 0:
        raise MessageError(f"{what}: not a rigid transform (max |RᵀR − I| = {dev:.3g}, "
                           f"det R = {det:.4g})")
    return m


@dataclass(frozen=True)
class ImageContent:
    """A 2D frame: pixels (rows, columns) as float32, spacing (x = columns, y = rows) in mm.

    ``raw_pixels`` are the same pixels in the message's own scalar type (native
    byte order), what the service echoes back.
    """

    pixels: np.ndarray
    spacing: tuple[float, float]
    ijk_to_world: np.ndarray
    scalar_type: str
    raw_pixels: np.ndarray | None = None


def parse_image(message: RawMessage) -> ImageContent:
    """An IMAGE's single-slice scalar frame; raises :class:`MessageError` on anything else."""
    what = f"IMAGE {message.header.device_name!r}"
    content = content_of(message)
    if len(content) < _IMAGE_HEADER.size:
        raise MessageError(f"{what}: content of {len(content)} bytes is shorter than the "
                           f"{_IMAGE_HEADER.size}-byte image header")
    v = _IMAGE_HEADER.unpack_from(content)
    version, comps, stype, endian, _coord = v[0:5]
    size = v[5:8]
    mat = v[8:20]
    sub_offset, sub_size = v[20:23], v[23:26]
    if version != 1:
        raise MessageError(f"{what}: image header version {version}, expected 1")
    if comps != 1:
        raise MessageError(f"{what}: {comps} components per pixel, expected 1 (grey-level US)")
    if stype not in _SCALAR_TYPES:
        raise MessageError(f"{what}: unknown scalar type {stype}")
    if endian not in (1, 2):
        raise MessageError(f"{what}: endianness code {endian}, expected 1 (big) or 2 (little)")
    if size[2] != 1 or size[0] < 2 or size[1] < 2:
        raise MessageError(f"{what}: size {list(size)}, expected a 2D frame (i, j ≥ 2, k = 1)")
    if tuple(sub_offset) != (0, 0, 0) or tuple(sub_size) != tuple(size):
        raise MessageError(f"{what}: sub-volume {list(sub_offset)}+{list(sub_size)}; only whole "
                           "frames are accepted")
    dtype = np.dtype(_SCALAR_TYPES[stype]).newbyteorder(">" if endian == 1 else "<")
    expected = size[0] * size[1] * dtype.itemsize
    data = content[_IMAGE_HEADER.size:]
    if len(data) != expected:
        raise MessageError(f"{what}: {len(data)} pixel bytes, expected {expected} for "
                           f"{size[0]}×{size[1]} {dtype.name}")
    t, s, n, c = (np.array(mat[k:k + 3], dtype=np.float64) for k in (0, 3, 6, 9))
    if not all(np.all(np.isfinite(x)) for x in (t, s, n, c)):
        raise MessageError(f"{what}: geometry matrix has NaN or infinite entries")
    sx, sy = float(np.linalg.norm(t)), float(np.linalg.norm(s))
    if sx <= 0 or sy <= 0:
        raise MessageError(f"{what}: pixel spacing ({sx:g}, {sy:g}) mm must be positive")
    if abs(float(t @ s)) / (sx * sy) > 1e-3:
        raise MessageError(f"{what}: row and column directions are not perpendicular")
    raw = np.frombuffer(data, dtype=dtype).reshape(size[1], size[0]).astype(
        dtype.newbyteorder("="))
    pixels = raw.astype(np.float32)
    if not np.all(np.isfinite(pixels)):
        raise MessageError(f"{what}: pixels contain NaN or infinite values")
    ijk = np.eye(4)
    ijk[:3, 0], ijk[:3, 1] = t, s
    ijk[:3, 2] = n if np.linalg.norm(n) > 0 else np.cross(t, s) / math.sqrt(sx * sy)
    # The message carries the centre of the image; move it back to pixel (0, 0).
    ijk[:3, 3] = c - t * (size[0] - 1) / 2.0 - s * (size[1] - 1) / 2.0
    return ImageContent(pixels, (sx, sy), ijk, dtype.name, raw)


def parse_string(message: RawMessage) -> str:
    """A STRING's text; raises :class:`MessageError` on a bad length or encoding."""
    what = f"STRING {message.header.device_name!r}"
    content = content_of(message)
    if len(content) < _STRING_HEADER.size:
        raise MessageError(f"{what}: content of {len(content)} bytes is shorter than 4")
    encoding, length = _STRING_HEADER.unpack_from(content)
    if len(content) != _STRING_HEADER.size + length:
        raise MessageError(f"{what}: says {length} characters, carries "
                           f"{len(content) - _STRING_HEADER.size} bytes")
    charset = _CHARSETS.get(encoding)
    if charset is None:
        raise MessageError(f"{what}: character set {encoding} (MIBenum) is not supported")
    try:
        return content[_STRING_HEADER.size:].decode(charset)
    except UnicodeDecodeError:
        raise MessageError(f"{what}: text is not valid {charset}") from None


class _TextMessage(StringMessage):
    """pyigtl's STRING, but any text: its ``encode_text`` catches the wrong exception for UTF-8."""

    def _pack_content(self) -> bytes:
        encoded = self.string.encode("utf-8")[:0xFFFF]
        charset = 3 if encoded.isascii() else 106
        return _STRING_HEADER.pack(charset, len(encoded)) + encoded


def _stamp(message, timestamp: float | None) -> bytes:
    if timestamp is not None:
        message.timestamp = float(timestamp)
    return message.pack()


def pack_transform(device_name: str, matrix, timestamp: float | None = None) -> bytes:
    """A TRANSFORM message (header version 1) carrying ``matrix``'s top three rows."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"matrix: expected a 4x4, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError("matrix: has NaN or infinite entries")
    return _stamp(TransformMessage(m, device_name=device_name[:20]), timestamp)


def pack_string(device_name: str, text: str, timestamp: float | None = None) -> bytes:
    """A STRING message; the text is sent as ASCII when it is, else UTF-8."""
    return _stamp(_TextMessage(text, device_name=device_name[:20]), timestamp)


def pack_json_string(device_name: str, doc: dict, timestamp: float | None = None) -> bytes:
    """A STRING message whose text is ``doc`` as compact JSON (ASCII)."""
    return pack_string(device_name, json.dumps(doc, separators=(",", ":"), allow_nan=False),
                       timestamp)


def pack_image(device_name: str, pixels, ijk_to_world, timestamp: float | None = None,
               coordinates: str = "lps") -> bytes:
    """A single-slice IMAGE; ``pixels`` (rows, columns) and its 4×4 IJK→world (spacing in it).

    The pixels go out in their own scalar type (a uint8 frame stays 1 byte a
    pixel); ``coordinates`` (``"lps"`` or ``"ras"``) is the world of
    ``ijk_to_world``, written to the IMAGE header's coordinate field (1 = RAS,
    2 = LPS) so that the flag says what the matrix is.
    """
    arr = np.asarray(pixels)
    if arr.ndim != 2:
        raise ValueError(f"pixels: expected a 2D array, got shape {arr.shape}")
    dtype = arr.dtype.newbyteorder("=")
    if not any(dtype == t for t in _SCALAR_TYPES.values()):
        raise ValueError(f"pixels: scalar type {arr.dtype.name} cannot be sent (OpenIGTLink "
                         "IMAGE takes int8-32, uint8-32, float32 and float64)")
    if coordinates not in ("lps", "ras"):
        raise ValueError(f"coordinates: expected 'lps' or 'ras', got {coordinates!r}")
    arr = np.ascontiguousarray(arr, dtype=dtype)  # native byte order: pyigtl's types are native
    # pyigtl sizes a 2D array as (1, cols, rows); a (1, rows, cols) array gives (cols, rows, 1).
    message = ImageMessage(arr[None], ijk_to_world_matrix=np.asarray(ijk_to_world),
                           world_coordinate_system=coordinates, device_name=device_name[:20])
    return _stamp(message, timestamp)
