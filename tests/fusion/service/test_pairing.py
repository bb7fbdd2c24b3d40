"""Pairing frames with flange poses per source, robust to clock steps; doubtful results (issue 19).

Driven through the engine and the scheduler directly with a stand-in
registration, except one HTTP round trip (the 422 "doubtful" answer and
``POST /reset``) and one run of the real registration on the simulated case.
"""

import http.client
import json
import queue
import re
import uuid

import numpy as np
import pytest
import SimpleITK as sitk

from calib import transforms as tf
from fusion.phantoms.service_case import SMALL_SEARCH, cached_service_case
from fusion.service import RegistrationService
from fusion.service import protocol as p
from fusion.service.engine import Engine, Frame, FrameScheduler, Pose
from fusion.service.pairing import PoseBuffer
from fusion.service.registration import SliceRegistration
from fusion.service.session import create_session, load_session
from fusion.service.store import Store

SIZE, SPACING = (40, 30), (0.5, 0.5)
PIXELS = np.zeros((30, 40), np.float32)
TINY_SEARCH = {"preset": "tiny", "labels": 3, "shrink": 0.2, "device": "cpu",
               "levels": [{"factor": 1, "rotation_radius": 0.02, "translation_radius": 0.5,
                           "max_iterations": 0, "pixels": 100, "refine_iterations": 2}]}
FLANGE = tf.transform_from_euler([0.3, -0.2, 1.2, 400.0, 150.0, 250.0])


def _session(tmp_path, rng, **settings):
    image = sitk.GetImageFromArray(rng.random((12, 16, 20)).astype(np.float32))
    transforms = [tf.transform_from_euler(np.r_[rng.uniform(-0.5, 0.5, 3),
                                                rng.uniform(-90, 90, 3)]) for _ in range(4)]
    path = create_session(tmp_path / "s", image, *transforms, [1.0, 2.0, 3.0], [4.0, -5.0, 60.0],
                          SIZE, SPACING, settings={"registration": TINY_SEARCH, **settings})
    return load_session(path)


class _StandIn:
    """A registration that finds the warm start itself, at a given cost; records its starts."""

    def __init__(self, cost=100.0):
        self.cost, self.inits = cost, []

    def __call__(self, pixels, spacing, init):
        self.inits.append(init)
        cost = self.cost(len(self.inits) - 1) if callable(self.cost) else self.cost
        return init, cost


def _moved(k, mm=2.0, deg=1.0):
    """The flange after ``k`` steps of a slow scan: ``mm`` and ``deg`` per step."""
    return FLANGE @ tf.transform_from_euler([0.0, 0.0, np.radians(deg) * k, mm * k, 0.0, 0.0])


def _shifted(m, offset):
    return tf.make_transform(None, offset) @ m


# ---- pairing: the scheduler and its pose buffer ------------------------------------------------


class _Scheduled:
    """An engine and a running scheduler; ``frame()`` submits one frame and waits for its answer."""

    def __init__(self, session, register_fn=None, **kwargs):
        self.store = Store(session.store_path)
        self.engine = Engine(session, self.store, register_fn or _StandIn())
        self.answers = queue.Queue()
        self.scheduler = FrameScheduler(self.engine, lambda out, frame: self.answers.put(out),
                                        max_dt_s=0.05, wait_s=0.05, **kwargs)
        self.scheduler.start()
        self.ids = iter(range(1, 10**6))

    def pose(self, t, client_id=1, device="FlangeToBase", m=FLANGE):
        pose = Pose(next(self.ids), m, t, "sha", client_id, device)
        self.scheduler.submit_pose(pose)
        return pose

    def frame(self, t, client_id=1):
        self.scheduler.submit_frame(Frame(next(self.ids), PIXELS, SPACING, t, "sha", "test",
                                          client_id))
        return self.answers.get(timeout=10)

    def close(self):
        self.scheduler.stop()
        self.store.close()


@pytest.fixture
def scheduled(tmp_path, rng):
    made = []

    def make(register_fn=None, **kwargs):
        folder = tmp_path / f"{len(made)}"
        folder.mkdir()
        made.append(_Scheduled(_session(folder, rng), register_fn, **kwargs))
        return made[-1]

    yield make
    for s in made:
        s.close()


