"""``usnav bench service --faults``: the registration service attacked as a hostile client.

The service runs on loopback, as its own process where a crash or memory
is measured, in this process otherwise, on the small simulated case of
:mod:`fusion.phantoms.service_case` (the reduced search the tests use). Three
floors, re-measured every run:

- **fuzz**: malformed OpenIGTLink messages of 15 kinds (unknown types, bad
  CRC, NaN and non-rigid transforms, truncated bodies, wrong image size and
  spacing, short pixel data, NaN pixels, unknown commands, a lying string
  length, our own outputs echoed back, absurd IMAGE headers, random bytes,
  a 2^63-byte body size); every one gets an error (the last two also close
  their connection, as no framing survives them), the process's memory
  stays flat, the store passes SQLite's integrity check and a good frame
  is still answered with the true transform;
- **kill -9**: the service killed under 10 Hz traffic and restarted, several
  times; every answer a client received is in the store as it was sent;
- **concurrency**: several clients streaming at 10 Hz at once; the p95
  latency from a frame's last byte to its answer, and no client starved.

Then one case per defect the attack found (issue 19); each row says what
was done, what must happen, what happened, and whether that is right.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sqlite3
import struct
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusion.phantoms.service_case import CONSISTENCY_OFF

__all__ = ["FLOOR", "FLOORS", "fatal_messages", "malformed_messages", "run_fault_suite"]

# What the first attack measured (issue 19): the figures to keep.
FLOOR = {"fuzz_messages": 1285, "fuzz_kinds": 14, "rss_growth_mb": 6.0, "kills": 3,
         "answers_kept": 147, "clients": 5, "concurrency_s": 60.0, "p95_s": 0.39}
CASE = {"seed": 3, "size": "small", "poses": 3, "n_frames": 6, "rate_hz": 10.0,
        "phantom_plan": False}
TARGET_TOL_MM = 2.5


@dataclass
class Context:
    """The simulated case, a cache folder for its sessions, and where to put scratch files."""

    cache: Path
    scratch: Path
    quick: bool
    _n: int = 0

    def case(self, settings: dict | None = None):
        """A fresh copy of the case's session (own store), with ``settings`` merged in."""
        from fusion.phantoms.service_case import SMALL_SEARCH, cached_service_case

        self._n += 1
        merged = {"registration": SMALL_SEARCH}
        for section, values in (settings or {}).items():
            merged.setdefault(section, {}).update(values)
        return cached_service_case(self.cache, self.scratch / f"session-{self._n}",
                                   **CASE, settings=merged)


# ------------------------------------------------------------------ messages


def _frame_bytes(frame, ts: float, image: str = "Image", pose: str = "FlangeToBase",
                 ib_from_if=None) -> bytes:
    from fusion.service import protocol as p

    ijk = np.diag([frame.spacing[0], frame.spacing[1], 1.0, 1.0])
    m = frame.ib_from_if if ib_from_if is None else ib_from_if
    return p.pack_transform(pose, m, ts) + p.pack_image(image, frame.pixels, ijk, ts)


def _with_body(message: bytes, body: bytes) -> bytes:
    from fusion.service import protocol as p

    header = bytearray(message[:p.HEADER_SIZE])
    struct.pack_into(">QQ", header, 42, len(body), p.CRC64(body))
    return bytes(header) + body


def malformed_messages(frame, rng: np.random.Generator) -> list[tuple[str, bytes]]:
    """One message of each of the 12 kinds of malformed content, as ``(kind, bytes)``.

    Each is complete framing-wise (a header and a body of the size it
    declares, CRC right unless the kind is the CRC), so the connection stays
    open and the service must answer each with an error.
    """
    from fusion.service import protocol as p

    ts = 5.0
    spacing = np.diag([*frame.spacing, 1.0, 1.0])
    pose = p.pack_transform("FlangeToBase", frame.ib_from_if, ts)
    image = p.pack_image("Image", frame.pixels, spacing, ts)
    bad_crc = bytearray(pose)
    bad_crc[-1] ^= 0x55
    point = _with_body(p.pack_transform("P", np.eye(4)), b"\0" * 136)
    point = point[:2] + b"POINT".ljust(12, b"\0") + point[14:]
    nonrigid = _with_body(pose, struct.pack(">12f", 1.5, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0))
    nan_pose = _with_body(pose, struct.pack(">12f", *([float("nan")] * 12)))
    absurd = bytearray(image[p.HEADER_SIZE:])
    struct.pack_into(">HHH", absurd, 6, 60000, 60000, 60000)  # image size 60000³
    return [
        ("unknown type", point),
        ("bad CRC", bytes(bad_crc)),
        ("NaN transform", nan_pose),
        ("non-rigid transform", nonrigid),
        ("truncated transform body", _with_body(pose, pose[p.HEADER_SIZE:p.HEADER_SIZE + 30])),
        ("wrong image size", p.pack_image("Image", np.zeros((10, 20), np.uint8), spacing, ts)),
        ("wrong pixel spacing", p.pack_image("Image", frame.pixels,
                                             np.diag([0.3, 0.3, 1.0, 1.0]), ts)),
        ("pixels cut short", _with_body(image, image[p.HEADER_SIZE:-100])),
        ("NaN pixels", p.pack_image("Image", np.full(frame.pixels.shape, np.nan, np.float32),
                                    spacing, ts)),
        ("unknown command", p.pack_string("Cmd", "launch the robot")),
        ("string longer than its body", _with_body(p.pack_string("Cmd", "x"),
                                                   struct.pack(">HH", 3, 99) + b"x")),
        ("our own output echoed", p.pack_transform("CTToPunctureBase", np.eye(4))),
        ("absurd image header", _with_body(image, bytes(absurd))),
    ]


