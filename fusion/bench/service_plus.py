"""``usnav bench service --plus``: frames from a restarting PlusServer, none lost, none twice.

Issue 20: the service takes its frames from PlusServer as an OpenIGTLink
client. This benchmark replays the simulated case
(:mod:`fusion.phantoms.service_case`) at ``rate_hz`` from a stand-in
PlusServer on loopback (:class:`fusion.phantoms.plus_replay.PlusReplayServer`:
IMAGE ``Image_Reference``, TRANSFORMs ``ProbeToReference`` (the flange pose)
and ``StylusToReference`` (to be ignored)), runs the real ``usnav serve
--plus`` as its own process with a listening client in 3D Slicer's place,
and stops and restarts the replay ``restarts`` times, each time sending the
last ``resend`` frames again. It reports, over the whole run and per
connection: the distinct frames sent, how many reached the store as IMAGE
requests (lost = sent but never stored; repeated = stored more than once),
the duplicates the client dropped, the time from the replay coming back to
the service being connected again, how many frames were answered (newest
frame wins: the others are dropped, as over the listening port), the
latency from the frame handed to the socket to its ``CTToPunctureBase``
at the listening client, and the target error against the simulation's truth.
"""

from __future__ import annotations

import json
import os
import sqlite3
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

from fusion.bench.service_process import start_service, stop_service

__all__ = ["run_plus_benchmark"]

POSE = "ProbeToReference"
IMAGE = "Image_Reference"


def _get_json(url: str, token: str) -> dict:
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"})
    with urllib.request.urlopen(req, timeout=10) as r:  # noqa: S310 - loopback URL we built
        return json.loads(r.read())


