"""OpenIGTLink framing and bodies: what pyigtl packs is read back; anything malformed is refused."""

import struct

import numpy as np
import pyigtl
import pytest

from calib import transforms as tf
from fusion.service import protocol as p


def _feed_all(data: bytes, chunk: int = 5, max_body: int = p.DEFAULT_MAX_BODY_BYTES):
    dec = p.FrameDecoder(max_body)
    out = []
    for i in range(0, len(data), chunk):
        out += dec.feed(data[i:i + chunk])
    return out, dec


def _with_body(message_bytes: bytes, body: bytes, fix_crc: bool = True) -> bytes:
    """Replace a packed message's body (and its size, and the CRC unless told not to)."""
    header = bytearray(message_bytes[:p.HEADER_SIZE])
    struct.pack_into(">Q", header, 42, len(body))
    if fix_crc:
        struct.pack_into(">Q", header, 50, p.CRC64(body))
    return bytes(header) + body


def test_reads_back_what_pyigtl_packs_byte_by_byte(rng):
    m = tf.transform_from_euler([0.3, -0.2, 0.1, 12.5, -40.0, 7.25])
    pixels = rng.integers(0, 255, (5, 7)).astype(np.uint8)
    ijk = np.diag([0.3, 0.4, 1.0, 1.0])
    ijk[:3, 3] = [1.0, 2.0, 3.0]
    stream = (pyigtl.TransformMessage(m, device_name="Flange", timestamp=1234.5).pack()
              + pyigtl.ImageMessage(pixels[None], ijk_to_world_matrix=ijk, device_name="Image",
                                    timestamp=99.25).pack()
              + p.pack_string("Cmd", "héllo × status"))
    out, dec = _feed_all(stream, chunk=1)
    assert [type(o) for o in out] == [p.RawMessage] * 3 and not dec.pending
    assert out[0].header.device_name == "Flange"
    assert out[0].header.timestamp == pytest.approx(1234.5, abs=1e-6)
    np.testing.assert_allclose(p.parse_transform(out[0]), m, atol=1e-5)
    img = p.parse_image(out[1])
    np.testing.assert_array_equal(img.pixels, pixels)
    assert img.spacing == pytest.approx((0.3, 0.4), rel=1e-6)
    np.testing.assert_allclose(img.ijk_to_world, ijk, atol=1e-5)  # origin back at pixel (0, 0)
    assert p.parse_string(out[2]) == "héllo × status"


def test_header_version_2_with_metadata():
    msg = pyigtl.TransformMessage(tf.make_transform(None, [1, 2, 3]), device_name="F")
    msg.header_version = 2
    msg.metadata = {"Status": "OK", "Probe": "C5-2"}
    (raw,), _ = _feed_all(msg.pack())
    np.testing.assert_allclose(p.parse_transform(raw)[:3, 3], [1, 2, 3])


def test_our_packers_round_trip_through_pyigtl():
    m = tf.transform_from_euler([0.1, 0.2, 0.3, 4.0, 5.0, 6.0])
    stream = p.pack_transform("CT", m, 7.5) + p.pack_json_string("S", {"a": 1})
    stream += p.pack_image("usnavImage", np.arange(12, dtype=np.float32).reshape(3, 4),
                           np.diag([0.5, 0.25, 1.0, 1.0]))
    out, _ = _feed_all(stream)
    header = pyigtl.MessageBase.parse_header(stream[:p.HEADER_SIZE])
    back = pyigtl.TransformMessage()
    back.unpack(header, stream[p.HEADER_SIZE:p.HEADER_SIZE + header["body_size"]])
    np.testing.assert_allclose(back.matrix, m, atol=1e-5)
    assert back.timestamp == pytest.approx(7.5)
    assert p.parse_string(out[1]) == '{"a":1}'
    img = p.parse_image(out[2])
    assert img.pixels.shape == (3, 4) and img.spacing == pytest.approx((0.5, 0.25))


def test_bad_crc_is_skipped_and_the_stream_continues():
    good = p.pack_transform("F", np.eye(4))
    bad = bytearray(good)
    bad[-1] ^= 0xFF  # corrupt the body, keep the header's CRC
    out, dec = _feed_all(bytes(bad) + good)
    assert isinstance(out[0], p.ProtocolError) and not out[0].fatal
    assert "CRC" in out[0].message
    assert isinstance(out[1], p.RawMessage) and not dec.pending


