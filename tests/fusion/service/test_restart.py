"""`usnav serve` killed and restarted: each answer is in the store and the warm start resumes."""

import json
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from calib import transforms as tf
from calib.io.transform_files import lps_to_ras
from fusion.phantoms.service_case import SMALL_SEARCH, cached_service_case
from fusion.service import RegistrationService, load_session
from fusion.service import protocol as p
from fusion.service.client import RecordingClient
from fusion.service.store import Store, matrix_from_text
from planning import cli

ROOT = Path(__file__).resolve().parents[3]
CASE = dict(seed=3, size="small", poses=3, n_frames=4, rate_hz=2.5, phantom_plan=False,
            settings={"registration": SMALL_SEARCH})


@pytest.fixture
def case(request, tmp_path_factory, tmp_path):
    # pytest's cache keeps the simulated case between runs (keyed by the simulators' code).
    cache = getattr(request.config, "cache", None)
    root = (cache.mkdir("usnav-service-cases") if cache is not None
            else tmp_path_factory.getbasetemp() / "usnav-service-cases")
    return cached_service_case(root, tmp_path / "session", **CASE)


class _Served:
    """`usnav serve` in a subprocess on free loopback ports; always stopped by the test."""

    def __init__(self, session: Path):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "planning.cli", "serve", "--session", str(session),
             "--host", "127.0.0.1", "--port", "0", "--no-http"],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            encoding="utf-8")
        line: list[str] = []
        reader = threading.Thread(target=lambda: line.append(self.proc.stdout.readline()),
                                  daemon=True)
        reader.start()
        reader.join(90)
        if not line or not line[0]:
            self.proc.kill()
            raise AssertionError(f"service did not start: {self.proc.stderr.read()[-2000:]}")
        self.hello = json.loads(line[0])
        host, port = self.hello["igtl"].rsplit(":", 1)
        self.igtl = (host, int(port))

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(30)
        for stream in (self.proc.stdout, self.proc.stderr):
            stream.close()


def _send(client, frame, ts):
    ijk = np.diag([frame.spacing[0], frame.spacing[1], 1.0, 1.0])
    client.send(p.pack_transform("FlangeToBase", frame.ib_from_if, ts)
                + p.pack_image("Image", frame.pixels, ijk, ts))


def _answer(client, ts):
    ct = client.wait_for(lambda m: m.header.device_name == "CTToPunctureBase"
                         and abs(m.header.timestamp - ts) < 1e-3, timeout=60)
    assert ct is not None, f"no answer to frame {ts}"
    status = client.wait_for(lambda m: m.header.device_name == "usnavStatus"
                             and abs(m.header.timestamp - ts) < 1e-3, timeout=10)
    return lps_to_ras(p.parse_transform(ct)), json.loads(p.parse_string(status))


def test_killed_service_restarts_with_nothing_lost(case):
    answers = {}
    served = _Served(case.session)
    try:
        assert served.hello["resumed_from_request"] is None
        with RecordingClient(*served.igtl) as client:
            for k in range(2):
                _send(client, case.frames[k], 100.0 + k)
                answers[k] = _answer(client, 100.0 + k)
            client.send(b"\x00\x01garbage that is not a header" * 3)  # a rejected request
            client.wait_for(lambda m: m.header.device_name == "usnavError", timeout=10)
        served.proc.send_signal(signal.SIGKILL)  # a crash: no shutdown code runs
        served.proc.wait(30)
    finally:
        served.close()

    # Everything answered before the crash is in the store, as it was answered.
    store = Store(case.session / "store.sqlite")
    try:
        results = {r["request_id"]: r for r in store.rows("results")}
        requests = store.rows("requests")
    finally:
        store.close()
    for pb_from_ct, status in answers.values():
        row = results[status["request_id"]]
        assert row["status"] == "ok" and row["input_checksum"]
        np.testing.assert_allclose(matrix_from_text(row["pb_from_ct"]), pb_from_ct, atol=2e-3)
    assert [r["kind"] for r in requests].count("IMAGE") == 2
    assert any(r["status"] == "rejected" for r in requests)

    # Restart (in this process: the subprocess above was the crash) and carry on.
    service = RegistrationService(load_session(case.session), igtl_port=0, http=False).start()
    try:
        last_id = answers[1][1]["request_id"]
        assert service.engine.resumed_from == last_id
        np.testing.assert_allclose(service.status()["last_result"]["pb_from_ct"],
                                   answers[1][0], atol=2e-3)
        frame = case.frames[2]
        with RecordingClient(*service.igtl_address) as client:
            _send(client, frame, 200.0)
            pb_from_ct, status = _answer(client, 200.0)
        assert status["request_id"] > last_id  # ids continue, nothing overwritten
        assert np.linalg.norm(tf.apply(pb_from_ct, case.target_ct)[0] - frame.target_pb) < 2.5
        assert len(service.store.rows("results")) == len(results) + 1
    finally:
        service.stop()


def test_session_files_are_checked_before_serving(case, capsys):
    settings = case.session / "settings.json"
    doc = json.loads(settings.read_text())
    doc["pairing"]["max_dt_s"] = 5.0
    settings.write_text(json.dumps(doc))
    assert cli.main(["serve", "--session", str(case.session), "--port", "0", "--no-http"]) == 1
    err = capsys.readouterr().err
    assert "settings.json: changed since the session was created" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
