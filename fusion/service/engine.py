"""Frames in, the CT's pose in the puncture robot's base out: warm start, chain, newest frame wins.

For each live 2D US frame with the imaging arm's flange pose ``ib_from_if``
the service finds ``us2d_from_us3d`` (seed 003 §IV-C) and maps the CT into
the puncture robot's base by seed 003 eq. 1 / 8::

    pb_from_ct = pb_from_ib @ ib_from_if @ if_from_us2d @ us2d_from_us3d @ us3d_from_ct

Warm start: the robot measures how the probe moved, the registration only
has to find how the liver moved. So the engine keeps the 3D US volume's
place in the imaging arm's base, ``ib_from_us3d = ib_from_if @ if_from_us2d
@ us2d_from_us3d`` from the last successful registration (at first the
session's reference, after a restart the last one in the store), and starts
the next search at ``us2d_from_us3d₀ = (ib_from_if @ if_from_us2d)⁻¹ @
ib_from_us3d``.

:class:`FrameScheduler` is the real-time part: frames arrive faster than a
registration takes, so one slot holds the newest unregistered frame and a
new frame replaces it (the replaced one is counted and recorded as
``dropped``; nothing queues without bound). Each frame is paired with the
flange pose nearest in time among the poses of its own connection (of every
connection with ``across_connections``), kept per source and robust to a
sender's clock stepping back (:mod:`.pairing`); a pair further apart than
``max_dt_s`` is refused. A pose that has not arrived yet is waited for, up to
``wait_s``.

Every registered frame goes through the pose-consistency check
(:mod:`.consistency`): a result whose flange pose jumped since the last
accepted one, or whose similarity is much worse than recent good ones, gets
status ``doubtful`` instead of ``ok``. It is stored as ``doubtful`` (the
reasons in the ``error`` column), counted (``doubtful``; ``registered``
counts ok and doubtful results alike), kept as ``last_doubtful`` in the stats,
and never becomes the warm start, ``last`` or the consistency references;
the service answers it without the TRANSFORMs (:mod:`.service`).
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from calib.transforms import apply, check_rigid, invert
from fusion.service.consistency import Consistency
from fusion.service.pairing import Pose, PoseBuffer
from fusion.service.registration import RegisterFn
from fusion.service.session import Session
from fusion.service.store import Store

__all__ = ["Frame", "Pose", "Outcome", "Engine", "FrameScheduler", "percentile"]

log = logging.getLogger(__name__)


@dataclass
class Frame:
    """A received 2D frame: pixels (rows, columns), spacing (sx, sy) mm, header timestamp.

    ``pixels`` are float32 (what the registration takes); ``raw_pixels``, when
    given, the same pixels in the sender's scalar type (what is echoed back).
    """

    request_id: int
    pixels: np.ndarray
    spacing: tuple[float, float]
    timestamp: float
    checksum: str
    source: str
    client_id: int | None = None
    received: float = field(default_factory=time.monotonic)
    raw_pixels: np.ndarray | None = None


@dataclass
class Outcome:
    """What became of one frame: ``ok``, ``doubtful`` (``doubts`` say why) or ``error``."""

    request_id: int
    timestamp: float
    status: str
    source: str = ""
    error: str | None = None
    pose_request_id: int | None = None
    us2d_from_us3d: np.ndarray | None = None
    ib_from_if: np.ndarray | None = None
    pb_from_us2d: np.ndarray | None = None
    pb_from_ct: np.ndarray | None = None
    entry_pb: np.ndarray | None = None
    target_pb: np.ndarray | None = None
    similarity: float | None = None
    registration_s: float | None = None
    latency_s: float | None = None
    details: dict = field(default_factory=dict)
    doubts: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        def arr(a):
            return None if a is None else np.asarray(a, dtype=np.float64).tolist()

        return {
            "request_id": self.request_id, "timestamp": self.timestamp, "status": self.status,
            "error": self.error, "pose_request_id": self.pose_request_id,
            "coordinates": "LPS", "units": "mm",
            "us2d_from_us3d": arr(self.us2d_from_us3d), "ib_from_if": arr(self.ib_from_if),
            "pb_from_ct": arr(self.pb_from_ct), "entry_pb": arr(self.entry_pb),
            "target_pb": arr(self.target_pb), "similarity": self.similarity,
            "registration_s": self.registration_s, "latency_s": self.latency_s,
            "details": self.details, "doubts": list(self.doubts),
        }


def percentile(values, q: float) -> float | None:
    return float(np.percentile(np.asarray(values), q)) if len(values) else None


def _input_checksum(frame: Frame, pose: Pose | None) -> str:
    h = hashlib.sha256(np.ascontiguousarray(frame.pixels, dtype=np.float32).tobytes())
    h.update(np.asarray(frame.spacing, dtype=np.float64).tobytes())
    if pose is not None:
        h.update(np.asarray(pose.ib_from_if, dtype=np.float64).tobytes())
    return h.hexdigest()


class Engine:
    """Registers frames for one session, records every outcome, keeps the warm start.

    ``register_fn`` follows :data:`fusion.service.registration.RegisterFn`.
    One registration runs at a time (the lock), whoever calls.
    """

    def __init__(self, session: Session, store: Store, register_fn: RegisterFn):
        self.session = session
        self.store = store
        self.register_fn = register_fn
        self._lock = threading.Lock()
        self._stats_lock = threading.Lock()
        self.ib_from_us3d = session.ib_from_us3d.copy()
        self.last: Outcome | None = None
        self.last_doubtful: Outcome | None = None
        self.resumed_from: int | None = None
        self.latencies: deque[float] = deque(maxlen=1000)
        self.registration_times: deque[float] = deque(maxlen=1000)
        self.counters = {"frames": 0, "poses": 0, "registered": 0, "errors": 0, "dropped": 0,
                         "rejected": 0, "doubtful": 0, "clock_steps": 0}
        self.consistency = Consistency(session.settings.get("consistency"))
        self.started = time.time()
        last = store.last_ok_result(session.checksum)
        if last is not None and last["ib_from_if"] is not None:
            self.ib_from_us3d = (last["ib_from_if"] @ session.if_from_us2d
                                 @ last["us2d_from_us3d"])
            self.resumed_from = int(last["request_id"])
            self.last = self._outcome(last["request_id"], float("nan"), "ok",
                                      last["us2d_from_us3d"], last["ib_from_if"],
                                      last["similarity"], last["registration_s"])
            self.last.pose_request_id = last["pose_request_id"]
            # The pose's time on the sender's clock is not stored: only the cost carries over.
            self.consistency.accept(None, None, last["similarity"])

    # ---- checks ----------------------------------------------------------------------------

    def check_frame(self, pixels: np.ndarray, spacing, what: str) -> None:
        """Raise a ValueError unless the frame has the session's size and spacing."""
        img = self.session.settings["image"]
        cols, rows = img["size"]
        if pixels.shape != (rows, cols):
            raise ValueError(f"{what}: frame of {pixels.shape[1]}×{pixels.shape[0]} pixels, the "
                             f"session expects {cols}×{rows}")
        want = np.asarray(img["spacing"], dtype=np.float64)
        got = np.asarray(spacing, dtype=np.float64)
        if not np.allclose(got, want, rtol=img["spacing_tolerance"], atol=0.0):
            raise ValueError(f"{what}: pixel spacing ({got[0]:.4g}, {got[1]:.4g}) mm, the "
                             f"session expects ({want[0]:.4g}, {want[1]:.4g}) mm")
        if not np.all(np.isfinite(pixels)):
            raise ValueError(f"{what}: pixels contain NaN or infinite values")

    # ---- registration ----------------------------------------------------------------------

    def warm_start(self, ib_from_if: np.ndarray) -> np.ndarray:
        """The initial ``us2d_from_us3d`` for a frame taken at flange pose ``ib_from_if``."""
        with self._stats_lock:
            ib_from_us3d = self.ib_from_us3d.copy()
        return invert(ib_from_if @ self.session.if_from_us2d) @ ib_from_us3d

    def _outcome(self, request_id, timestamp, status, us2d_from_us3d, ib_from_if,
                 similarity, registration_s) -> Outcome:
        s = self.session
        pb_from_us2d = s.pb_from_ib @ ib_from_if @ s.if_from_us2d
        pb_from_ct = pb_from_us2d @ us2d_from_us3d @ s.us3d_from_ct
        return Outcome(request_id=int(request_id), timestamp=timestamp, status=status,
                       us2d_from_us3d=us2d_from_us3d, ib_from_if=ib_from_if,
                       pb_from_us2d=pb_from_us2d, pb_from_ct=pb_from_ct,
                       entry_pb=apply(pb_from_ct, s.entry_ct)[0],
                       target_pb=apply(pb_from_ct, s.target_ct)[0],
                       similarity=None if similarity is None else float(similarity),
                       registration_s=registration_s)

    def register(self, frame: Frame, pose: Pose) -> Outcome:
        """Register one frame at its pose; the result is in the store when this returns.

        The result is ``ok``, or ``doubtful`` when the consistency check
        (:mod:`.consistency`) doubts it: then it is stored and counted as such
        and the warm start, ``last`` and the check's references stay those of
        the last ``ok`` result.
        """
        with self._lock:
            init = self.warm_start(pose.ib_from_if)
            t0 = time.perf_counter()
            try:
                answer = self.register_fn(frame.pixels, frame.spacing, init)
                us2d_from_us3d = check_rigid(answer[0], "registration result us2d_from_us3d")
                similarity = float(answer[1])
                details = dict(answer[2]) if len(answer) > 2 else {}
            except Exception as exc:
                # The registration refused the frame (image misses the volume, cost too
                # high, ...) or broke: the frame gets an error, the warm start is kept.
                if not isinstance(exc, ValueError):
                    log.exception("register: frame %s", frame.request_id)
                text = " ".join(str(exc).split()) or type(exc).__name__
                return self.fail(frame, f"registration failed: {text}", pose)
            seconds = time.perf_counter() - t0
            doubts = self.consistency.doubts(pose.ib_from_if, pose.timestamp, similarity)
            status = "doubtful" if doubts else "ok"
            out = self._outcome(frame.request_id, frame.timestamp, status, us2d_from_us3d,
                                pose.ib_from_if, similarity, seconds)
            out.pose_request_id = pose.request_id
            out.source = frame.source
            out.details = details
            out.doubts = doubts
            out.latency_s = time.monotonic() - frame.received
            self.store.add_result(
                self.session.checksum, frame.request_id, status,
                error="; ".join(doubts) if doubts else None,
                pose_request_id=pose.request_id, input_checksum=_input_checksum(frame, pose),
                us2d_from_us3d=us2d_from_us3d, ib_from_if=pose.ib_from_if,
                pb_from_ct=out.pb_from_ct, similarity=similarity, registration_s=seconds,
                latency_s=out.latency_s)
            if doubts:
                log.warning("register: frame %s doubtful: %s", frame.request_id,
                            "; ".join(doubts))
            else:
                self.consistency.accept(pose.ib_from_if, pose.timestamp, similarity)
            with self._stats_lock:
                if doubts:
                    self.last_doubtful = out
                    self.counters["doubtful"] += 1
                else:
                    self.ib_from_us3d = (pose.ib_from_if @ self.session.if_from_us2d
                                         @ us2d_from_us3d)
                    self.last = out
                self.counters["registered"] += 1
                self.registration_times.append(seconds)
            return out

    def fail(self, frame: Frame, message: str, pose: Pose | None = None) -> Outcome:
        """Record that ``frame`` could not be registered; returns the error outcome."""
        out = Outcome(request_id=frame.request_id, timestamp=frame.timestamp, status="error",
                      source=frame.source, error=message,
                      pose_request_id=None if pose is None else pose.request_id,
                      latency_s=time.monotonic() - frame.received)
        self.store.add_result(self.session.checksum, frame.request_id, "error", error=message,
                              pose_request_id=out.pose_request_id,
                              input_checksum=_input_checksum(frame, pose),
                              latency_s=out.latency_s)
        with self._stats_lock:
            self.counters["errors"] += 1
        return out

    def drop(self, frame: Frame) -> None:
        """Record that a newer frame replaced ``frame`` before it was registered."""
        self.store.add_result(self.session.checksum, frame.request_id, "dropped",
                              input_checksum=_input_checksum(frame, None))
        with self._stats_lock:
            self.counters["dropped"] += 1

    def reset(self) -> None:
        """Forget the last registration: the next starts from the session's reference.

        The consistency check forgets its references too (the next frame is not
        compared with the poses and similarities before the reset).
        """
        with self._stats_lock:
            self.ib_from_us3d = self.session.ib_from_us3d.copy()
        self.consistency.reset()

    def count(self, key: str, n: int = 1) -> None:
        with self._stats_lock:
            self.counters[key] += n

    def note_sent(self, outcome: Outcome, frame_received: float) -> None:
        """Latency from frame in to transform out, taken once the answer is handed to clients."""
        with self._stats_lock:
            self.latencies.append(time.monotonic() - frame_received)

    def stats(self) -> dict:
        with self._stats_lock:
            lat = list(self.latencies)
            reg = list(self.registration_times)
            counters = dict(self.counters)
            last = None if self.last is None else self.last.to_json()
            doubtful = None if self.last_doubtful is None else self.last_doubtful.to_json()
        return {
            "counters": counters,
            "latency_s": {"n": len(lat), "p50": percentile(lat, 50), "p95": percentile(lat, 95),
                          "max": max(lat) if lat else None},
            "registration_s": {"n": len(reg), "p50": percentile(reg, 50),
                               "p95": percentile(reg, 95)},
            "last_result": last,
            "last_doubtful": doubtful,
            "resumed_from_request": self.resumed_from,
        }