def test_a_clock_stepping_back_resets_its_source_and_pairing_goes_on(scheduled):
    s = scheduled()
    for k in range(600):  # more than the 512 a source keeps
        s.pose(1000.0 + 0.01 * k)
    assert s.frame(1005.99).status == "ok"
    # The sender's clock steps back an hour: its new poses must not be lost behind the old.
    stepped = [s.pose(10.0 + 0.01 * k) for k in range(5)]
    out = s.frame(10.02)
    assert out.status == "ok", out.error
    assert out.pose_request_id == stepped[2].request_id
    assert s.engine.counters["clock_steps"] == 1 and len(s.scheduler.poses) == 5
    # A pose a little out of order (within the clock-step threshold) is only sorted in.
    s.pose(9.5)
    assert len(s.scheduler.poses) == 6 and s.engine.counters["clock_steps"] == 1


def test_clocks_of_two_connections_do_not_hide_each_others_poses(scheduled):
    s = scheduled()
    for k in range(600):  # connection 2's clock is a day ahead of connection 1's
        s.pose(1000.0 + 0.01 * k, client_id=1)
        s.pose(87400.0 + 0.01 * k, client_id=2)
    first, second = s.frame(1003.0, client_id=1), s.frame(87403.0, client_id=2)
    assert first.status == "ok" and second.status == "ok", (first.error, second.error)
    requests = {r.pose_request_id for r in (first, second)}
    assert len(requests) == 2


def test_a_lone_image_on_another_connection_is_not_paired_with_its_pose(scheduled):
    register = _StandIn()
    s = scheduled(register)
    s.pose(5.0, client_id=1)
    out = s.frame(5.0, client_id=2)
    assert out.status == "error"
    assert "no flange pose (TRANSFORM) received yet on this frame's connection" in out.error
    assert "pairing.across_connections is false" in out.error and register.inits == []
    # Allowed by pairing.across_connections: then the nearest in time among all sources.
    shared = scheduled(across_connections=True)
    shared.pose(5.00, client_id=1)
    nearer = shared.pose(5.03, client_id=3, device="Other")
    out = shared.frame(5.02, client_id=2)
    assert out.status == "ok" and out.pose_request_id == nearer.request_id


def test_a_source_inventing_device_names_cannot_push_out_the_robots_poses():
    buf = PoseBuffer(max_devices=4, max_sources=6)
    buf.add(Pose(1, FLANGE, 10.0, "a", 1, "FlangeToBase"))
    for k in range(100):
        buf.add(Pose(2 + k, FLANGE, 10.0, "b", 2, f"junk{k}"))
    with buf.cond:
        pose, _ = buf.nearest(10.0, client_id=1)
    assert pose is not None and pose.request_id == 1
    assert len(buf) == 5  # the robot's pose and the 4 newest junk devices


def test_reset_clears_the_pose_buffers_and_the_consistency_references(tmp_path, rng):
    service = RegistrationService(_session(tmp_path, rng), _StandIn(), igtl_port=0, http=False)
    sent = []
    service.igtl.send = lambda client_id, data: sent.append(data) or True

    class Client:
        id, name = 7, "127.0.0.1:5000"

    try:
        client = Client()
        frame = Frame(0, PIXELS, SPACING, 1.0, "sha", "t")
        pid = service.store.add_request(service.session.checksum, "t", "TRANSFORM", "accepted")
        for message in p.FrameDecoder().feed(p.pack_transform("FlangeToBase", FLANGE, 1.0)):
            service.on_message(client, message)
        assert len(service.scheduler.poses) == 1
        service.engine.register(frame, Pose(pid, FLANGE, 1.0, "sha"))
        jump = Pose(pid, _shifted(FLANGE, [40.0, 0, 0]), 1.1, "sha")
        assert service.engine.register(frame, jump).status == "doubtful"
        for message in p.FrameDecoder().feed(p.pack_string("Cmd", "reset")):
            service.on_message(client, message)
        answer = json.loads(p.parse_string(p.FrameDecoder().feed(sent[-1])[0]))
        assert answer == {"status": "ok", "command": "reset"}
        assert len(service.scheduler.poses) == 0
        # After the reset the jumped pose is not compared with the one before.
        assert service.engine.register(frame, jump).status == "ok"
    finally:
        service.stop()


