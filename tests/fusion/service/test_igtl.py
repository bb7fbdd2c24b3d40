"""The real service on loopback over OpenIGTLink: true transforms back, malformed input survived."""

import json
import socket
import struct
import time

import numpy as np
import pyigtl
import pytest

from calib import transforms as tf
from calib.io.transform_files import lps_to_ras
from fusion.phantoms.service_case import SMALL_SEARCH, cached_service_case
from fusion.service import RegistrationService, load_session
from fusion.service import protocol as p
from fusion.service.client import RecordingClient

CASE = dict(seed=3, size="small", poses=3, n_frames=4, rate_hz=2.5, phantom_plan=False,
            settings={"registration": SMALL_SEARCH})
TARGET_TOL_MM = 2.5  # the small search's accuracy on this phantom is ~1 mm
ROTATION_TOL = 0.06


@pytest.fixture
def case(request, tmp_path_factory, tmp_path):
    # pytest's cache keeps the simulated case between runs (keyed by the simulators' code).
    cache = getattr(request.config, "cache", None)
    root = (cache.mkdir("usnav-service-cases") if cache is not None
            else tmp_path_factory.getbasetemp() / "usnav-service-cases")
    return cached_service_case(root, tmp_path / "session", **CASE)


@pytest.fixture
def service(case):
    svc = RegistrationService(load_session(case.session), igtl_port=0, http=False).start()
    yield svc
    svc.stop()


def _frame_bytes(frame, ts, device="Image"):
    ijk = np.diag([frame.spacing[0], frame.spacing[1], 1.0, 1.0])
    return (p.pack_transform("FlangeToBase", frame.ib_from_if, ts)
            + p.pack_image(device, frame.pixels, ijk, ts))


def _is(kind, device, ts=None):
    def pred(m):
        return (m.header.message_type == kind and m.header.device_name == device
                and (ts is None or abs(m.header.timestamp - ts) < 1e-3))
    return pred


def _check_against_truth(case, frame, pb_from_ct):
    target = tf.apply(pb_from_ct, case.target_ct)[0]
    assert np.linalg.norm(target - frame.target_pb) < TARGET_TOL_MM
    assert tf.rotation_error(pb_from_ct, frame.pb_from_ct) < ROTATION_TOL