class FrameScheduler:
    """The newest frame wins, per connection; connections take turns; one worker thread.

    Each connection (``Frame.client_id``) has one slot: a frame replaces the
    one still waiting from its connection, which is dropped. The worker takes
    the waiting frame of the connection served longest ago, so several
    clients streaming at once each get their share instead of the last sender
    of every round winning them all. ``publish(outcome, frame)`` is called
    from the worker thread for every registered or failed frame (not for
    dropped ones). ``across_connections`` and ``clock_step_s`` are the pose
    buffer's (:class:`.pairing.PoseBuffer`).
    """

    def __init__(self, engine: Engine, publish: Callable[[Outcome, Frame], None],
                 max_dt_s: float = 0.05, wait_s: float = 0.25,
                 across_connections: bool = False, clock_step_s: float = 1.0):
        self.engine = engine
        self.publish = publish
        self.max_dt_s = float(max_dt_s)
        self.wait_s = float(wait_s)
        self.poses = PoseBuffer(clock_step_s=clock_step_s,
                                across_connections=across_connections)
        self._slots: dict = {}          # client id -> its newest waiting frame
        self._served: dict = {}         # client id -> when the worker last took its frame
        self._slot_cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.busy = False

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="usnav-register", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 30.0) -> None:
        self._stop.set()
        with self._slot_cond:
            self._slot_cond.notify_all()
        with self.poses.cond:
            self.poses.cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def submit_frame(self, frame: Frame) -> None:
        with self._slot_cond:
            replaced = self._slots.get(frame.client_id)
            self._slots[frame.client_id] = frame
            self._slot_cond.notify_all()
        if replaced is not None:
            self.engine.drop(replaced)
        with self.poses.cond:  # a worker waiting for a pose should move on to this frame
            self.poses.cond.notify_all()

    def submit_pose(self, pose: Pose) -> None:
        if self.poses.add(pose):
            self.engine.count("clock_steps")

    def clear_poses(self) -> None:
        """Forget every flange pose received so far (the ``reset`` command)."""
        self.poses.clear()

    def _newer_frame_waiting(self) -> bool:
        with self._slot_cond:
            return bool(self._slots)

    def _pair(self, frame: Frame) -> tuple[Pose | None, str]:
        deadline = time.monotonic() + self.wait_s
        with self.poses.cond:
            while True:
                pose, newest = self.poses.nearest(frame.timestamp, frame.client_id)
                if pose is not None and abs(pose.timestamp - frame.timestamp) <= self.max_dt_s:
                    return pose, ""
                remaining = deadline - time.monotonic()
                later_possible = newest < frame.timestamp + self.max_dt_s
                if (remaining <= 0 or not later_possible or self._stop.is_set()
                        or self._newer_frame_waiting()):
                    break
                self.poses.cond.wait(remaining)
            others = pose is None and self.poses.others_have_poses(frame.client_id)
        if pose is None:
            return None, "no flange pose (TRANSFORM) received yet" + (
                " on this frame's connection (poses of other connections are not used: "
                "pairing.across_connections is false)" if others else "")
        dt = abs(pose.timestamp - frame.timestamp)
        return None, (f"no flange pose within {1000 * self.max_dt_s:g} ms of the frame "
                      f"(nearest is {1000 * dt:.0f} ms away)")

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._slot_cond:
                while not self._slots and not self._stop.is_set():
                    self._slot_cond.wait(0.5)
                frame = None
                if self._slots:
                    client = min(self._slots, key=lambda c: self._served.get(c, -1.0))
                    frame = self._slots.pop(client)
                    self._served[client] = time.monotonic()
                    if len(self._served) > 1024:  # connections come and go: forget old ones
                        keep = sorted(self._served, key=self._served.get)[-256:]
                        self._served = {c: self._served[c] for c in keep}
            if frame is None:
                continue
            self.busy = True
            try:
                pose, why = self._pair(frame)
                if pose is None and self._newer_frame_waiting():
                    self.engine.drop(frame)
                    continue
                if pose is None:
                    outcome = self.engine.fail(frame, why)
                else:
                    outcome = self.engine.register(frame, pose)
                self.publish(outcome, frame)
            except Exception:  # never let one frame stop the worker
                log.exception("register: frame %s failed", frame.request_id)
            finally:
                self.busy = False
