"""Frames from PlusServer (issue 20): a replaying server on loopback, restarts, no frame twice.

The stand-in PlusServer (:class:`fusion.phantoms.plus_replay.PlusReplayServer`)
replays the simulated case at 10 Hz as PlusServer streams (IMAGE
``Image_Reference`` then TRANSFORMs ``ProbeToReference`` and
``StylusToReference``); the service connects to it as a client, answers to
a listening client (3D Slicer's place), reconnects when the replay goes away
and processes each frame once although the replay sends some again.
"""

import time

import numpy as np
import pytest
import SimpleITK as sitk

from calib import transforms as tf
from calib.io import read_sequence
from calib.io.plus_config import load_image_to_probe
from calib.io.transform_files import lps_to_ras
from fusion.phantoms.plus_replay import (
    PlusReplayServer,
    ReplayFrame,
    frames_from_case,
    frames_from_sequence,
)
from fusion.phantoms.service_case import (
    CALIBRATIONS,
    CONSISTENCY_OFF,
    SMALL_SEARCH,
    cached_service_case,
)
from fusion.service import RegistrationService, create_session, load_session
from fusion.service import protocol as p
from fusion.service.client import RecordingClient
from fusion.service.plus_client import make_plus_clients, parse_plus_address
from fusion.service.store import matrix_from_text

CASE = dict(seed=3, size="small", poses=3, n_frames=30, rate_hz=10.0, phantom_plan=False,
            settings={"registration": SMALL_SEARCH, **CONSISTENCY_OFF})
TARGET_TOL_MM = 2.5  # as tests/fusion/service/test_igtl.py: the small search is ~1 mm here
POSE = "ProbeToReference"


def _registration(pixels, spacing, init):
    return init, 0.0  # stands in for the MRF search: the answer is the prior


def _is(kind, device):
    return lambda m: m.header.message_type == kind and m.header.device_name == device