def run_plus_benchmark(quick: bool = False, rate_hz: float = 10.0, seconds: float = 60.0,
                       preset: str = "small", seed: int = 3, restarts: int = 2,
                       resend: int = 3, down_s: float = 1.5) -> tuple[list[dict], dict]:
    """Run the benchmark; returns ``(rows, settings)`` for :func:`calib.bench.report.report`."""
    from calib import transforms as tf
    from calib.io.transform_files import lps_to_ras
    from fusion.phantoms.plus_replay import PlusReplayServer, frames_from_case
    from fusion.phantoms.service_case import (
        CALIBRATIONS,
        CONSISTENCY_OFF,
        SMALL_SEARCH,
        make_service_case,
    )
    from fusion.service.client import RecordingClient
    from fusion.service.protocol import parse_transform
    from fusion.service.session import load_session
    from fusion.service.store import matrix_from_text

    n_frames = max(2, int(round(rate_hz * seconds)))
    registration = dict(SMALL_SEARCH) if preset == "small" else {"preset": preset}
    size = "small" if quick else "paper"
    with tempfile.TemporaryDirectory(prefix="usnav-bench-plus-") as tmp:
        t0 = time.perf_counter()
        case = make_service_case(Path(tmp) / "session", seed=seed, size=size,
                                 poses=4 if quick else 8, n_frames=n_frames, rate_hz=rate_hz,
                                 settings={"registration": registration,
                                           **CONSISTENCY_OFF})
        build_s = time.perf_counter() - t0
        session = load_session(case.session)
        replay = PlusReplayServer(frames_from_case(case, CALIBRATIONS["if_from_us2d"], POSE),
                                  rate_hz=rate_hz)
        replay.start()
        address = "{}:{}".format(*replay.address)
        proc, hello = start_service(case.session, extra=("--plus", address, "--plus-image",
                                                         IMAGE, "--plus-pose", POSE))
        try:
            igtl_host, igtl_port = hello["igtl"].rsplit(":", 1)
            http_host, http_port = hello["http"].rsplit(":", 1)
            http = f"http://{http_host}:{http_port}"
            slicer = RecordingClient(igtl_host, int(igtl_port))
            wall0 = time.perf_counter()
            for k in range(restarts):
                at = n_frames * (k + 1) // (restarts + 1) + k * resend
                if not replay.wait_sent(at, timeout=seconds + 120):
                    raise RuntimeError(f"replay stalled at {len(replay.sent)} frames")
                replay.restart(down_s=down_s, resend=resend)
            if not replay.wait_done(timeout=seconds + 120):
                raise RuntimeError(f"replay stalled at {len(replay.sent)} frames")
            stream_s = time.perf_counter() - wall0
            deadline = time.perf_counter() + 120.0
            while time.perf_counter() < deadline:
                st = _get_json(f"{http}/status", session.token)
                c = st["counters"]
                if (not st["busy"] and c["frames"] >= n_frames
                        and c["registered"] + c["errors"] + c["dropped"] >= c["frames"]):
                    break
                time.sleep(0.2)
            after = _get_json(f"{http}/status", session.token)
            time.sleep(0.3)  # the last answer's bytes
            slicer.close()
        finally:
            stop_service(proc)
            replay.stop()
        db = sqlite3.connect(f"file:{case.session / 'store.sqlite'}?mode=ro", uri=True)
        try:
            stored = [t for (t,) in db.execute(
                "SELECT timestamp FROM requests WHERE kind = 'IMAGE' AND status = 'accepted'")]
            outcomes = dict(db.execute(
                "SELECT status, COUNT(*) FROM results GROUP BY status").fetchall())
            paired = db.execute(
                "SELECT q.timestamp, r.ib_from_if FROM results r JOIN requests q ON "
                "q.id = r.request_id WHERE r.ib_from_if IS NOT NULL").fetchall()
        finally:
            db.close()

    by_ts = {round(replay.timestamp(i), 3): i for i in range(n_frames)}
    first_sent: dict[int, float] = {}
    for i, t in zip(replay.sent, replay.sent_at, strict=True):
        first_sent.setdefault(i, t)
    stored_idx = [by_ts.get(round(t, 3), -1) for t in stored]
    answers: dict[int, tuple[float, np.ndarray]] = {}
    for t_recv, msg in slicer.received:
        h = msg.header
        if h.message_type == "TRANSFORM" and h.device_name == session.settings["outputs"]["ct"]:
            i = by_ts.get(round(h.timestamp, 3))
            if i is not None and i not in answers:
                answers[i] = (t_recv, lps_to_ras(parse_transform(msg)))
    # Connection c covers the frames first sent between its accept and the next stop.
    bounds = [*replay.stopped_at[:restarts], float("inf")]

    def row(name: str, frames: set[int], reconnect_s: float) -> dict:
        stored_here = [i for i in stored_idx if i in frames]
        lat = [answers[i][0] - first_sent[i] for i in frames if i in answers]
        err = [float(np.linalg.norm(tf.apply(answers[i][1], case.target_ct)[0]
                                    - case.frames[i].target_pb)) for i in frames if i in answers]
        return {"stream": name, "frames sent": len(frames),
                "sent again": sum(1 for i in replay.sent if i in frames) - len(frames),
                "IMAGE requests": len(stored_here),
                "lost": len(frames - set(stored_here)),
                "repeated": len(stored_here) - len(set(stored_here)),
                "reconnect s": reconnect_s, "answered": len(lat),
                "p50 ms": 1000 * float(np.median(lat)) if lat else float("nan"),
                "p95 ms": 1000 * float(np.percentile(lat, 95)) if lat else float("nan"),
                "target err mm (mean)": float(np.mean(err)) if err else float("nan"),
                "target err mm (max)": float(np.max(err)) if err else float("nan")}

    # From the replay listening again to the service's connection (the client's backoff).
    gaps = [min((t for t in replay.accepted_at if t > s), default=float("nan")) - s
            for s in replay.started_at[1:]]
    rows, lo = [], 0.0
    for c, hi in enumerate(bounds):
        frames = {i for i, t in first_sent.items() if lo <= t < hi}
        rows.append(row(f"connection {c + 1}", frames, gaps[c - 1] if c else float("nan")))
        lo = hi
    rows.append(row(f"all, {restarts} PlusServer restarts", set(first_sent),
                    max(gaps) if gaps else float("nan")))
    extra = set(stored_idx) - set(first_sent)
    # A frame registered at a pose other than its own (wrong pairing) would show here.
    mispaired = sum(
        1 for t, m in paired
        if not np.allclose(matrix_from_text(m), case.frames[by_ts[round(t, 3)]].ib_from_if,
                           atol=1e-3))
    plus = after["plus"][0]
    settings = {
        "quick": quick, "size": size, "rate_hz": rate_hz, "seconds": seconds,
        "frames": n_frames, "preset": preset, "seed": seed, "restarts": restarts,
        "resend": resend, "down_s": down_s, "case_build_s": build_s, "stream_s": stream_s,
        "plus_status": plus, "counters": after["counters"], "results": outcomes,
        "stored_not_sent": len(extra), "registered_at_another_frames_pose": mispaired,
        "reconnect_s": [round(g, 3) for g in gaps],
        "reconnect": "replay listening again → the service connected (replay's clock)",
        "latency": "frame handed to the replay's socket → CTToPunctureBase at the listening "
                   "client (same process, same clock)",
        "cpus": os.cpu_count(),
    }
    return rows, settings