def _pyigtl_wait(client, device, ts, timeout=30.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = client.wait_for_message(device, timeout=max(0.0, deadline - time.monotonic()))
        if msg is not None and abs(msg.timestamp - ts) < 1e-3:
            return msg
    return None


def test_pyigtl_client_streams_frames_and_gets_the_true_ct_pose(case, service):
    host, port = service.igtl_address
    sender = pyigtl.OpenIGTLinkClient(host, port)
    watcher = RecordingClient(host, port)  # a second client, as 3D Slicer beside the sender
    try:
        for k, frame in enumerate(case.frames):
            ts = 1000.0 + k
            ijk = np.diag([frame.spacing[0], frame.spacing[1], 1.0, 1.0])
            sender.send_message(pyigtl.TransformMessage(
                frame.ib_from_if, timestamp=ts, device_name="FlangeToBase"))
            sender.send_message(pyigtl.ImageMessage(
                frame.pixels[None], ijk_to_world_matrix=ijk, timestamp=ts, device_name="Image"))
            ct = _pyigtl_wait(sender, "CTToPunctureBase", ts)
            assert ct is not None, f"no answer to frame {k}"
            pb_from_ct = lps_to_ras(np.asarray(ct.matrix, dtype=np.float64))
            _check_against_truth(case, frame, pb_from_ct)
            target = _pyigtl_wait(sender, "TargetToPunctureBase", ts)
            expected = lps_to_ras(pb_from_ct @ tf.make_transform(None, case.target_ct))
            np.testing.assert_allclose(target.matrix, expected, atol=2e-3)
        n = len(case.frames)
        assert watcher.wait_count(_is("TRANSFORM", "CTToPunctureBase"), n, timeout=10) == n
        image = watcher.wait_for(_is("IMAGE", "usnavImage", 1000.0 + n - 1))
        placed = p.parse_image(image)
        # The echoed frame sits where the chain puts the image plane in the puncture base.
        # Pixel (u, v) is at F·pb_from_us2d·(u sx, v sy, 0) in the RAS view of the puncture base.
        pb_from_us2d = service.engine.last.pb_from_us2d
        scale = np.diag([*case.frames[-1].spacing, 1.0, 1.0])
        expected = np.diag([-1.0, -1.0, 1.0, 1.0]) @ pb_from_us2d @ scale
        np.testing.assert_allclose(placed.ijk_to_world[:3, [0, 1, 3]], expected[:3, [0, 1, 3]],
                                   atol=2e-2)
        statuses = watcher.strings("usnavStatus")
        assert [s["status"] for s in statuses] == ["ok"] * n
    finally:
        sender.stop()
        watcher.close()
    results = service.store.rows("results")
    assert [r["status"] for r in results] == ["ok"] * n
    kinds = [r["kind"] for r in service.store.rows("requests")]
    assert kinds.count("IMAGE") == n and kinds.count("TRANSFORM") == n
    assert all(r["input_checksum"] for r in results)


def _malformed_messages(frame):
    ts = 5.0
    good_pose = p.pack_transform("FlangeToBase", frame.ib_from_if, ts)
    bad_crc = bytearray(good_pose)
    bad_crc[-1] ^= 0x55
    image = p.pack_image("Image", frame.pixels, np.diag([*frame.spacing, 1.0, 1.0]), ts)

    def body(msg, new_body):
        header = bytearray(msg[:p.HEADER_SIZE])
        struct.pack_into(">QQ", header, 42, len(new_body), p.CRC64(new_body))
        return bytes(header) + new_body

    small = np.zeros((10, 20), np.uint8)
    return [
        pyigtl.PointMessage(positions=[1.0, 2.0, 3.0], device_name="P").pack(),  # wrong type
        body(p.pack_transform("GET", np.eye(4)), b"").replace(b"TRANSFORM", b"GET_TRANS", 1),
        bytes(bad_crc),
        pyigtl.TransformMessage(np.full((4, 4), np.nan), device_name="Flange").pack(),
        pyigtl.TransformMessage(np.diag([1.5, 1.0, 1.0, 1.0]), device_name="Flange").pack(),
        body(good_pose, good_pose[p.HEADER_SIZE:p.HEADER_SIZE + 30]),  # truncated body
        p.pack_image("Image", small, np.diag([*frame.spacing, 1.0, 1.0])),  # wrong size
        p.pack_image("Image", frame.pixels, np.diag([0.3, 0.3, 1.0, 1.0])),  # wrong spacing
        body(image, image[p.HEADER_SIZE:-100]),  # pixels cut short
        p.pack_image("Image", np.full(frame.pixels.shape, np.nan, np.float32),
                     np.diag([*frame.spacing, 1.0, 1.0])),
        p.pack_string("Cmd", "launch the robot"),
        body(p.pack_string("Cmd", "x"), struct.pack(">HH", 3, 99) + b"x"),
        p.pack_transform("CTToPunctureBase", np.eye(4)),  # our own output echoed back
    ]


def test_a_thousand_malformed_messages_then_a_correct_answer(case, service):
    host, port = service.igtl_address
    frame = case.frames[0]
    kinds = _malformed_messages(frame)
    flood = kinds * -(-1000 // len(kinds))
    is_error = _is("STRING", "usnavError")
    assert len(flood) >= 1000
    with RecordingClient(host, port) as client:
        for i in range(0, len(flood), 48):
            client.send(b"".join(flood[i:i + 48]))
        assert client.wait_count(is_error, len(flood), timeout=30) == len(flood)
        errors = client.strings("usnavError")
        for needle in ("message type not handled", "CRC mismatch", "NaN", "not a rigid",
                       "content of 30 bytes", "frame of 20×10 pixels", "pixel spacing",
                       "pixel bytes", "unknown command", "says 99 characters",
                       "service's own outputs"):
            assert any(needle in e["error"] for e in errors), needle

    # Framing errors close that connection only; a client vanishing mid-message is recorded.
    oversize = bytearray(p.pack_transform("F", np.eye(4))[:p.HEADER_SIZE])
    struct.pack_into(">Q", oversize, 42, 1 << 40)
    for junk in (bytes(oversize), b"\x00\x09" + b"Z" * 56, b"GET / HTTP/1.1\r\n" * 4):
        with RecordingClient(host, port) as client:
            client.send(junk)
            assert client.wait_for(is_error, timeout=10) is not None
            deadline = time.monotonic() + 10
            while not client.closed_by_peer and time.monotonic() < deadline:
                time.sleep(0.05)
            assert client.closed_by_peer
    half = _frame_bytes(frame, 6.0)
    with socket.create_connection((host, port), timeout=5) as raw:
        raw.sendall(half[:len(half) // 2])
    service.igtl.body_timeout_s = 0.3
    with RecordingClient(host, port) as stalled:
        stalled.send(half[:p.HEADER_SIZE + 10])
        msg = stalled.wait_for(is_error, timeout=10)
        assert msg is not None and "no data for 0.3 s" in p.parse_string(msg)

    # Still serving: a valid frame gets the right answer.
    with RecordingClient(host, port) as client:
        client.send(_frame_bytes(frame, 7.0))
        ct = client.wait_for(_is("TRANSFORM", "CTToPunctureBase", 7.0), timeout=30)
        assert ct is not None
        _check_against_truth(case, frame, lps_to_ras(p.parse_transform(ct)))
    deadline = time.monotonic() + 5
    rejected = []
    while time.monotonic() < deadline:
        rejected = [r for r in service.store.rows("requests") if r["status"] == "rejected"]
        if any("disconnected in the middle" in (r["detail"] or "") for r in rejected):
            break
        time.sleep(0.05)
    assert len(rejected) >= len(flood) + 5
    assert any("disconnected in the middle" in (r["detail"] or "") for r in rejected)


class _SlowRegistration:
    """Stands in for the registration to make frames arrive faster than they are handled."""

    def __init__(self, seconds):
        self.seconds, self.calls = seconds, 0

    def __call__(self, pixels, spacing, init):
        self.calls += 1
        time.sleep(self.seconds)
        return init, 0.0


@pytest.fixture
def slow_service(case):
    svc = RegistrationService(load_session(case.session), _SlowRegistration(0.4), igtl_port=0,
                              http=False).start()
    yield svc
    svc.stop()


def test_newest_frame_wins_and_drops_are_counted(case, slow_service):
    host, port = slow_service.igtl_address
    frame, n = case.frames[0], 8
    with RecordingClient(host, port) as client:
        client.send(p.pack_transform("FlangeToBase", frame.ib_from_if, 10.0))
        ijk = np.diag([*frame.spacing, 1.0, 1.0])
        client.send(b"".join(p.pack_image("Image", frame.pixels, ijk, 10.0 + 0.001 * k)
                             for k in range(n)))
        last = client.wait_for(_is("TRANSFORM", "CTToPunctureBase", 10.0 + 0.001 * (n - 1)),
                               timeout=30)
        assert last is not None  # the newest frame is always answered
        time.sleep(0.2)
        answered = [m for _, m in client.received if _is("TRANSFORM", "CTToPunctureBase")(m)]
        statuses = client.strings("usnavStatus")
    counters = slow_service.engine.counters
    assert len(answered) <= 3 and counters["dropped"] >= n - 3
    assert len(answered) + counters["dropped"] == n
    assert statuses[-1]["dropped"] == counters["dropped"]
    results = slow_service.store.rows("results")
    assert sorted(r["status"] for r in results).count("dropped") == counters["dropped"]


def test_frames_without_a_pose_close_in_time_are_refused(case, slow_service):
    slow_service.scheduler.wait_s = 0.1
    host, port = slow_service.igtl_address
    frame = case.frames[0]
    ijk = np.diag([*frame.spacing, 1.0, 1.0])
    with RecordingClient(host, port) as client:
        client.send(p.pack_image("Image", frame.pixels, ijk, 20.0))
        first = client.wait_for(_is("STRING", "usnavError"), timeout=10)
        assert "no flange pose (TRANSFORM) received yet" in p.parse_string(first)
        client.send(p.pack_transform("FlangeToBase", frame.ib_from_if, 21.0))
        client.send(p.pack_image("Image", frame.pixels, ijk, 20.0))
        assert client.wait_count(_is("STRING", "usnavError"), 2, timeout=10) == 2
        assert "nearest is 1000 ms away" in client.strings("usnavError")[1]["error"]
    assert slow_service.engine.register_fn.calls == 0


def test_string_commands_and_slicer_convention_poses(case, slow_service):
    slow_service.pose_ras = True  # igtl.pose_coordinates = "ras": poses arrive as F·M·F
    m = case.frames[0].ib_from_if
    slow_service.engine.ib_from_us3d = np.eye(4)
    with RecordingClient(*slow_service.igtl_address) as client:
        client.send(p.pack_transform("FlangeToBase", lps_to_ras(m), 30.0)
                    + p.pack_string("Cmd", "status") + p.pack_string("Cmd", " RESET\n"))
        assert client.wait_count(_is("STRING", "usnavStatus"), 2, timeout=10) == 2
        status, reset = client.strings("usnavStatus")
    assert status["command"] == "status" and status["counters"]["poses"] == 1
    assert reset["command"] == "reset"
    np.testing.assert_allclose(slow_service.engine.ib_from_us3d, slow_service.session.ib_from_us3d)
    row = next(r for r in slow_service.store.rows("requests") if r["kind"] == "TRANSFORM")
    np.testing.assert_allclose(json.loads(row["detail"])["ib_from_if"], m, atol=1e-3)
