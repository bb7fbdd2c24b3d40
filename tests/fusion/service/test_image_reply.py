"""The echoed IMAGE ``usnavImage``, decoded by hand: its coordinate flag, scalar type and pixels.

Issue 20: the reply said LPS (pyigtl's default) while its matrix was RAS,
and a uint8 frame came back as float32. Here the bytes are read off the
socket and unpacked with :mod:`struct` (58-byte header, IMAGE header v1),
independently of pyigtl and of the service's own decoder.
"""

import socket
import struct
import time

import numpy as np
import pytest
import SimpleITK as sitk

from calib import transforms as tf
from fusion.service import RegistrationService, create_session, load_session
from fusion.service import protocol as p

HEADER = struct.Struct(">H12s20sIIQQ")  # version, type, device, sec, frac, body size, crc
IMAGE_HEADER = struct.Struct(">HBBBBHHH12fHHHHHH")  # 72 bytes
SIZE, SPACING = (40, 30), (0.5, 0.4)


def _registration(pixels, spacing, init):
    return init, 0.0  # stands in for the MRF search: the answer is the prior


def _session(folder, coordinates):
    rng = np.random.default_rng(11)
    volume = sitk.GetImageFromArray(rng.random((12, 16, 20)).astype(np.float32))

    def rigid():
        return tf.transform_from_euler(np.r_[rng.uniform(-0.5, 0.5, 3), rng.uniform(-9, 9, 3)])
    return create_session(folder, volume, rigid(), rigid(), rigid(), rigid(), [1.0, 2.0, 3.0],
                          [4.0, -5.0, 60.0], SIZE, SPACING,
                          settings={"igtl": {"coordinates": coordinates}})


def _read_messages(sock, want_device, timeout=20.0):
    """(header fields, body) of each message until one from ``want_device`` arrives."""
    buf = b""
    deadline = time.monotonic() + timeout
    out = []
    while time.monotonic() < deadline:
        while len(buf) >= HEADER.size:
            version, mtype, device, sec, frac, size, crc = HEADER.unpack_from(buf)
            if len(buf) < HEADER.size + size:
                break
            body = buf[HEADER.size:HEADER.size + size]
            buf = buf[HEADER.size + size:]
            device = device.rstrip(b"\0").decode()
            out.append(((version, mtype.rstrip(b"\0").decode(), device, sec + frac / 2**32), body))
            if device == want_device:
                return out
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            data = sock.recv(1 << 20)
        except TimeoutError:
            break
        if not data:
            break
        buf += data
    pytest.fail(f"no {want_device} message within {timeout} s")


@pytest.mark.parametrize(("coordinates", "flag"), [("ras", 1), ("lps", 2)])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_the_echoed_image_carries_its_matrix_world_and_the_frame_scalar_type(
        tmp_path, coordinates, flag, dtype):
    session = load_session(_session(tmp_path / "s", coordinates))
    svc = RegistrationService(session, _registration, igtl_port=0, http=False).start()
    pixels = np.random.default_rng(3).integers(0, np.iinfo(dtype).max, SIZE[::-1], dtype=dtype)
    ib_from_if = tf.transform_from_euler([0.1, -0.2, 0.3, 5.0, 6.0, 7.0])
    ts = 1234.5
    try:
        with socket.create_connection(svc.igtl_address, timeout=10) as sock:
            sock.sendall(p.pack_transform("Flange", ib_from_if, ts)
                         + p.pack_image("Image", pixels, np.diag([*SPACING, 1.0, 1.0]), ts))
            messages = _read_messages(sock, "usnavImage")
    finally:
        svc.stop()
    (version, mtype, _, stamp), body = messages[-1]
    assert (version, mtype) == (1, "IMAGE") and abs(stamp - ts) < 1e-3
    v = IMAGE_HEADER.unpack_from(body)
    image_version, components, scalar_type, endian, coord = v[0:5]
    assert (image_version, components, coord) == (1, 1, flag)
    assert scalar_type == {np.uint8: 3, np.uint16: 5}[dtype]
    size = v[5:8]
    assert size == (SIZE[0], SIZE[1], 1)
    data = body[IMAGE_HEADER.size:]
    assert len(data) == SIZE[0] * SIZE[1] * np.dtype(dtype).itemsize
    got = np.frombuffer(data, np.dtype(dtype).newbyteorder(">" if endian == 1 else "<"))
    np.testing.assert_array_equal(got.reshape(SIZE[1], SIZE[0]), pixels)
    # The matrix is in the world the flag names: pixel (u, v) at pb_from_us2d·(u sx, v sy, 0),
    # as F·that in RAS (F = diag(−1, −1, 1)); the message carries the image's centre.
    pb_from_us2d = session.pb_from_ib @ ib_from_if @ session.if_from_us2d
    world = np.diag([-1.0, -1.0, 1.0, 1.0]) if coordinates == "ras" else np.eye(4)
    expected = world @ pb_from_us2d @ np.diag([*SPACING, 1.0, 1.0])
    t, s, c = np.array(v[8:11]), np.array(v[11:14]), np.array(v[17:20])
    np.testing.assert_allclose(t, expected[:3, 0], atol=1e-4)
    np.testing.assert_allclose(s, expected[:3, 1], atol=1e-4)
    centre = expected @ [(SIZE[0] - 1) / 2.0, (SIZE[1] - 1) / 2.0, 0.0, 1.0]
    np.testing.assert_allclose(c, centre[:3], atol=1e-2)


def test_pack_image_refuses_what_openigtlink_cannot_carry():
    with pytest.raises(ValueError, match="coordinates"):
        p.pack_image("Image", np.zeros((3, 4), np.uint8), np.eye(4), coordinates="xyz")
    with pytest.raises(ValueError, match="scalar type int64"):
        p.pack_image("Image", np.zeros((3, 4), np.int64), np.eye(4))
    big_endian = np.arange(12, dtype=">u2").reshape(3, 4)
    back = p.parse_image(p.FrameDecoder().feed(p.pack_image("Image", big_endian, np.eye(4)))[0])
    assert back.scalar_type == "uint16"
    np.testing.assert_array_equal(back.raw_pixels, big_endian)