def fatal_messages(rng: np.random.Generator) -> list[tuple[str, bytes]]:
    """Input no framing survives: the service answers an error and closes that connection."""
    from fusion.service import protocol as p

    huge = bytearray(p.pack_transform("F", np.eye(4))[:p.HEADER_SIZE])
    struct.pack_into(">Q", huge, 42, 1 << 63)
    return [("random bytes", rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()),
            ("a 2^63-byte body", bytes(huge))]


# ------------------------------------------------------------------ helpers


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _is(kind: str, device: str, ts: float | None = None):
    def pred(m):
        return (m.header.message_type == kind and m.header.device_name == device
                and (ts is None or abs(m.header.timestamp - ts) < 1e-3))
    return pred


def _answer(client, ts: float, timeout: float = 60.0):
    """``(pb_from_ct in LPS, status JSON)`` of the frame stamped ``ts``, or ``(None, None)``."""
    from calib.io.transform_files import lps_to_ras
    from fusion.service import protocol as p

    ct = client.wait_for(_is("TRANSFORM", "CTToPunctureBase", ts), timeout=timeout)
    status = client.wait_for(_is("STRING", "usnavStatus", ts), timeout=5.0)
    if ct is None or status is None:
        return None, None
    return lps_to_ras(p.parse_transform(ct)), json.loads(p.parse_string(status))


def _target_error(case, pb_from_ct, frame) -> float:
    from calib import transforms as tf

    return float(np.linalg.norm(tf.apply(pb_from_ct, case.target_ct)[0] - frame.target_pb))


def _integrity(store_path: Path) -> str:
    con = sqlite3.connect(f"file:{store_path}?mode=ro", uri=True)
    try:
        return str(con.execute("PRAGMA integrity_check").fetchone()[0])
    finally:
        con.close()


@contextlib.contextmanager
def _process(session: Path, *extra: str):
    """``usnav serve`` as its own process; yields ``(proc, hello)``; always stopped."""
    from fusion.bench.service_process import start_service

    proc, hello = start_service(session, extra=extra)
    try:
        yield proc, hello
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(30)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def _address(text: str) -> tuple[str, int]:
    host, port = text.rsplit(":", 1)
    return host, int(port)


# ------------------------------------------------------------------ the floors


