"""A stand-in PlusServer: an OpenIGTLink server on loopback replaying tracked frames.

PlusServer streams, for each tracked frame, an IMAGE (``Image_Reference``:
the pixels in their own scalar type, the matrix the image's pose in the
reference frame with the pixel spacing in its columns) followed by one
TRANSFORM per configured transform (``ProbeToReference``, ...), all stamped
with the frame's time, to every connected client. :class:`PlusReplayServer`
does the same with a list of :class:`ReplayFrame`, at ``rate_hz`` or at the
pace of the frames' own timestamps, and can be stopped and started again on
the same port (PlusServer going away and coming back), resuming where it
stopped and, with ``resend``, sending the last frames again, byte for byte
(what the service must recognise and not process twice).

While no client is connected it holds the replay (``hold_without_client``),
so every frame of the recording reaches a client once and the tests can
count them; :attr:`PlusReplayServer.sent` lists the frames (indices) sent
to at least one client, repeats included.

Where the frames come from:

- :func:`frames_from_case`: the simulated operating-room case
  (:mod:`fusion.phantoms.service_case`), whose answers have a ground truth;
  the flange pose goes out as ``pose_device`` beside a second transform the
  service must ignore;
- :func:`frames_from_sequence`: a PLUS recording (:func:`calib.io.read_sequence`),
  each ``XToTrackerTransform`` sent as ``XToReference`` when the recording
  has a ``ReferenceToTrackerTransform`` (as PlusServer sends them), the
  image's matrix ``ProbeToReference @ ImageToProbe`` when the calibration is
  given; only transforms whose status is OK are sent.
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from calib import transforms as tf
from fusion.service.protocol import pack_image, pack_transform

__all__ = ["ReplayFrame", "PlusReplayServer", "frames_from_case", "frames_from_sequence"]

log = logging.getLogger(__name__)


@dataclass
class ReplayFrame:
    """One tracked frame: pixels (rows, columns), IJK → reference, its time, its TRANSFORMs."""

    pixels: np.ndarray
    image_to_reference: np.ndarray
    timestamp: float
    transforms: dict[str, np.ndarray] = field(default_factory=dict)


def frames_from_case(case, if_from_us2d: np.ndarray, pose_device: str = "ProbeToReference",
                     other_device: str | None = "StylusToReference") -> list[ReplayFrame]:
    """The frames of a :class:`~fusion.phantoms.service_case.ServiceCase`, PLUS-like.

    The IMAGE's matrix places the frame by the flange pose and the probe
    calibration ``if_from_us2d``; ``other_device`` (None: none) is a second,
    unrelated TRANSFORM, as PlusServer sends every tool it tracks.
    """
    out = []
    for f in case.frames:
        scale = np.diag([f.spacing[0], f.spacing[1], 1.0, 1.0])
        transforms = {pose_device: f.ib_from_if}
        if other_device:
            transforms[other_device] = tf.make_transform(None, [10.0, 20.0, 30.0 + f.time_s])
        out.append(ReplayFrame(np.asarray(f.pixels), f.ib_from_if @ if_from_us2d @ scale,
                               float(f.time_s), transforms))
    return out


def frames_from_sequence(seq, image_to_probe: np.ndarray | None = None,
                         reference: str = "Reference") -> list[ReplayFrame]:
    """The frames of a PLUS :class:`~calib.io.TrackedSequence` as PlusServer would send them."""
    tools = {k[:-len("ToTrackerTransform")]: v for k, v in seq.transforms.items()
             if k.endswith("ToTrackerTransform")}
    ref = tools.pop(reference, None)
    ref_status = seq.statuses.get(f"{reference}ToTrackerTransform")
    out = []
    for i, pixels in enumerate(seq.frames):
        transforms = {}
        for tool, m in tools.items():
            if str(seq.statuses[f"{tool}ToTrackerTransform"][i]) != "OK":
                continue
            if ref is None:
                transforms[f"{tool}ToTracker"] = m[i]
            elif str(ref_status[i]) == "OK":
                transforms[f"{tool}To{reference}"] = tf.invert(ref[i]) @ m[i]
        probe = transforms.get(f"ProbeTo{reference}", transforms.get("ProbeToTracker"))
        if image_to_probe is not None and probe is not None:
            image = probe @ np.asarray(image_to_probe, dtype=np.float64)
        else:
            image = np.diag([seq.spacing[0], seq.spacing[1], 1.0, 1.0])
        t = float(seq.timestamps[i]) if np.isfinite(seq.timestamps[i]) else i / 10.0
        out.append(ReplayFrame(np.asarray(pixels), image, t, transforms))
    return out


class PlusReplayServer:
    """Replay ``frames`` to every client of ``(host, port)``; :meth:`start`, :meth:`stop`.

    Header timestamps are ``time_offset`` + the frame's (default: the first
    frame at construction time, as PlusServer stamps in UTC), fixed for the
    server's life so that a frame sent again is the same message.
    """

    def __init__(self, frames: list[ReplayFrame], host: str = "127.0.0.1", port: int = 0,
                 rate_hz: float | None = 10.0, image_device: str = "Image_Reference",
                 time_offset: float | None = None, hold_without_client: bool = True):
        if not frames:
            raise ValueError("frames: the replay needs at least one frame")
        if rate_hz is not None and not rate_hz > 0:
            raise ValueError(f"rate_hz: expected a positive rate or None, got {rate_hz!r}")
        self.frames = frames
        self.host, self.port = host, int(port)
        self.rate_hz = rate_hz
        self.image_device = image_device
        self.time_offset = (time.time() - frames[0].timestamp if time_offset is None
                            else float(time_offset))
        self.hold_without_client = bool(hold_without_client)
        self.next = 0  # the frame the replay sends next
        self.sent: list[int] = []
        self.sent_at: list[float] = []  # perf_counter time each of ``sent`` went out
        self.accepted_at: list[float] = []  # perf_counter time of each client connection
        self.started_at: list[float] = []  # perf_counter time of each start (listening)
        self.stopped_at: list[float] = []  # perf_counter time of each stop
        self.starts = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._listener: socket.socket | None = None

    @property
    def address(self) -> tuple[str, int]:
        return self.host, self.port

    @property
    def done(self) -> bool:
        return self.next >= len(self.frames)

    def timestamp(self, index: int) -> float:
        """The header timestamp frame ``index`` goes out with."""
        return self.time_offset + self.frames[index].timestamp

    def messages(self, index: int) -> bytes:
        """Frame ``index`` as PlusServer sends it: IMAGE first, then its TRANSFORMs."""
        f, ts = self.frames[index], self.timestamp(index)
        parts = [pack_image(self.image_device, f.pixels, f.image_to_reference, ts)]
        parts += [pack_transform(name, m, ts) for name, m in f.transforms.items()]
        return b"".join(parts)

    def start(self, resend: int = 0) -> tuple[str, int]:
        """Listen (on the same port as before after a stop) and replay from where it stopped.

        ``resend`` frames before that point are sent again first.
        """
        if self._thread is not None:
            raise ValueError("replay: already started")
        self.next = max(0, self.next - int(resend))
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((self.host, self.port))
        listener.listen(8)
        listener.setblocking(False)
        self._listener = listener
        self.port = listener.getsockname()[1]
        self._stop.clear()
        self.starts += 1
        self.started_at.append(time.perf_counter())
        self._thread = threading.Thread(target=self._run, name="plus-replay", daemon=True)
        self._thread.start()
        return self.address

    def stop(self, timeout: float = 5.0) -> None:
        """Close the listener and every client (PlusServer going away)."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout)
        self._thread = None
        self.stopped_at.append(time.perf_counter())

    def restart(self, down_s: float = 0.3, resend: int = 0) -> None:
        self.stop()
        time.sleep(down_s)
        self.start(resend)

    def wait_done(self, timeout: float = 60.0) -> bool:
        """Wait until every frame has been sent (or the timeout)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self.done:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def wait_sent(self, n: int, timeout: float = 60.0) -> bool:
        """Wait until ``n`` frames have been sent since construction (repeats count)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while len(self.sent) < n:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def __enter__(self) -> PlusReplayServer:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- the loop (replay thread) ----------------------------------------------------------

    def _interval(self, index: int) -> float:
        if self.rate_hz is not None or index == 0:
            return 0.0 if self.rate_hz is None else 1.0 / self.rate_hz
        dt = self.frames[index].timestamp - self.frames[index - 1].timestamp
        return float(min(max(dt, 0.0), 1.0))

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._listener, selectors.EVENT_READ, None)
        clients: list[socket.socket] = []
        due = time.monotonic()
        try:
            while not self._stop.is_set():
                wait = 0.1 if self.done else max(0.0, min(due - time.monotonic(), 0.1))
                for key, _ in sel.select(timeout=wait):
                    if key.data is None:
                        self._accept(sel, clients)
                    elif not self._drain(key.fileobj):
                        self._drop(sel, clients, key.fileobj)
                if self.done:
                    continue  # all sent: stay up and idle, as PlusServer would
                if self.hold_without_client and not clients:
                    due = time.monotonic()  # paused: the replay resumes with the next client
                    continue
                if time.monotonic() < due:
                    continue
                index = self.next
                data = self.messages(index)
                delivered, t_sent = 0, time.perf_counter()
                for sock in list(clients):
                    try:
                        sock.sendall(data)
                        delivered += 1
                    except OSError:
                        self._drop(sel, clients, sock)
                with self._cond:
                    self.next = index + 1
                    if delivered:
                        self.sent.append(index)
                        self.sent_at.append(t_sent)
                    self._cond.notify_all()
                if not self.done:
                    due += self._interval(self.next)
        finally:
            for sock in clients:
                try:
                    sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                sock.close()
            sel.close()
            self._listener.close()
            self._listener = None

    def _accept(self, sel, clients) -> None:
        try:
            sock, _ = self._listener.accept()
        except (BlockingIOError, OSError):
            return
        sock.setblocking(True)
        sock.settimeout(5.0)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        clients.append(sock)
        sel.register(sock, selectors.EVENT_READ, "client")
        self.accepted_at.append(time.perf_counter())

    @staticmethod
    def _drain(sock) -> bool:
        """Read (and ignore) what a client sends; False when it has gone."""
        try:
            return bool(sock.recv(65536))
        except (BlockingIOError, TimeoutError):
            return True
        except OSError:
            return False

    @staticmethod
    def _drop(sel, clients, sock) -> None:
        if sock in clients:
            clients.remove(sock)
            try:
                sel.unregister(sock)
            except (KeyError, ValueError):
                pass
            sock.close()
