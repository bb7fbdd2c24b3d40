"""The service's HTTP routes: token on all but /healthz, size limits, uploads registered right."""

import http.client
import json
import uuid

import numpy as np
import pytest
import SimpleITK as sitk

from calib import transforms as tf
from calib.io.transform_files import lps_to_ras
from fusion.phantoms.service_case import SMALL_SEARCH, cached_service_case
from fusion.service import RegistrationService, load_session
from fusion.service import protocol as p
from fusion.service.client import RecordingClient

CASE = dict(seed=3, size="small", poses=3, n_frames=4, rate_hz=2.5, phantom_plan=False,
            settings={"registration": SMALL_SEARCH})


@pytest.fixture
def case(request, tmp_path_factory, tmp_path):
    # pytest's cache keeps the simulated case between runs (keyed by the simulators' code).
    cache = getattr(request.config, "cache", None)
    root = (cache.mkdir("usnav-service-cases") if cache is not None
            else tmp_path_factory.getbasetemp() / "usnav-service-cases")
    return cached_service_case(root, tmp_path / "session", **CASE)


@pytest.fixture
def service(case):
    svc = RegistrationService(load_session(case.session), igtl_port=0, http_port=0).start()
    yield svc
    svc.stop()


def _request(svc, method, path, body=None, headers=None, token=None):
    host, port = svc.http_address
    conn = http.client.HTTPConnection(host, port, timeout=60)
    try:
        hdrs = dict(headers or {})
        if token is not None:
            hdrs["Authorization"] = f"Bearer {token}"
        conn.request(method, path, body=body, headers=hdrs)
        resp = conn.getresponse()
        data = resp.read()
        return resp.status, json.loads(data) if data else None, dict(resp.getheaders())
    finally:
        conn.close()


def _multipart(fields):
    boundary = uuid.uuid4().hex
    parts = []
    for name, (filename, data) in fields.items():
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        parts.append(f"--{boundary}\r\nContent-Disposition: {disp}\r\n"
                     "Content-Type: application/octet-stream\r\n\r\n".encode() + data + b"\r\n")
    body = b"".join(parts) + f"--{boundary}--\r\n".encode()
    return f"multipart/form-data; boundary={boundary}", body


def _image_file(frame, tmp_path, suffix, spacing=None):
    image = sitk.GetImageFromArray(frame.pixels)
    image.SetSpacing(spacing or frame.spacing)
    path = tmp_path / f"frame{suffix}"
    sitk.WriteImage(image, str(path))
    return path.read_bytes()


def _register(svc, image_bytes, pose, token, extra=None):
    fields = {"image": ("frame", image_bytes), "pose": ("pose.json", json.dumps(pose).encode())}
    fields.update(extra or {})
    ctype, body = _multipart(fields)
    return _request(svc, "POST", "/register", body, {"Content-Type": ctype}, token)


def test_healthz_is_open_and_every_other_route_needs_the_token(service):
    token = service.session.token
    assert _request(service, "GET", "/healthz")[:2] == (200, {"ok": True, "service": "usnav"})
    status, doc, headers = _request(service, "GET", "/status")
    assert status == 401 and "bearer token" in doc["error"]
    assert headers["WWW-Authenticate"].startswith("Bearer")
    assert _request(service, "GET", "/status", token=token + "x")[0] == 401
    assert _request(service, "POST", "/register", b"x", token="wrong")[0] == 401
    status, doc, _ = _request(service, "GET", "/status", token=token)
    assert status == 200 and doc["session"]["checksum"] == service.session.checksum
    assert doc["counters"]["registered"] == 0 and "p95" in doc["latency_s"]
    assert _request(service, "GET", "/nowhere", token=token)[0] == 404
    assert _request(service, "DELETE", "/status", token=token)[0] == 405
    assert _request(service, "GET", "/register", token=token)[0] == 405