def _settle(svc, n_frames, timeout=60.0):
    """Wait until every accepted frame has an outcome and the worker is idle."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        c = svc.engine.counters
        if (c["frames"] >= n_frames and not svc.scheduler.busy
                and c["registered"] + c["errors"] + c["dropped"] >= c["frames"]):
            return
        time.sleep(0.1)
    pytest.fail(f"the service did not finish {n_frames} frames: {svc.engine.counters}")


def _accepted(requests, kind):
    return [r for r in requests if r["kind"] == kind and r["status"] == "accepted"]


@pytest.fixture
def case(tmp_path_factory, tmp_path):
    return cached_service_case(tmp_path_factory.getbasetemp() / "usnav-service-cases",
                               tmp_path / "session", **CASE)


def test_frames_from_a_restarting_plusserver_are_answered_once_each(case):
    frames = frames_from_case(case, CALIBRATIONS["if_from_us2d"], POSE)
    replay = PlusReplayServer(frames, rate_hz=10.0)
    replay.start()
    svc = RegistrationService(load_session(case.session), igtl_port=0, http=False,
                              plus=["{}:{}".format(*replay.address)],
                              plus_image_device="Image_Reference", plus_pose_device=POSE)
    svc.start()
    slicer = RecordingClient(*svc.igtl_address)  # listens, as 3D Slicer does
    plus = svc.plus[0]
    n, resend = len(frames), 3
    try:
        assert plus.wait_connected(1, timeout=10)
        for k, at in enumerate((10, 20)):  # PlusServer goes away twice and comes back
            assert replay.wait_sent(at + k * resend, timeout=30)
            replay.restart(down_s=0.4, resend=resend)
            assert plus.wait_connected(k + 2, timeout=15), plus.status()
        assert replay.wait_done(timeout=30)
        _settle(svc, n)
        time.sleep(0.3)  # the last answers' bytes
        requests, results = svc.store.rows("requests"), svc.store.rows("results")
    finally:
        slicer.close()
        replay.stop()
        svc.stop()

    assert sorted(set(replay.sent)) == list(range(n))
    assert len(replay.sent) == n + 2 * resend  # the replay did send some frames twice
    status = plus.status()
    assert status["connections"] == 3
    assert status["duplicates"] == 2 * resend * 2  # IMAGE + pose of each frame sent again
    assert status["ignored"] == n + 2 * resend  # StylusToReference is not the flange pose
    # Each distinct frame is one IMAGE request, paired with a pose of the same source.
    images = _accepted(requests, "IMAGE")
    by_ts = {round(replay.timestamp(i), 3): i for i in range(n)}
    assert sorted(round(r["timestamp"], 3) for r in images) == sorted(by_ts)
    assert len(_accepted(requests, "TRANSFORM")) == n
    assert {r["source"] for r in images} == {f"igtl:plus:{replay.host}:{replay.port}"}
    assert len(results) == n and {r["status"] for r in results} <= {"ok", "dropped"}
    # The answers went to the listening client and match the simulation's truth.
    answers = [m for _, m in slicer.received if _is("TRANSFORM", "CTToPunctureBase")(m)]
    assert len(answers) == sum(r["status"] == "ok" for r in results) >= n // 3
    for msg in answers:
        frame = case.frames[by_ts[round(msg.header.timestamp, 3)]]
        pb_from_ct = lps_to_ras(p.parse_transform(msg))
        target = tf.apply(pb_from_ct, case.target_ct)[0]
        assert np.linalg.norm(target - frame.target_pb) < TARGET_TOL_MM
    echo = [m for _, m in slicer.received if _is("IMAGE", "usnavImage")(m)][-1]
    assert p.parse_image(echo).scalar_type == "uint8"


def _tiny_session(folder, size, spacing):
    rng = np.random.default_rng(5)
    volume = sitk.GetImageFromArray(rng.random((10, 12, 14)).astype(np.float32))

    def rigid():
        return tf.transform_from_euler(np.r_[rng.uniform(-0.5, 0.5, 3), rng.uniform(-9, 9, 3)])
    return create_session(folder, volume, rigid(), rigid(), rigid(), rigid(), [1.0, 2.0, 3.0],
                          [4.0, -5.0, 60.0], size, spacing, settings=CONSISTENCY_OFF)


def test_each_plus_source_pairs_its_frames_with_its_own_poses(tmp_path):
    rng = np.random.default_rng(2)
    size, spacing = (40, 30), (0.5, 0.5)
    scale = np.diag([*spacing, 1.0, 1.0])
    replays = []
    for _ in range(2):  # two sources, same clock and timestamps, different poses
        frames = [ReplayFrame(rng.integers(0, 255, (30, 40), dtype=np.uint8), scale, 0.1 * k,
                              {POSE: tf.transform_from_euler(np.r_[rng.uniform(-1, 1, 3),
                                                                   rng.uniform(-50, 50, 3)])})
                  for k in range(8)]
        replays.append(PlusReplayServer(frames, rate_hz=20.0, time_offset=5000.0))
    for r in replays:
        r.start()
    svc = RegistrationService(load_session(_tiny_session(tmp_path / "s", size, spacing)),
                              _registration, igtl_port=0, http=False,
                              plus=["{}:{}".format(*r.address) for r in replays],
                              plus_pose_device=POSE).start()
    try:
        assert all(r.wait_done(timeout=20) for r in replays)
        _settle(svc, 16)
        requests = {r["id"]: r for r in svc.store.rows("requests")}
        ok = [r for r in svc.store.rows("results") if r["status"] == "ok"]
    finally:
        for r in replays:
            r.stop()
        svc.stop()
    assert [c.id for c in svc.plus] == [-1, -2]
    assert len(ok) >= 12
    for result in ok:
        image, pose = requests[result["request_id"]], requests[result["pose_request_id"]]
        assert image["source"] == pose["source"]
        k = next(i for i, c in enumerate(svc.plus) if image["source"].endswith(c.address))
        frame = round((image["timestamp"] - 5000.0) * 10)
        sent = replays[k].frames[frame].transforms[POSE]
        np.testing.assert_allclose(matrix_from_text(result["ib_from_if"]), sent, atol=1e-4)


def test_a_plus_recording_streams_like_plusserver(tmp_path, shared_data):
    folder = shared_data / "plus-bone-l14"
    seq = read_sequence(folder / "BoneUltrasound_L14.igs.mha")
    image_to_probe = load_image_to_probe(folder / "BoneUltrasound_L14_config.xml")
    frames = frames_from_sequence(seq, image_to_probe)
    assert set(frames[0].transforms) == {"ProbeToReference", "StylusToReference"}
    spacing = np.linalg.norm(frames[0].image_to_reference[:3, :2], axis=0)
    rows, cols = seq.frames.shape[1:]
    session = _tiny_session(tmp_path / "s", (cols, rows), spacing.tolist())
    replay = PlusReplayServer(frames, rate_hz=None)  # the recording's own pace, ~12 Hz
    replay.start()
    svc = RegistrationService(load_session(session), _registration, igtl_port=0, http=False,
                              plus=["{}:{}".format(*replay.address)], plus_pose_device=POSE)
    svc.start()
    slicer = RecordingClient(*svc.igtl_address)
    try:
        assert replay.wait_done(timeout=30)
        _settle(svc, len(frames))
        time.sleep(0.3)
        requests, results = svc.store.rows("requests"), svc.store.rows("results")
    finally:
        slicer.close()
        replay.stop()
        svc.stop()
    assert len(_accepted(requests, "IMAGE")) == len(frames) == 21
    assert {r["status"] for r in results} <= {"ok", "dropped"}
    assert sum(r["status"] == "ok" for r in results) >= 15
    assert svc.plus[0].status()["ignored"] == len(frames)  # StylusToReference
    echo = [m for _, m in slicer.received if _is("IMAGE", "usnavImage")(m)][-1]
    placed = p.parse_image(echo)
    assert placed.scalar_type == "uint8"
    assert echo.body[5] == 1  # the IMAGE header's coordinate field: RAS
    k = {round(replay.timestamp(i), 3): i for i in range(len(frames))}[
        round(echo.header.timestamp, 3)]
    np.testing.assert_array_equal(placed.raw_pixels, seq.frames[k])


def test_plus_addresses_and_devices_are_checked():
    assert parse_plus_address("127.0.0.1:18944") == ("127.0.0.1", 18944)
    assert parse_plus_address("[::1]:18944") == ("::1", 18944)
    for bad in ("127.0.0.1", "host:0", ":18944", "host:port"):
        with pytest.raises(ValueError, match="--plus: expected HOST:PORT"):
            parse_plus_address(bad)
    settings = {"pairing": {"image_device": "", "pose_device": ""},
                "igtl": {"max_body_bytes": 1 << 20, "idle_timeout_s": 30.0,
                         "body_timeout_s": 5.0}}
    with pytest.raises(ValueError, match="--plus-pose"):
        make_plus_clients(None, ["127.0.0.1:18944"], settings)
    with pytest.raises(ValueError, match="given twice"):
        make_plus_clients(None, ["127.0.0.1:1", "127.0.0.1:1"], settings, pose_device=POSE)
    clients = make_plus_clients(None, ["127.0.0.1:1", ("localhost", 2)], settings,
                                pose_device=POSE)
    assert [(c.id, c.address) for c in clients] == [(-1, "127.0.0.1:1"), (-2, "localhost:2")]


def test_usnav_serve_plus_takes_frames_from_plusserver(tmp_path, capsys):
    from fusion.bench.service_process import start_service
    from fusion.cli.service import main

    folder = _tiny_session(tmp_path / "s", (40, 30), (0.5, 0.5))
    assert main(["--session", str(folder), "--plus", "nowhere"]) == 1
    assert "--plus: expected HOST:PORT" in capsys.readouterr().err
    assert main(["--session", str(folder), "--plus", "127.0.0.1:9"]) == 1
    assert "--plus-pose" in capsys.readouterr().err

    scale = np.diag([0.5, 0.5, 1.0, 1.0])
    rng = np.random.default_rng(4)
    frames = [ReplayFrame(rng.integers(0, 255, (30, 40), dtype=np.uint8), scale, 0.1 * k,
                          {POSE: tf.make_transform(None, [k, 0.0, 0.0])}) for k in range(6)]
    replay = PlusReplayServer(frames, rate_hz=10.0)
    replay.start()
    address = "{}:{}".format(*replay.address)
    proc, hello = start_service(folder, extra=("--no-http", "--plus", address,
                                               "--plus-pose", POSE))
    try:
        assert hello["plus"] == [address]
        assert replay.wait_done(timeout=30)
        time.sleep(1.0)
    finally:
        proc.terminate()
        proc.wait(30)
        replay.stop()
    from fusion.service.store import Store

    store = Store(folder / "store.sqlite")
    try:
        images = _accepted(store.rows("requests"), "IMAGE")
    finally:
        store.close()
    assert len(images) == len(frames)


def test_a_listen_only_client_keeps_getting_answers_past_the_idle_timeout(tmp_path):
    # With PlusServer feeding the frames, 3D Slicer only listens: it completes no message
    # of its own, yet must not be closed as idle while answers reach it.
    session = load_session(_tiny_session(tmp_path / "s", (40, 30), (0.5, 0.5)))
    session.settings["igtl"]["idle_timeout_s"] = 0.5
    rng = np.random.default_rng(6)
    frames = [ReplayFrame(rng.integers(0, 255, (30, 40), dtype=np.uint8),
                          np.diag([0.5, 0.5, 1.0, 1.0]), 0.1 * k,
                          {POSE: tf.make_transform(None, [k, 0.0, 0.0])}) for k in range(20)]
    replay = PlusReplayServer(frames, rate_hz=10.0)
    replay.start()
    svc = RegistrationService(session, _registration, igtl_port=0, http=False,
                              plus=["{}:{}".format(*replay.address)], plus_pose_device=POSE)
    svc.start()
    slicer = RecordingClient(*svc.igtl_address)
    try:
        assert replay.wait_done(timeout=20)
        _settle(svc, len(frames))
        registered = svc.engine.counters["registered"]
        # the last answers may still be on their way on a loaded machine
        got = slicer.wait_count(_is("TRANSFORM", "CTToPunctureBase"), registered, timeout=10)
        assert not slicer.closed_by_peer
        assert got == registered >= 15
    finally:
        slicer.close()
        replay.stop()
        svc.stop()
