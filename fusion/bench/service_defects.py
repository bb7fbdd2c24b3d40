"""The defect cases of the fault suite: each attack of issue 19, and how the service must end it.

Every case builds its own session copy (:class:`fusion.bench.service_faults.Context`),
attacks the service or the command line as the first attack did, and returns
one row (:func:`fusion.bench.service_faults._row`): what was done, what must
happen, what happened.
"""

from __future__ import annotations

import http.client
import json
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

from fusion.bench.service_faults import Context, _answer, _frame_bytes, _is, _row

__all__ = ["CASES"]

ROOT = Path(__file__).resolve().parents[2]


# ------------------------------------------------------------------ HTTP helpers


def _request(address, method: str, path: str, body=None, headers=None, token=None):
    conn = http.client.HTTPConnection(*address, timeout=60)
    try:
        hdrs = dict(headers or {})
        if token is not None:
            hdrs["Authorization"] = f"Bearer {token}"
        conn.request(method, path, body=body, headers=hdrs)
        resp = conn.getresponse()
        data = resp.read()
        try:
            doc = json.loads(data) if data else None
        except ValueError:
            doc = {"raw": data[:200].decode("latin-1")}
        return resp.status, doc
    finally:
        conn.close()


def _multipart(fields: dict) -> tuple[str, bytes]:
    boundary = uuid.uuid4().hex
    parts = []
    for name, (filename, data) in fields.items():
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        parts.append(f"--{boundary}\r\nContent-Disposition: {disp}\r\n"
                     "Content-Type: application/octet-stream\r\n\r\n".encode() + data + b"\r\n")
    return f"multipart/form-data; boundary={boundary}", b"".join(parts) + \
        f"--{boundary}--\r\n".encode()


def _upload(svc, image: bytes, pose_text: bytes):
    ctype, body = _multipart({"image": ("frame", image), "pose": ("pose.json", pose_text)})
    return _request(svc.http_address, "POST", "/register", body, {"Content-Type": ctype},
                    svc.session.token)


def _mha(frame, spacing=None, direction=None) -> bytes:
    import SimpleITK as sitk

    image = sitk.GetImageFromArray(frame.pixels)
    image.SetSpacing(spacing or frame.spacing)
    if direction is not None:
        image.SetDirection(direction)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frame.mha"
        sitk.WriteImage(image, str(path))
        return path.read_bytes()


def _service(ctx: Context, settings: dict | None = None, http: bool = True):
    from fusion.service import RegistrationService, load_session

    case = ctx.case(settings)
    svc = RegistrationService(load_session(case.session), igtl_port=0,
                              **({"http_port": 0} if http else {"http": False})).start()
    return case, svc


def _pose(frame) -> bytes:
    return json.dumps({"ib_from_if": frame.ib_from_if.tolist()}).encode()


# ------------------------------------------------------------------ defect 3: file read