def fuzz(ctx: Context) -> dict:
    """Malformed messages of 15 kinds at the service process: errors, flat memory, still right."""
    from fusion.service.client import RecordingClient

    case = ctx.case(CONSISTENCY_OFF)
    frame = case.frames[0]
    rng = np.random.default_rng(7)
    kinds = malformed_messages(frame, rng)
    fatal = fatal_messages(rng)
    n_fatal = 2 * len(fatal) if ctx.quick else 5 * len(fatal)
    n = (140 if ctx.quick else FLOOR["fuzz_messages"]) - n_fatal
    flood = [kinds[i % len(kinds)] for i in range(n)]
    with _process(case.session) as (proc, hello):
        addr = _address(hello["igtl"])
        with RecordingClient(*addr) as client:  # warm up: first registration allocates
            client.send(_frame_bytes(frame, 1.0))
            _answer(client, 1.0)
        rss0 = _rss_mb(proc.pid)
        t0 = time.perf_counter()
        with RecordingClient(*addr) as client:
            for i in range(0, n, 40):
                client.send(b"".join(m for _, m in flood[i:i + 40]))
            errors = client.wait_count(_is("STRING", "usnavError"), n, timeout=120)
        closed = 0
        for i in range(n_fatal):
            with RecordingClient(*addr) as client:
                client.send(fatal[i % len(fatal)][1])
                got = client.wait_for(_is("STRING", "usnavError"), timeout=10) is not None
                deadline = time.monotonic() + 10
                while not client.closed_by_peer and time.monotonic() < deadline:
                    time.sleep(0.02)
                closed += int(got and client.closed_by_peer)
        rss1 = _rss_mb(proc.pid)
        with RecordingClient(*addr) as client:
            client.send(_frame_bytes(frame, 2.0))
            pb_from_ct, _ = _answer(client, 2.0)
        alive = proc.poll() is None
        seconds = time.perf_counter() - t0
    err = _target_error(case, pb_from_ct, frame) if pb_from_ct is not None else float("inf")
    integrity = _integrity(case.session / "store.sqlite")
    ok = (errors == n and closed == n_fatal and alive and rss1 - rss0 <= FLOOR["rss_growth_mb"]
          and err < TARGET_TOL_MM and integrity == "ok")
    total, n_kinds = n + n_fatal, len(kinds) + len(fatal)
    return _row("fuzz", f"{total} malformed messages of {n_kinds} kinds to the service process",
                f"an error for each (and the connection closed where framing is lost), RSS "
                f"growth ≤ {FLOOR['rss_growth_mb']:g} MB, store intact, a good frame answered "
                "right", f"{errors + closed} of {total} errors in {seconds:.1f} s, RSS "
                f"{rss0:.0f} → {rss1:.0f} MB, store {integrity}, then target error {err:.2f} mm",
                ok, messages=total, kinds=n_kinds, rss_before_mb=rss0, rss_after_mb=rss1)


def kill_restart(ctx: Context) -> dict:
    """kill -9 under 10 Hz traffic, restart, repeat: nothing answered is lost, nothing hangs."""
    from fusion.service.client import RecordingClient
    from fusion.service.store import Store, matrix_from_text

    case = ctx.case(CONSISTENCY_OFF)
    kills = 1 if ctx.quick else FLOOR["kills"]
    per_run = 6 if ctx.quick else 50
    answered: dict[int, np.ndarray] = {}
    ts = 1000.0
    for _ in range(kills):
        with _process(case.session) as (proc, hello):
            with RecordingClient(*_address(hello["igtl"])) as client:
                start = len(client.received)
                for k in range(per_run):
                    client.send(_frame_bytes(case.frames[k % len(case.frames)], ts + k / 10.0))
                    time.sleep(0.1)
                ts += per_run / 10.0 + 1.0
                proc.send_signal(signal.SIGKILL)  # mid-stream: frames still in flight
                proc.wait(30)
                time.sleep(0.2)
                _collect_answers(client, start, answered)
    store = Store(case.session / "store.sqlite")
    try:
        results = {r["request_id"]: r for r in store.rows("results")}
        requests = store.rows("requests")
    finally:
        store.close()
    lost = [rid for rid, m in answered.items()
            if rid not in results or not np.allclose(matrix_from_text(results[rid]["pb_from_ct"]),
                                                      m, atol=2e-3)]
    # After a restart the frames accepted but never answered are resolved, not left pending.
    with _process(case.session) as (proc, hello):
        pass
    store = Store(case.session / "store.sqlite")
    try:
        requests = store.rows("requests")
        answered_ids = {r["request_id"] for r in store.rows("results")}
    finally:
        store.close()
    pending = [r for r in requests if r["kind"] == "IMAGE" and r["status"] == "accepted"
               and r["id"] not in answered_ids]
    interrupted = sum(1 for r in requests if r["status"] == "interrupted")
    ok = not lost and len(answered) > 0 and not pending
    return _row("kill -9", f"{kills} × kill -9 under 10 Hz traffic ({per_run} frames each), "
                "restart", "every answer received is in the store as sent; frames accepted "
                "but unanswered are marked interrupted",
                f"{len(answered)} answers, {len(lost)} lost; {interrupted} interrupted, "
                f"{len(pending)} left pending", ok, kills=kills, answers=len(answered),
                lost=len(lost), interrupted=interrupted, pending=len(pending))


def _collect_answers(client, start: int, into: dict) -> None:
    from calib.io.transform_files import lps_to_ras
    from fusion.service import protocol as p

    cts, ids = {}, {}
    for _, m in client.received[start:]:
        h = m.header
        if h.message_type == "TRANSFORM" and h.device_name == "CTToPunctureBase":
            cts[round(h.timestamp, 3)] = lps_to_ras(p.parse_transform(m))
        elif h.message_type == "STRING" and h.device_name == "usnavStatus":
            doc = json.loads(p.parse_string(m))
            if doc.get("request_id") is not None and doc.get("status") == "ok":
                ids[round(h.timestamp, 3)] = doc["request_id"]
    for t, rid in ids.items():
        if t in cts:
            into[rid] = cts[t]