# ---- doubtful results: the engine --------------------------------------------------------------


@pytest.fixture
def engine(tmp_path, rng):
    session = _session(tmp_path, rng)
    store = Store(session.store_path)
    register = _StandIn(lambda k: 100.0 + 3.0 * np.sin(k))
    yield Engine(session, store, register), register
    store.close()


def _run(engine, poses, times):
    outs = []
    for k, (m, t) in enumerate(zip(poses, times, strict=True)):
        frame = Frame(100 + k, PIXELS, SPACING, t, "sha", "test")
        outs.append(engine.register(frame, Pose(200 + k, m, t, "sha")))
    return outs


def test_a_normal_stream_is_ok(engine):
    eng, _ = engine
    outs = _run(eng, [_moved(k) for k in range(30)], [0.1 * k for k in range(30)])
    assert [o.status for o in outs] == ["ok"] * 30 and all(o.doubts == [] for o in outs)
    assert eng.counters["doubtful"] == 0 and eng.counters["registered"] == 30


def test_a_flange_pose_40_mm_off_is_doubtful_and_never_the_warm_start(engine):
    eng, register = engine
    poses = [_moved(k) for k in range(8)]
    poses[5] = _shifted(poses[5], [0.0, 40.0, 0.0])
    outs = _run(eng, poses, [0.1 * k for k in range(8)])
    assert [o.status for o in outs] == ["ok"] * 5 + ["doubtful", "ok", "ok"]
    assert len(outs[5].doubts) == 1
    assert re.fullmatch(r"flange pose moved 4\d\.\d mm in 100 ms since the last accepted "
                        r"pose \(at most 15\.0 mm\)", outs[5].doubts[0]), outs[5].doubts
    assert outs[5].target_pb is not None  # the candidate is kept to be looked at
    # Frame 6 starts from frame 4's result, not from the doubtful one.
    np.testing.assert_allclose(register.inits[6], tf.invert(poses[6] @ eng.session.if_from_us2d)
                               @ poses[4] @ eng.session.if_from_us2d @ register.inits[4],
                               atol=1e-9)
    assert eng.last.request_id == 107
    stats = eng.stats()
    assert stats["counters"]["doubtful"] == 1 and stats["counters"]["registered"] == 8
    assert stats["last_doubtful"]["status"] == "doubtful"
    assert stats["last_doubtful"]["doubts"] == outs[5].doubts
    rows = eng.store.rows("results")
    assert [r["status"] for r in rows] == [o.status for o in outs]
    assert rows[5]["error"] == outs[5].doubts[0] and rows[5]["pb_from_ct"] is not None
    assert eng.store.counts(eng.session.checksum)["results"] == {"ok": 7, "doubtful": 1}


def test_a_rotation_jump_is_doubtful_and_the_allowance_grows_with_time(engine):
    eng, _ = engine
    turned = FLANGE @ tf.transform_from_euler([0.0, np.radians(20.0), 0.0, 0.0, 0.0, 0.0])
    outs = _run(eng, [FLANGE, turned, _shifted(FLANGE, [40.0, 0, 0])], [0.0, 0.1, 0.15])
    assert [o.status for o in outs] == ["ok", "doubtful", "doubtful"]
    assert "moved 20.0 deg in 100 ms" in outs[1].doubts[0]
    assert "moved 40.0 mm in 150 ms" in outs[2].doubts[0]
    # The same 40 mm half a second after the last accepted pose: 75 mm allowed.
    later = _run(eng, [_shifted(FLANGE, [40.0, 0, 0])], [0.5])[0]
    assert later.status == "ok"