def detached_data_file(ctx: Context) -> dict:
    """An upload whose header points at a file of the server (NRRD after 64 KiB, MHA decoy key)."""
    from fusion.service.client import RecordingClient

    case, svc = _service(ctx)
    try:
        frame = case.frames[0]
        cols, rows = frame.pixels.shape[1], frame.pixels.shape[0]
        secret = ctx.scratch / "secret.raw"
        secret.write_bytes(bytes(range(256)) * (cols * rows // 256 + 1))
        nrrd = (f"NRRD0004\ntype: uint8\ndimension: 2\nsizes: {cols} {rows}\n"
                f"spacings: {frame.spacing[0]} {frame.spacing[1]}\nencoding: raw\n")
        mha = (f"ObjectType = Image\nNDims = 2\nBinaryData = True\nBinaryDataByteOrderMSB = "
               f"False\nCompressedData = False\nDimSize = {cols} {rows}\nElementSpacing = "
               f"{frame.spacing[0]} {frame.spacing[1]}\nElementType = MET_UCHAR\n")
        attacks = [(nrrd + "# padding\n" * 7000 + f"data file: {secret}\n\n").encode(),
                   (mha + f"ElementDataFileX = LOCAL\nElementDataFile = {secret}\n").encode()]
        with RecordingClient(*svc.igtl_address) as watcher:
            codes = [_upload(svc, data, _pose(frame))[0] for data in attacks]
            time.sleep(0.3)
            echoed = [m for _, m in watcher.received if m.header.device_name == "usnavImage"]
    finally:
        svc.stop()
    ok = all(400 <= c < 500 for c in codes) and not echoed
    return _row("upload reads a server file", "POST /register with an NRRD 'data file:' after "
                "64 KiB of comments, and an MHA with a decoy ElementDataFileX before the real key",
                "4xx for both, nothing sent as usnavImage",
                f"HTTP {codes}, {len(echoed)} usnavImage sent", ok)


# ------------------------------------------------------------------ defect 6: bomb


_BOMB_CHILD = r"""
import sys, zlib, resource
from fusion.service.http_api import read_upload_image
cols, rows = 60000, 60000
body = zlib.compress(b"\0" * (64 << 20), 9)
header = (f"ObjectType = Image\nNDims = 2\nBinaryData = True\nBinaryDataByteOrderMSB = False\n"
          f"CompressedData = True\nCompressedDataSize = {len(body)}\nDimSize = {cols} {rows}\n"
          f"ElementSpacing = 0.3 0.3\nElementType = MET_UCHAR\nElementDataFile = LOCAL\n").encode()
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
try:
    read_upload_image(header + body, None)
    print("accepted", len(body), 0)
except Exception as exc:
    grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    print("refused", len(body), grown, type(exc).__name__)
"""


def decompression_bomb(ctx: Context) -> dict:
    """A small compressed MHA that declares a 3.6 GB frame and inflates to 64 MB."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", _BOMB_CHILD], capture_output=True, text=True,
                          encoding="utf-8",
                          timeout=120, env=env, check=False)
    words = (done.stdout.strip().split() or ["crashed"]) + ["0", "0"]
    verdict, size, grown_kb = words[0], int(words[1]), int(words[2])
    ok = verdict == "refused" and grown_kb < 32 * 1024
    return _row("decompression bomb", f"a {size / 1e3:.0f} kB compressed MHA declaring 60000 × "
                "60000 pixels", "refused before inflating, peak memory growth < 32 MB",
                f"{verdict}, peak memory +{grown_kb / 1024:.1f} MB", ok)


# ------------------------------------------------------------------ defect 8: deep JSON


def deep_json_pose(ctx: Context) -> dict:
    """A pose nested 100,000 deep in JSON."""
    case, svc = _service(ctx)
    try:
        frame = case.frames[0]
        code, doc = _upload(svc, _mha(frame), b"[" * 100000 + b"]" * 100000)
        healthy = _request(svc.http_address, "GET", "/healthz")[0]
    finally:
        svc.stop()
    error = (doc or {}).get("error", "")
    ok = code == 400 and "pose" in error and healthy == 200
    return _row("deep JSON", "POST /register with a pose nested 100,000 deep",
                "HTTP 400 naming the pose, the service still healthy",
                f"HTTP {code}: {error[:80]}; /healthz {healthy}", ok)


# ------------------------------------------------------------------ defect 11: orientation


def mirrored_image(ctx: Context) -> dict:
    """A frame stored mirrored (direction diag(-1, 1)) and an RGB frame, over HTTP."""
    case, svc = _service(ctx)
    try:
        frame = case.frames[0]
        cols = frame.pixels.shape[1]
        mirrored = type(frame)(**{**frame.__dict__, "pixels": frame.pixels[:, ::-1].copy()})
        data = _mha(mirrored, direction=(-1.0, 0.0, 0.0, 1.0))
        # ITK: with direction diag(-1, 1) pixel column i lies at x = origin - i·sx; the origin
        # puts it where the unmirrored frame's column (cols - 1 - i) is.
        import SimpleITK as sitk

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "m.mha"
            path.write_bytes(data)
            image = sitk.ReadImage(str(path))
            image.SetOrigin(((cols - 1) * frame.spacing[0], 0.0))
            sitk.WriteImage(image, str(path))
            data = path.read_bytes()
        code, doc = _upload(svc, data, _pose(frame))
        err = float("inf")
        if code == 200:
            err = float(np.linalg.norm(np.array(doc["target_pb"]) - frame.target_pb))
        rgb = np.repeat(frame.pixels[..., None], 3, axis=2)
        rgb_image = sitk.GetImageFromArray(rgb, isVector=True)
        rgb_image.SetSpacing(frame.spacing)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "rgb.mha"
            sitk.WriteImage(rgb_image, str(path))
            rgb_code, rgb_doc = _upload(svc, path.read_bytes(), _pose(frame))
    finally:
        svc.stop()
    honoured = code == 200 and err < 2.5
    refused = 400 <= code < 500
    ok = (honoured or refused) and 400 <= rgb_code < 500
    return _row("mirrored or RGB image", "POST /register with a frame stored mirrored "
                "(direction diag(-1, 1)) and with an RGB frame",
                "the mirror honoured (target within 2.5 mm) or refused; RGB refused",
                f"mirrored: HTTP {code}" + (f", target error {err:.2f} mm" if code == 200 else
                                            f" {(doc or {}).get('error', '')[:60]}")
                + f"; RGB: HTTP {rgb_code}", ok)


# ------------------------------------------------------------------ defects 1, 5, 10


def _wait_closed(sock, deadline: float) -> bool:
    sock.settimeout(max(0.01, deadline - time.monotonic()))
    try:
        while sock.recv(65536):
            pass
        return True
    except OSError:
        return False


def _status_answer(client, timeout: float = 10.0):
    from fusion.service import protocol as p

    start = len(client.received)
    client.send(p.pack_string("Cmd", "status"))
    msg = client.wait_for(_is("STRING", "usnavStatus"), timeout=timeout, start=start)
    return None if msg is None else json.loads(p.parse_string(msg))


def idle_connections(ctx: Context) -> dict:
    """max_clients idle connections, then a real client; and a client dripping bytes."""
    import socket

    from fusion.service.client import RecordingClient

    case, svc = _service(ctx, {"igtl": {"idle_timeout_s": 1.0, "body_timeout_s": 1.0,
                                        "max_clients_per_address": 16}}, http=False)
    try:
        host, port = svc.igtl_address
        n = svc.settings["igtl"]["max_clients"]
        idle = [socket.create_connection((host, port), timeout=5) for _ in range(n)]
        deadline = time.monotonic() + 8.0
        closed = sum(_wait_closed(s, deadline) for s in idle)
        for s in idle:
            s.close()
        with RecordingClient(host, port) as client:
            served = _status_answer(client) is not None
        frame = _frame_bytes(case.frames[0], 3.0)
        drip = socket.create_connection((host, port), timeout=5)
        t0, dripped_closed = time.monotonic(), False
        try:
            for byte in frame[:200]:
                drip.send(bytes([byte]))
                time.sleep(0.3)
                if time.monotonic() - t0 > 6.0:
                    break
        except OSError:
            dripped_closed = True
        dripped_closed = dripped_closed or _wait_closed(drip, time.monotonic() + 3.0)
        drip.close()
        dripped_s = time.monotonic() - t0
    finally:
        svc.stop()
    ok = closed == n and served and dripped_closed and dripped_s < 6.0
    return _row("idle connections", f"{n} idle connections (all slots), then a real client; "
                "a client sending one byte every 0.3 s", "the idle ones closed after "
                "igtl.idle_timeout_s, the real client served, the dripping one closed after "
                "igtl.body_timeout_s", f"{closed} of {n} closed, real client "
                f"{'served' if served else 'not served'}, dripping client "
                f"{'closed' if dripped_closed else 'open'} after {dripped_s:.1f} s", ok)


def two_servers(ctx: Context) -> dict:
    """A second server started on a session that is already being served."""
    from fusion.service import RegistrationService, load_session

    case, first = _service(ctx, http=False)
    try:
        try:
            second = RegistrationService(load_session(case.session), igtl_port=0,
                                         http=False).start()
            second.stop()
            outcome = "the second server started"
            ok = False
        except ValueError as exc:
            outcome = f"refused: {' '.join(str(exc).split())[:120]}"
            ok = str(case.session) in str(exc)
    finally:
        first.stop()
    return _row("two servers", "a second RegistrationService on a served session folder",
                "refused with a one-line error naming the session", outcome, ok)


def large_frames(ctx: Context) -> dict:
    """A 1000 × 1000 uint16 frame through the test and benchmark client."""
    import SimpleITK as sitk

    from calib import transforms as tf
    from fusion.service import RegistrationService, create_session
    from fusion.service import protocol as p
    from fusion.service.client import RecordingClient

    rng = np.random.default_rng(3)
    volume = sitk.GetImageFromArray(rng.random((12, 16, 20)).astype(np.float32))
    shape = (1000, 1000)
    session = create_session(ctx.scratch / "large-session", volume, np.eye(4), np.eye(4),
                             np.eye(4), tf.make_transform(None, [0.0, 0.0, 5.0]), [1.0, 2.0, 3.0],
                             [4.0, 5.0, 60.0], shape, (0.05, 0.05),
                             settings={"igtl": {"max_body_bytes": 4 << 20}})
    from fusion.service import load_session

    svc = RegistrationService(load_session(session), lambda px, sp, init: (init, 0.0),
                              igtl_port=0, http=False).start()
    answered = 0
    try:
        pixels = rng.integers(0, 4000, shape, dtype=np.uint16)
        ijk = np.diag([0.05, 0.05, 1.0, 1.0])
        with RecordingClient(*svc.igtl_address) as client:
            for k in range(3):
                ts = 10.0 + k
                client.send(p.pack_transform("FlangeToBase", np.eye(4), ts)
                            + p.pack_image("Image", pixels, ijk, ts))
                answered += client.wait_for(_is("TRANSFORM", "CTToPunctureBase", ts),
                                            timeout=30) is not None
    finally:
        svc.stop()
    return _row("large frames", "three 1000 × 1000 uint16 frames (2 MB each) through "
                "fusion.service.client", "each sent and answered", f"{answered} of 3 answered",
                answered == 3)


def exposed_port_warning(ctx: Context) -> dict:
    """``usnav serve --host 0.0.0.0`` with neither a secret nor an allow-list.

    Another server holds the session, so the command warns, then stops at the
    session lock without binding any address.
    """
    case, holder = _service(ctx, http=False)
    try:
        done = subprocess.run([sys.executable, "-m", "planning.cli", "serve", "--session",
                               str(case.session), "--host", "0.0.0.0", "--port", "0",
                               "--no-http"], capture_output=True, text=True, encoding="utf-8",
                              timeout=120, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                              check=False)
    finally:
        holder.stop()
    warned = "warning" in done.stderr and "anyone on the network" in done.stderr
    first = done.stderr.strip().splitlines()[0][:110] if done.stderr.strip() else "(nothing)"
    return _row("exposed port", "usnav serve --host 0.0.0.0 without igtl.secret or igtl.allow",
                "a warning naming the risk", first, warned)


# ------------------------------------------------------------------ defects 2 and 7


def clock_step(ctx: Context) -> dict:
    """A client's clock steps back 10 s; and two clients whose clocks differ by a day."""
    from fusion.service.client import RecordingClient

    case, svc = _service(ctx, http=False)
    answered = []
    try:
        with RecordingClient(*svc.igtl_address) as client:
            for ts in (100.0, 100.1, 100.2, 90.3, 90.4):  # the clock steps back after 100.2
                client.send(_frame_bytes(case.frames[0], ts))
                pb, status = _answer(client, ts, timeout=30)
                answered.append(status is not None and status.get("status") == "ok")
        with RecordingClient(*svc.igtl_address) as a, RecordingClient(*svc.igtl_address) as b:
            # one after the other: a frame arriving while another is registered would be
            # dropped (newest frame wins), which is not what this case is about
            a.send(_frame_bytes(case.frames[0], 500.0))
            pa, _ = _answer(a, 500.0, timeout=30)
            b.send(_frame_bytes(case.frames[0], 500.0 + 86400.0))
            pb_, _ = _answer(b, 500.0 + 86400.0, timeout=30)
    finally:
        svc.stop()
    ok = all(answered) and pa is not None and pb_ is not None
    return _row("clock step", "poses and frames stamped 100.0, 100.1, 100.2, then 90.3, 90.4; "
                "two clients whose clocks differ by a day", "every frame paired and answered "
                "ok", f"answered ok: {answered}; the two clients: "
                f"{'both answered' if pa is not None and pb_ is not None else 'not answered'}",
                ok)


def wrong_pose(ctx: Context) -> dict:
    """A flange pose 40 mm off in a steady stream; and a lone IMAGE on a second connection."""
    from calib import transforms as tf
    from fusion.service import protocol as p
    from fusion.service.client import RecordingClient

    case, svc = _service(ctx, http=False)
    statuses, errors = [], []
    try:
        frames = [case.frames[0]] * 7  # one probe view, held still as in a breath hold
        with RecordingClient(*svc.igtl_address) as client:
            for k, frame in enumerate(frames):
                ts = 300.0 + k / 10.0
                pose = frame.ib_from_if
                if k == 4:
                    pose = frame.ib_from_if @ tf.make_transform(None, [40.0, 0.0, 0.0])
                client.send(_frame_bytes(frame, ts, ib_from_if=pose))
                status = client.wait_for(_is("STRING", "usnavStatus", ts), timeout=30)
                doc = json.loads(p.parse_string(status)) if status is not None else {}
                statuses.append(doc.get("status"))
                if doc.get("status") == "ok" and doc.get("target_pb") is not None:
                    target = np.array(doc["target_pb"]) * (
                        [-1, -1, 1] if doc.get("coordinates") == "RAS" else [1, 1, 1])
                    errors.append(float(np.linalg.norm(target - frame.target_pb)))
            lone_ts = 400.0
            ijk = np.diag([frames[0].spacing[0], frames[0].spacing[1], 1.0, 1.0])
            with RecordingClient(*svc.igtl_address) as other:
                client.send(p.pack_transform("FlangeToBase", frames[0].ib_from_if, lone_ts))
                time.sleep(0.2)
                other.send(p.pack_image("Image", frames[0].pixels, ijk, lone_ts))
                lone = other.wait_for(_is("STRING", "usnavError", lone_ts), timeout=30)
                lone_ct = other.wait_for(_is("TRANSFORM", "CTToPunctureBase", lone_ts),
                                         timeout=1)
    finally:
        svc.stop()
    after = errors[-2:]
    ok = (statuses[4] == "doubtful" and all(s == "ok" for s in statuses[:4] + statuses[5:])
          and all(e < TARGET_AFTER_MM for e in after) and lone is not None and lone_ct is None)
    return _row("wrong pose", "a steady stream (one probe view at 10 Hz) whose 5th flange pose "
                "is 40 mm off; then an IMAGE on connection B after a TRANSFORM on A",
                f"the 5th answered doubtful, the next ok within {TARGET_AFTER_MM} mm; the lone "
                "image refused, not paired with A's pose",
                f"statuses {statuses}; target errors after it "
                f"{', '.join(f'{e:.2f}' for e in after)} mm; lone image "
                f"{'refused' if lone is not None and lone_ct is None else 'paired'}", ok)


TARGET_AFTER_MM = 2.5


CASES = [clock_step, wrong_pose, idle_connections, two_servers, large_frames,
         exposed_port_warning, detached_data_file, decompression_bomb, deep_json_pose,
         mirrored_image]
