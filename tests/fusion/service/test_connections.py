"""The service under attack and faults: idle and dripping peers, crowds, allow, secret, lock.

Loopback only, a small synthetic session and a stand-in registration, so each
test takes a second or two.
"""

import http.client
import json
import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import SimpleITK as sitk

from calib import transforms as tf
from fusion.service import RegistrationService, load_session
from fusion.service import protocol as p
from fusion.service.client import RecordingClient
from fusion.service.lock import LOCK_NAME
from fusion.service.session import DEFAULT_SETTINGS, check_settings, create_session, merge_settings
from fusion.service.store import Store
from planning import cli

SEARCH = {"preset": "tiny", "labels": 3, "shrink": 0.2, "device": "cpu",
          "levels": [{"factor": 1, "rotation_radius": 0.02, "translation_radius": 0.5,
                      "max_iterations": 0, "pixels": 100, "refine_iterations": 2}]}
SECRET = "correct-horse-battery-staple"


def _registration(pixels, spacing, init):
    return init, 0.0  # stands in for the MRF search: the answer is the prior


def _make_session(folder, size=(40, 30), spacing=(0.5, 0.5)):
    rng = np.random.default_rng(7)
    volume = sitk.GetImageFromArray(rng.random((12, 16, 20)).astype(np.float32))
    volume.SetSpacing((0.7, 0.6, 1.3))

    def rigid():
        return tf.transform_from_euler(np.r_[rng.uniform(-0.5, 0.5, 3), rng.uniform(-9, 9, 3)])
    return create_session(folder, volume, rigid(), rigid(), rigid(), rigid(), [1.0, 2.0, 3.0],
                          [4.0, -5.0, 60.0], size, spacing, settings={"registration": SEARCH})


@pytest.fixture
def session_dir(tmp_path):
    return _make_session(tmp_path / "session")


@pytest.fixture
def serve(session_dir):
    """``serve(**igtl_settings)``: a started service on a free loopback port, stopped after."""
    started = []

    def start(http=False, **igtl):
        session = load_session(session_dir)
        session.settings["igtl"].update(igtl)
        check_settings(session.settings)
        svc = RegistrationService(session, _registration, igtl_port=0, http=http,
                                  http_port=0).start()
        started.append(svc)
        return svc

    yield start
    for svc in started:
        svc.stop()


def _is(kind, device):
    return lambda m: m.header.message_type == kind and m.header.device_name == device


def _wait_closed(sock, timeout=5.0, deadline=None):
    """True once the peer closes ``sock`` (reading and discarding what it sent before)."""
    sock.settimeout(0.2)
    deadline = time.monotonic() + timeout if deadline is None else deadline
    while time.monotonic() < deadline:
        try:
            if not sock.recv(65536):
                return True
        except TimeoutError:
            continue
        except OSError:
            return True
    return False