@pytest.mark.parametrize("mutate, problem", [
    (lambda h: h.__setitem__(slice(0, 2), b"\x00\x07"), "version 7"),
    (lambda h: h.__setitem__(slice(2, 14), b"\xffJUNK\x00\x00\x00\x00\x00\x00\x00"),
     "not an OpenIGTLink type"),
    (lambda h: h.__setitem__(slice(14, 34), b"\xff\xfe" + b"\x00" * 18), "not UTF-8"),
])
def test_unparseable_header_is_fatal(mutate, problem):
    raw = bytearray(p.pack_transform("F", np.eye(4)))
    mutate(raw)
    out, dec = _feed_all(bytes(raw))
    assert len(out) == 1 and out[0].fatal and problem in out[0].message
    assert dec.feed(p.pack_transform("F", np.eye(4))) == []  # framing is lost for good


def test_body_over_the_limit_is_refused_before_it_is_buffered():
    header = bytearray(p.pack_transform("F", np.eye(4))[:p.HEADER_SIZE])
    struct.pack_into(">Q", header, 42, 1 << 40)
    out, dec = _feed_all(bytes(header), max_body=1024)
    assert out[0].fatal and "exceeds the limit of 1024" in out[0].message
    assert not dec.pending


def test_truncated_message_stays_pending():
    data = p.pack_transform("F", np.eye(4))
    out, dec = _feed_all(data[:-10])
    assert out == [] and dec.pending
    assert "TRANSFORM 'F': 38 of 48 body bytes" in dec.pending_description


@pytest.mark.parametrize("matrix, problem", [
    (np.full((4, 4), np.nan), "NaN"),
    (np.diag([2.0, 1.0, 1.0, 1.0]), "not a rigid"),
    (np.diag([-1.0, 1.0, 1.0, 1.0]), "not a rigid"),  # a reflection
])
def test_transform_content_must_be_finite_and_rigid(matrix, problem):
    (raw,), _ = _feed_all(pyigtl.TransformMessage(matrix, device_name="F").pack())
    with pytest.raises(p.MessageError, match=problem):
        p.parse_transform(raw)


def test_short_transform_body_is_an_error_not_a_crash():
    raw = _with_body(p.pack_transform("F", np.eye(4)), b"\x00" * 20)
    (msg,), _ = _feed_all(raw)
    with pytest.raises(p.MessageError, match="20 bytes, expected 48"):
        p.parse_transform(msg)


def _image_bytes(pixels, spacing=(0.5, 0.5), **kw):
    ijk = np.diag([spacing[0], spacing[1], 1.0, 1.0])
    return pyigtl.ImageMessage(pixels, ijk_to_world_matrix=ijk, device_name="Image", **kw).pack()


@pytest.mark.parametrize("make, problem", [
    (lambda: _image_bytes(np.zeros((1, 4, 5, 3), np.uint8)), "3 components"),
    (lambda: _image_bytes(np.zeros((3, 4, 5), np.uint8)), "expected a 2D frame"),
    (lambda: _image_bytes(np.zeros((1, 4, 5), np.uint8), spacing=(0.0, 0.5)), "spacing"),
    (lambda: _image_bytes(np.full((1, 4, 5), np.nan, np.float32)), "NaN"),
    (lambda: _with_body(_image_bytes(np.zeros((1, 4, 5), np.uint8)),
                        _image_bytes(np.zeros((1, 4, 5), np.uint8))[p.HEADER_SIZE:-3]),
     "pixel bytes"),
    (lambda: _with_body(_image_bytes(np.zeros((1, 4, 5), np.uint8)), b"\x00" * 30),
     "shorter than"),
])
def test_image_content_errors(make, problem):
    (msg,), _ = _feed_all(make())
    with pytest.raises(p.MessageError, match=problem):
        p.parse_image(msg)


def test_string_errors():
    raw = _with_body(p.pack_string("S", "abc"), struct.pack(">HH", 3, 10) + b"abc")
    (msg,), _ = _feed_all(raw)
    with pytest.raises(p.MessageError, match="says 10 characters"):
        p.parse_string(msg)
    raw = _with_body(p.pack_string("S", "abc"), struct.pack(">HH", 3, 2) + b"\xff\xfe")
    (msg,), _ = _feed_all(raw)
    with pytest.raises(p.MessageError, match="not valid ascii"):
        p.parse_string(msg)


def test_bad_extended_header_sizes():
    msg = pyigtl.TransformMessage(np.eye(4), device_name="F")
    msg.header_version = 2
    packed = bytearray(msg.pack())
    body = bytearray(packed[p.HEADER_SIZE:])
    struct.pack_into(">H", body, 0, 4000)  # extended header bigger than the body
    (raw,), _ = _feed_all(_with_body(bytes(packed), bytes(body)))
    with pytest.raises(p.MessageError, match="do not fit"):
        p.parse_transform(raw)