def test_a_similarity_much_worse_than_recent_good_ones_is_doubtful(tmp_path, rng):
    session = _session(tmp_path, rng)
    costs = [100.0, 103.0, 98.0, 101.0, 160.0, 102.0, 140.0]
    store = Store(session.store_path)
    try:
        eng = Engine(session, store, _StandIn(lambda k: costs[k]))
        outs = _run(eng, [FLANGE] * 7, [0.1 * k for k in range(7)])
        assert [o.status for o in outs] == ["ok"] * 4 + ["doubtful", "ok", "ok"]
        assert outs[4].doubts == ["similarity cost 160 is 1.59× the median 100.5 of the last 4 "
                                  "accepted results (at most 1.5×)"]
        # The doubtful cost did not enter the history: 140 is 1.39× the median of 5 good ones.
        assert eng.last.similarity == 140.0
    finally:
        store.close()


def test_a_restart_resumes_from_the_last_ok_result_not_a_doubtful_one(tmp_path, rng):
    session = _session(tmp_path, rng)
    store = Store(session.store_path)
    eng = Engine(session, store, _StandIn())
    outs = _run(eng, [FLANGE, _shifted(FLANGE, [0, 0, 30.0])], [0.0, 0.05])
    assert [o.status for o in outs] == ["ok", "doubtful"]
    store.close()
    store = Store(session.store_path)
    try:
        again = Engine(session, store, _StandIn())
        assert again.resumed_from == 100
        np.testing.assert_allclose(again.ib_from_us3d, eng.ib_from_us3d, atol=1e-9)
    finally:
        store.close()


def test_consistency_settings_are_checked_and_null_turns_a_rule_off(tmp_path, rng):
    for d in "abcdef":
        (tmp_path / d).mkdir()
    with pytest.raises(ValueError, match="consistency.max_pose_step_mm: expected a positive"):
        _session(tmp_path / "a", rng, consistency={"max_pose_step_mm": -1})
    with pytest.raises(ValueError, match="consistency.max_similarity_ratio: expected a number "
                                         ">= 1"):
        _session(tmp_path / "b", rng, consistency={"max_similarity_ratio": 0.5})
    with pytest.raises(ValueError, match="consistency.similarity_history: expected a positive "
                                         "integer"):
        _session(tmp_path / "c", rng, consistency={"similarity_history": 2.5})
    with pytest.raises(ValueError, match="pairing.across_connections: expected true or false"):
        _session(tmp_path / "d", rng, pairing={"across_connections": "yes"})
    with pytest.raises(ValueError, match="unknown key consistency.max_step"):
        _session(tmp_path / "e", rng, consistency={"max_step": 1})
    session = _session(tmp_path / "f", rng, consistency={"max_pose_step_mm": None})
    assert session.settings["pairing"]["across_connections"] is False
    assert session.settings["pairing"]["clock_step_s"] == 1.0
    store = Store(session.store_path)
    try:
        outs = _run(Engine(session, store, _StandIn()), [FLANGE, _shifted(FLANGE, [90.0, 0, 0])],
                    [0.0, 0.1])
        assert [o.status for o in outs] == ["ok", "ok"]
    finally:
        store.close()


# ---- doubtful results: what the service answers -----------------------------------------------


def _messages(data: bytes) -> list:
    return [(m.header.message_type, m.header.device_name, m) for m in p.FrameDecoder().feed(data)]


def test_a_doubtful_result_is_answered_by_a_status_string_without_transforms(tmp_path, rng):
    service = RegistrationService(_session(tmp_path, rng), _StandIn(), igtl_port=0, http=False)
    try:
        frame = Frame(1, PIXELS, SPACING, 0.0, "sha", "t")
        good = service.engine.register(frame, Pose(2, FLANGE, 0.0, "sha"))
        bad = service.engine.register(frame, Pose(3, _shifted(FLANGE, [40.0, 0, 0]), 0.1, "sha"))
        kinds = [(t, d) for t, d, _ in _messages(service._messages(good, frame))]
        assert ("TRANSFORM", "CTToPunctureBase") in kinds and kinds[-1] == ("STRING",
                                                                           "usnavStatus")
        sent = _messages(service._messages(bad, frame))
        assert [(t, d) for t, d, _ in sent] == [("STRING", "usnavStatus")]
        doc = json.loads(p.parse_string(sent[0][2]))
        assert doc["status"] == "doubtful" and doc["request_id"] == 1
        assert doc["doubts"] == bad.doubts and len(doc["target_pb"]) == 3
        assert service.status()["counters"]["doubtful"] == 1
        assert service.status()["store"]["results"] == {"ok": 1, "doubtful": 1}
    finally:
        service.stop()