def _wait_client_closed(client, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not client.closed_by_peer and time.monotonic() < deadline:
        time.sleep(0.02)
    return client.closed_by_peer


def _status(client, timeout=5.0):
    start = len(client.received)
    client.send(p.pack_string("Cmd", "status"))
    msg = client.wait_for(_is("STRING", "usnavStatus"), timeout=timeout, start=start)
    return None if msg is None else json.loads(p.parse_string(msg))


# ---- 1. idle, dripping and crowding peers --------------------------------------------------


def test_idle_connections_are_closed_and_a_real_client_gets_in(serve):
    svc = serve(idle_timeout_s=0.5, max_clients_per_address=16)
    host, port = svc.igtl_address
    idle = [socket.create_connection((host, port), timeout=5) for _ in range(16)]
    try:
        # All 16 slots taken by connections that never send: closed after the idle timeout.
        deadline = time.monotonic() + 5.0
        assert all(_wait_closed(s, deadline=deadline) for s in idle)
        with RecordingClient(host, port) as client:
            status = _status(client)
            assert status is not None and status["command"] == "status"
    finally:
        for s in idle:
            s.close()
    rows = svc.store.rows("requests")
    assert sum("idle_timeout_s" in (r["detail"] or "") for r in rows) == 16


def test_one_address_holds_at_most_max_clients_per_address(serve):
    svc = serve(max_clients_per_address=2)
    host, port = svc.igtl_address
    with RecordingClient(host, port) as a, RecordingClient(host, port) as b:
        time.sleep(0.1)  # both accepted before the third arrives
        with RecordingClient(host, port) as c:
            error = c.wait_for(_is("STRING", "usnavError"), timeout=5)
            assert error is not None
            assert "already has 2 connections" in p.parse_string(error)
            assert _wait_client_closed(c)
        assert _status(a)["command"] == "status"  # the others keep working
        assert _status(b)["command"] == "status"
    with RecordingClient(host, port) as d:  # a slot is free again once they leave
        time.sleep(0.2)
        assert _status(d)["command"] == "status"


def test_a_client_dripping_one_message_is_closed_after_body_timeout(serve):
    svc = serve(body_timeout_s=0.5)
    message = p.pack_string("Cmd", "status" + " " * 200)  # 262 bytes: ~26 s at 10 bytes/s
    with RecordingClient(*svc.igtl_address) as client:
        deadline = time.monotonic() + 4.0
        for i in range(len(message)):
            if client.closed_by_peer or time.monotonic() > deadline:
                break
            try:
                client.send(message[i:i + 1])
            except OSError:
                break
            time.sleep(0.1)  # each byte well within body_timeout_s of the one before
        assert _wait_client_closed(client, timeout=2)
        errors = client.strings("usnavError")
    assert any("not complete 0.5 s after its first byte" in e["error"] for e in errors)


def test_a_stalled_message_is_still_reported_as_no_data(serve):
    svc = serve(body_timeout_s=0.3)
    with RecordingClient(*svc.igtl_address) as client:
        client.send(p.pack_string("Cmd", "status")[:p.HEADER_SIZE + 2])
        msg = client.wait_for(_is("STRING", "usnavError"), timeout=5)
        assert msg is not None and "no data for 0.3 s" in p.parse_string(msg)


# ---- 1. allow and secret -------------------------------------------------------------------


def test_allow_closes_other_addresses_at_accept(serve, caplog):
    svc = serve(allow=["10.0.0.0/24", "192.168.7.9"])
    with socket.create_connection(svc.igtl_address, timeout=5) as raw:
        raw.sendall(p.pack_string("Cmd", "status"))
        assert _wait_closed(raw, timeout=5)
    assert any("not in igtl.allow" in r.getMessage() for r in caplog.records)
    assert svc.igtl.clients == []
    svc.stop()  # one service per session folder
    ok = serve(allow=["127.0.0.0/8"])
    with RecordingClient(*ok.igtl_address) as client:
        assert _status(client)["command"] == "status"


def test_secret_first_message_must_authenticate(serve):
    svc = serve(secret=SECRET)
    host, port = svc.igtl_address
    with RecordingClient(host, port) as anon:  # no secret: refused and closed
        anon.send(p.pack_string("Cmd", "status"))
        error = anon.wait_for(_is("STRING", "usnavError"), timeout=5)
        assert error is not None and "not authenticated" in p.parse_string(error)
        assert "usnavAuth" in p.parse_string(error)
        assert _wait_client_closed(anon)
        assert anon.strings("usnavStatus") == []
    with RecordingClient(host, port) as wrong:
        wrong.send(p.pack_string("usnavAuth", "not the secret") + p.pack_string("Cmd", "status"))
        error = wrong.wait_for(_is("STRING", "usnavError"), timeout=5)
        assert error is not None and "wrong secret" in p.parse_string(error)
        assert _wait_client_closed(wrong)
        assert wrong.strings("usnavStatus") == []

    with RecordingClient(host, port) as watcher, RecordingClient(host, port) as client:
        client.send(p.pack_string("usnavAuth", SECRET))
        assert client.wait_for(_is("STRING", "usnavStatus"), timeout=5) is not None
        assert client.strings("usnavStatus")[0]["command"] == "auth"
        assert _status(client)["command"] == "status"
        # A frame from the authenticated client: answered to it, not to the silent watcher.
        pixels = np.full((30, 40), 100, np.uint16)
        client.send(p.pack_transform("Flange", np.eye(4), 50.0)
                    + p.pack_image("Image", pixels, np.diag([0.5, 0.5, 1.0, 1.0]), 50.0))
        assert client.wait_for(_is("TRANSFORM", "CTToPunctureBase"), timeout=10) is not None
        time.sleep(0.2)
        assert watcher.received == []
    details = [r["detail"] or "" for r in svc.store.rows("requests")]
    assert not any(SECRET in d for d in details)


def test_settings_check_allow_secret_and_the_new_limits():
    def check(**igtl):
        doc = merge_settings(DEFAULT_SETTINGS, {"image": {"size": [4, 4], "spacing": [1, 1]},
                                                "igtl": igtl})
        return check_settings(doc)["igtl"]

    igtl = check()
    assert (igtl["idle_timeout_s"], igtl["max_clients_per_address"], igtl["allow"],
            igtl["secret"]) == (30.0, 4, [], "")
    assert check(allow=["127.0.0.1", "10.0.0.0/24", "::1"], secret=SECRET)["secret"] == SECRET
    for bad, problem in [({"allow": ["10.0.0.300"]}, "igtl.allow"),
                         ({"allow": "10.0.0.1"}, "igtl.allow"),
                         ({"secret": "short"}, "igtl.secret"),
                         ({"secret": 12345}, "igtl.secret"),
                         ({"idle_timeout_s": 0}, "igtl.idle_timeout_s"),
                         ({"max_clients_per_address": 1.5}, "igtl.max_clients_per_address")]:
        with pytest.raises(ValueError, match=problem) as info:
            check(**bad)
        assert "short" not in str(info.value)  # the secret is never echoed


def test_non_loopback_without_secret_or_allow_warns(session_dir, capsys):
    def warning(host, **igtl):
        session = load_session(session_dir)
        session.settings["igtl"].update(igtl)
        svc = RegistrationService(session, _registration, igtl_host=host, http=False)
        try:
            return svc.exposure_warning()
        finally:
            svc.stop()

    assert warning("127.0.0.1") is None and warning("localhost") is None
    assert warning("::1") is None
    assert "anyone on the network" in warning("0.0.0.0")
    assert warning("0.0.0.0", allow=["10.0.0.0/24"]) is None
    assert warning("10.1.2.3", secret=SECRET) is None

    # `usnav serve` prints it and goes on to start (here it then meets the lock: nothing binds).
    holder = RegistrationService(load_session(session_dir), _registration, igtl_port=0,
                                 http=False).start()
    try:
        assert cli.main(["serve", "--session", str(session_dir), "--host", "0.0.0.0",
                         "--port", "0", "--no-http"]) == 1
    finally:
        holder.stop()
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("usnav serve: warning: OpenIGTLink listens on 0.0.0.0")
    assert "anyone on the network can send frames and poses and receive the registered image" \
        in err[0]
    assert err[-1].startswith("usnav serve: error: ")
    assert str(session_dir) in err[-1] and f"pid {os.getpid()}" in err[-1]
    assert not any("Traceback" in line for line in err)


# ---- 2. one server per session -------------------------------------------------------------


def test_a_second_service_on_the_same_session_is_refused(session_dir):
    first = RegistrationService(load_session(session_dir), _registration, igtl_port=0,
                                http=False).start()
    try:
        second = RegistrationService(load_session(session_dir), _registration, igtl_port=0,
                                     http=False)
        with pytest.raises(ValueError) as info:
            second.start()
        message = str(info.value)
        assert str(session_dir) in message and f"pid {os.getpid()}" in message
        assert "already being served" in message and "\n" not in message
        assert second.igtl.address is None  # refused before binding anything
    finally:
        first.stop()
    third = RegistrationService(load_session(session_dir), _registration, igtl_port=0,
                                http=False).start()  # released on stop
    third.stop()


def test_a_lock_left_by_a_killed_server_does_not_block_a_restart(session_dir):
    lock = session_dir / LOCK_NAME
    holder = subprocess.Popen(
        [sys.executable, "-c",
         "import fcntl, os, sys, time\n"
         "fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644)\n"
         "fcntl.flock(fd, fcntl.LOCK_EX)\n"
         "os.write(fd, f'{os.getpid()}\\n'.encode())\n"
         "print('locked', flush=True)\n"
         "time.sleep(60)\n", str(lock)],
        stdout=subprocess.PIPE, text=True, encoding="utf-8")
    try:
        assert holder.stdout.readline().strip() == "locked"
        svc = RegistrationService(load_session(session_dir), _registration, igtl_port=0,
                                  http=False)
        with pytest.raises(ValueError, match=f"pid {holder.pid}"):
            svc.start()
    finally:
        holder.kill()  # SIGKILL: no clean-up runs, the file stays with its pid
        holder.wait(10)
        holder.stdout.close()
    assert lock.read_text().strip() == str(holder.pid)
    svc = RegistrationService(load_session(session_dir), _registration, igtl_port=0,
                              http=False).start()
    try:
        assert lock.read_text().strip() == str(os.getpid())
    finally:
        svc.stop()


# ---- 3. frames accepted but never answered -------------------------------------------------


def test_frames_left_accepted_by_a_crash_are_marked_interrupted(session_dir, serve):
    session = load_session(session_dir)
    store = Store(session.store_path)
    try:
        add = store.add_request
        lost = [add(session.checksum, "igtl:x", "IMAGE", "accepted", "Image", 1.0),
                add(session.checksum, "igtl:x", "IMAGE", "accepted", "Image", 2.0)]
        answered = add(session.checksum, "igtl:x", "IMAGE", "accepted", "Image", 3.0)
        store.add_result(session.checksum, answered, "error", error="no pose")
        pose = add(session.checksum, "igtl:x", "TRANSFORM", "accepted", "Flange", 3.0)
        rejected = add(session.checksum, "igtl:x", "IMAGE", "rejected", "Image", 4.0)
    finally:
        store.close()

    svc = serve(http=True)
    assert svc.interrupted == 2
    status = {r["id"]: r["status"] for r in svc.store.rows("requests")}
    assert [status[i] for i in lost] == ["interrupted", "interrupted"]
    assert (status[answered], status[pose], status[rejected]) == ("accepted", "accepted",
                                                                  "rejected")
    assert svc.status()["interrupted"] == 2
    with RecordingClient(*svc.igtl_address) as client:
        assert _status(client)["interrupted"] == 2
    conn = http.client.HTTPConnection(*svc.http_address, timeout=10)
    try:
        conn.request("GET", "/status", headers={"Authorization": f"Bearer {svc.session.token}"})
        resp = conn.getresponse()
        assert resp.status == 200 and json.loads(resp.read())["interrupted"] == 2
    finally:
        conn.close()
    svc.stop()
    again = serve()  # marked once: a second start finds none
    assert again.interrupted == 0


# ---- 4. the recording client and large frames ----------------------------------------------


def test_client_sends_a_large_frame_to_a_server_slow_to_read():
    pixels = np.arange(1000 * 1000, dtype=np.uint16).reshape(1000, 1000)
    frame = p.pack_image("Image", pixels, np.eye(4), 1.0)
    listener = socket.socket()
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 32 * 1024)
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    got = {}

    def slow_server():
        conn, _ = listener.accept()
        with conn:
            time.sleep(1.0)  # busy elsewhere: the client's sendall must wait, not time out
            data = bytearray()
            while len(data) < len(frame):
                chunk = conn.recv(1 << 20)
                if not chunk:
                    break
                data += chunk
            got["data"] = bytes(data)
            conn.sendall(p.pack_string("usnavStatus", "received"))
            time.sleep(0.5)

    server = threading.Thread(target=slow_server, daemon=True)
    server.start()
    try:
        with RecordingClient(*listener.getsockname()) as client:
            client.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 32 * 1024)
            time.sleep(0.1)  # the reader thread is running
            client.send(frame)
            reply = client.wait_for(_is("STRING", "usnavStatus"), timeout=10)
            assert reply is not None and p.parse_string(reply) == "received"
        server.join(10)
        assert got["data"] == frame
    finally:
        listener.close()


def test_a_1000x1000_uint16_frame_is_sent_and_answered(tmp_path):
    folder = _make_session(tmp_path / "big", size=(1000, 1000), spacing=(0.1, 0.1))
    svc = RegistrationService(load_session(folder), _registration, igtl_port=0,
                              http=False).start()
    try:
        pixels = np.random.default_rng(1).integers(0, 4000, (1000, 1000), dtype=np.uint16)
        with RecordingClient(*svc.igtl_address) as client:
            for k in range(3):
                ts = 70.0 + k
                client.send(p.pack_transform("Flange", np.eye(4), ts)
                            + p.pack_image("Image", pixels, np.diag([0.1, 0.1, 1.0, 1.0]), ts))
                echo = client.wait_for(lambda m, ts=ts: _is("IMAGE", "usnavImage")(m)
                                       and abs(m.header.timestamp - ts) < 1e-3, timeout=20)
                assert echo is not None, f"no answer to frame {k}"
                np.testing.assert_array_equal(p.parse_image(echo).pixels, pixels)
        assert [r["status"] for r in svc.store.rows("results")] == ["ok"] * 3
    finally:
        svc.stop()