def concurrency(ctx: Context) -> dict:
    """Several clients at 10 Hz at once: p95 latency of the answers, and no client starved."""
    import threading

    from fusion.service import RegistrationService, load_session
    from fusion.service.client import RecordingClient

    case = ctx.case({"igtl": {"max_clients_per_address": FLOOR["clients"] + 1},
                     **CONSISTENCY_OFF})
    n_clients = 2 if ctx.quick else FLOOR["clients"]
    seconds = 2.0 if ctx.quick else FLOOR["concurrency_s"]
    svc = RegistrationService(load_session(case.session), igtl_port=0, http=False).start()
    latencies: list[list[float]] = [[] for _ in range(n_clients)]
    try:
        clients = [RecordingClient(*svc.igtl_address) for _ in range(n_clients)]

        def stream(i: int) -> None:
            c, sent = clients[i], {}
            t0 = time.perf_counter()
            k = 0
            while time.perf_counter() - t0 < seconds:
                ts = round(2000.0 + 100.0 * i + k / 10.0, 3)
                c.send(_frame_bytes(case.frames[(i + k) % len(case.frames)], ts))
                sent[ts] = time.perf_counter()
                k += 1
                time.sleep(max(0.0, t0 + k / 10.0 - time.perf_counter()))
            time.sleep(2.0)
            for t_recv, m in list(c.received):
                h = m.header
                t = round(h.timestamp, 3)
                if h.message_type == "TRANSFORM" and h.device_name == "CTToPunctureBase" \
                        and t in sent:
                    latencies[i].append(t_recv - sent[t])

        threads = [threading.Thread(target=stream, args=(i,)) for i in range(n_clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(seconds + 60)
        for c in clients:
            c.close()
    finally:
        svc.stop()
    every = [x for lat in latencies for x in lat]
    p95 = float(np.percentile(every, 95)) if every else float("inf")
    starved = sum(1 for lat in latencies if not lat)
    ok = starved == 0 and p95 <= 2.0 * FLOOR["p95_s"] + 0.2
    return _row("concurrency", f"{n_clients} clients at 10 Hz for {seconds:g} s",
                f"no client starved, p95 ≤ {2 * FLOOR['p95_s'] + 0.2:.2f} s (floor "
                f"{FLOOR['p95_s']} s on the attack's machine)",
                f"answers per client {[len(lat) for lat in latencies]}, p95 {p95:.2f} s", ok,
                clients=n_clients, seconds=seconds, p95_s=p95,
                answers=[len(lat) for lat in latencies])


# ------------------------------------------------------------------ the suite


def _row(case: str, attack: str, expected: str, observed: str, ok: bool, **numbers) -> dict:
    return {"case": case, "attack": attack, "expected": expected, "observed": observed,
            "ok": "yes" if ok else "NO", **{f"_{k}": v for k, v in numbers.items()}}


def _guard(fn: Callable[[Context], dict], ctx: Context) -> dict:
    name = fn.__name__.replace("_", " ")
    try:
        return fn(ctx)
    except Exception as exc:  # a case that crashes is a failed case, not a crashed suite
        return _row(name, (fn.__doc__ or "").strip().splitlines()[0], "",
                    f"the case raised {type(exc).__name__}: {' '.join(str(exc).split())[:300]}",
                    False)


FLOORS = (fuzz, kill_restart, concurrency)


def run_fault_suite(cases, quick: bool = True, only: tuple[str, ...] | None = None
                    ) -> tuple[list[dict], dict]:
    """Run ``cases`` (functions of a :class:`Context` returning a row); ``(rows, settings)``."""
    chosen = list(cases)
    if only:
        chosen = [c for c in chosen if c.__name__ in only]
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="usnav-faults-") as tmp:
        ctx = Context(Path(tmp) / "cache", Path(tmp), quick)
        rows = [_guard(fn, ctx) for fn in chosen]
        shutil.rmtree(Path(tmp) / "cache", ignore_errors=True)
    settings = {"quick": quick, "case": CASE, "floor": FLOOR, "wall_s": time.perf_counter() - t0,
                "cpus": os.cpu_count(),
                "passed": sum(r["ok"] == "yes" for r in rows), "cases": len(rows)}
    return rows, settings