def _post(svc, path, body=b"", ctype=None):
    conn = http.client.HTTPConnection(*svc.http_address, timeout=30)
    try:
        headers = {"Authorization": f"Bearer {svc.session.token}"}
        if ctype:
            headers["Content-Type"] = ctype
        conn.request("POST", path, body=body, headers=headers)
        resp = conn.getresponse()
        return resp.status, json.loads(resp.read())
    finally:
        conn.close()


def _upload(svc, tmp_path, ib_from_if, timestamp):
    image = sitk.GetImageFromArray(PIXELS)
    image.SetSpacing(SPACING)
    sitk.WriteImage(image, str(tmp_path / "frame.mha"))
    boundary = uuid.uuid4().hex
    parts = [(b'name="image"; filename="frame.mha"', (tmp_path / "frame.mha").read_bytes()),
             (b'name="pose"', json.dumps({"ib_from_if": ib_from_if.tolist()}).encode()),
             (b'name="timestamp"', str(timestamp).encode())]
    body = b"".join(b"--" + boundary.encode() + b"\r\nContent-Disposition: form-data; " + d
                    + b"\r\n\r\n" + v + b"\r\n" for d, v in parts)
    body += b"--" + boundary.encode() + b"--\r\n"
    return _post(svc, "/register", body, f"multipart/form-data; boundary={boundary}")


def test_http_answers_doubtful_with_422_and_reset_forgets(tmp_path, rng):
    svc = RegistrationService(_session(tmp_path, rng), _StandIn(), igtl_port=0,
                              http_port=0).start()
    try:
        assert _upload(svc, tmp_path, FLANGE, 7.0)[0] == 200
        code, doc = _upload(svc, tmp_path, _shifted(FLANGE, [0, 0, 40.0]), 7.1)
        assert code == 422 and doc["status"] == "doubtful" and "slicer" not in doc
        assert doc["doubts"][0].startswith("flange pose moved 40.0 mm in 100 ms")
        assert _post(svc, "/reset") == (200, {"status": "ok", "command": "reset"})
        assert _upload(svc, tmp_path, _shifted(FLANGE, [0, 0, 40.0]), 7.2)[0] == 200
    finally:
        svc.stop()


# ---- the issue's case with the real registration ---------------------------------------------


def test_real_registration_a_wrong_pose_is_doubtful_and_the_next_frames_stay_right(
        tmp_path_factory, tmp_path):
    # One probe view followed through the breathing at 10 Hz; frame 4's flange pose is 40 mm off.
    case = cached_service_case(tmp_path_factory.getbasetemp() / "usnav-pairing-cases",
                               tmp_path / "session", seed=3, size="small", poses=1, n_frames=8,
                               rate_hz=10.0, phantom_plan=False,
                               settings={"registration": SMALL_SEARCH})
    session = load_session(case.session)
    register = SliceRegistration(session.volume, session.settings["registration"], session.fan)
    store = Store(session.store_path)
    try:
        for spacing_s in (0.1, 1.0):  # (a) sees the jump at 10 Hz; (b) at 1 Hz, where (a) allows it
            eng = Engine(session, store, register)
            eng.reset()
            outs = []
            for k, f in enumerate(case.frames):
                pose = _shifted(f.ib_from_if, [40.0, 0, 0]) if k == 4 else f.ib_from_if
                t = spacing_s * k
                outs.append(eng.register(Frame(k, f.pixels, f.spacing, t, "s", "t"),
                                         Pose(k, pose, t, "s")))
            assert [o.status for o in outs] == ["ok"] * 4 + ["doubtful"] + ["ok"] * 3, \
                [o.doubts for o in outs]
            assert any(d.startswith("similarity cost") for d in outs[4].doubts)
            for o, f in zip(outs, case.frames, strict=True):
                if o.status == "ok":
                    assert np.linalg.norm(o.target_pb - f.target_pb) < 2.5
            assert np.linalg.norm(outs[4].target_pb - case.frames[4].target_pb) > 5.0
    finally:
        store.close()