def test_uploaded_frames_are_registered_to_the_truth(case, service, tmp_path):
    token = service.session.token
    host, port = service.igtl_address
    with RecordingClient(host, port) as slicer:  # OpenIGTLink clients see HTTP results too
        for k, suffix in enumerate((".mha", ".nrrd")):
            frame = case.frames[k]
            status, doc, _ = _register(service, _image_file(frame, tmp_path, suffix),
                                       {"ib_from_if": frame.ib_from_if.tolist()}, token,
                                       {"timestamp": (None, b"42.5")})
            assert status == 200, doc
            pb_from_ct = np.array(doc["pb_from_ct"])
            target = np.array(doc["target_pb"])
            assert np.linalg.norm(target - frame.target_pb) < 2.5
            assert tf.rotation_error(pb_from_ct, frame.pb_from_ct) < 0.06
            np.testing.assert_allclose(target, tf.apply(pb_from_ct, case.target_ct)[0])
            np.testing.assert_allclose(doc["slicer"]["CTToPunctureBase"], lps_to_ras(pb_from_ct))
            assert doc["timestamp"] == 42.5
        ct = slicer.wait_for(lambda m: m.header.device_name == "CTToPunctureBase", timeout=10)
        assert ct is not None
        first = json.loads(service.store.rows("results")[0]["pb_from_ct"])
        np.testing.assert_allclose(lps_to_ras(p.parse_transform(ct)), first, atol=2e-3)
    kinds = [r["kind"] for r in service.store.rows("requests")]
    assert kinds == ["HTTP_IMAGE", "HTTP_POSE"] * 2


def test_bad_requests_get_4xx_and_the_service_keeps_serving(case, service, tmp_path):
    token = service.session.token
    frame = case.frames[0]
    mha = _image_file(frame, tmp_path, ".mha")
    pose = {"ib_from_if": frame.ib_from_if.tolist()}

    def code(image=mha, pose_doc=pose, **kw):
        status, doc, _ = _register(service, image, pose_doc, token, **kw)
        return status, doc["error"] if doc and "error" in doc else doc

    outside = mha.replace(b"ElementDataFile = LOCAL", b"ElementDataFile = /etc/passwd")
    detached = b"NRRD0004\ntype: uint8\ndimension: 2\nsizes: 4 4\ndata file: /etc/shadow\n\n"
    cases = [
        (code(image=b"hello world"), 415, "not an NRRD or MHA"),
        (code(image=outside), 400, "separate data file"),
        (code(image=detached), 400, "separate data file"),
        (code(image=mha[:len(mha) // 2]), 400, "cannot read"),
        (code(image=_image_file(frame, tmp_path, ".nrrd", spacing=(0.3, 0.3))), 422,
         "pixel spacing"),
        (code(pose_doc={"ib_from_if": np.diag([2.0, 1.0, 1.0, 1.0]).tolist()}), 400,
         "not a rigid"),
        (code(pose_doc={"something": 1}), 400, "ib_from_if"),
        (code(pose_doc=[[1, 2], [3, 4]]), 400, "4x4"),
    ]
    for (status, error), want_status, needle in cases:
        assert status == want_status and needle in error, (status, error)
    status, doc, _ = _request(service, "POST", "/register", b'{"image": 1}',
                              {"Content-Type": "application/json"}, token)
    assert status == 415
    ctype, body = _multipart({"image": ("f.mha", mha)})
    assert _request(service, "POST", "/register", body, {"Content-Type": ctype}, token)[0] == 400
    # Size limit: refused from the Content-Length, before the body is read.
    service.http.handler.max_request_bytes = 2048
    status, doc, _ = _request(service, "POST", "/register", b"x" * 4096,
                              {"Content-Type": "multipart/form-data; boundary=x"}, token)
    assert status == 413 and "exceeds the limit of 2048" in doc["error"]
    host, port = service.http_address
    conn = http.client.HTTPConnection(host, port, timeout=10)
    conn.putrequest("POST", "/register")
    conn.putheader("Authorization", f"Bearer {token}")
    conn.endheaders()
    assert conn.getresponse().status == 411
    conn.close()
    service.http.handler.max_request_bytes = 32 * 1024 * 1024
    status, doc, _ = _register(service, mha, pose, token)
    assert status == 200 and np.linalg.norm(np.array(doc["target_pb"]) - frame.target_pb) < 2.5
