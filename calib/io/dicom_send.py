"""C-STORE of archived DICOM files to a storage node, never losing one when the node is down.

:class:`CStoreSender` runs one thread holding one association (pynetdicom)
to ``HOST:PORT[:AET]`` (:func:`parse_node`) and sends the files it is given,
in order. A file leaves the queue only when the node acknowledged it
(status success or warning); then ``on_sent(path)`` is called, which the
archive turns into a ``sent`` line of its journal. When the node cannot be
reached, or an association breaks, the sender waits (0.5 s, doubling up to
``max_backoff_s``) and tries again, with the file still at the head of the
queue; frames keep coming into the queue meanwhile. A file the node refuses
(a failure status, or no accepted presentation context) is tried
``refusals`` times, then left unsent (it stays queued in the archive for the
next run) and reported. :meth:`CStoreSender.close` waits a bounded time
for the queue to drain.

A frame whose acknowledgement was lost (the connection broke after the node
stored it) is sent again: delivery is at least once, and both copies carry
the same SOP Instance UID.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from calib.io.dicom_frames import US_IMAGE_STORAGE

__all__ = ["DicomNode", "parse_node", "CStoreSender"]

_AET_CHARS = set(" !\"#$%&'()*+,-./0123456789:;<=>?@ABCDEFGHIJKLMNOPQRSTUVWXYZ[]^_`abcdefghijklmnop"
                 "qrstuvwxyz{|}~")


@dataclass(frozen=True)
class DicomNode:
    """A DICOM storage node: host, port, called AE title."""

    host: str
    port: int
    aet: str = "ANY-SCP"

    def key(self) -> str:
        """``HOST:PORT:AET``, the name under which the journal records what it acknowledged."""
        return f"{self.host}:{self.port}:{self.aet}"


def parse_node(text: str, name: str = "--send") -> DicomNode:
    """``HOST:PORT`` or ``HOST:PORT:AET`` (called AE title, default ``ANY-SCP``)."""
    parts = str(text).strip().split(":")
    if len(parts) not in (2, 3) or not parts[0]:
        raise ValueError(f"{name}: expected HOST:PORT or HOST:PORT:AET, got {text!r}")
    try:
        port = int(parts[1])
    except ValueError:
        port = -1
    if not 1 <= port <= 65535:
        raise ValueError(f"{name}: port must be a number from 1 to 65535, got {parts[1]!r}")
    aet = parts[2].strip() if len(parts) == 3 else "ANY-SCP"
    if not aet or len(aet) > 16 or not set(aet) <= _AET_CHARS or "\\" in aet:
        raise ValueError(f"{name}: AE title must be 1 to 16 ASCII characters, got {aet!r}")
    return DicomNode(parts[0], port, aet)


def _success(status) -> bool:
    value = getattr(status, "Status", None)
    return value is not None and (value == 0x0000 or value in (0x0107, 0x0116)
                                  or 0xB000 <= value <= 0xBFFF)


class CStoreSender:
    """Send files to ``node`` from a background thread; see the module's docstring.

    ``on_sent(path)`` is called (in the sender's thread) for each
    acknowledged file, ``on_message(text)`` for each line worth telling the
    user (the node is down, back, refused a file).
    """

    def __init__(self, node: DicomNode, on_sent: Callable[[Path], None] | None = None, *,
                 on_message: Callable[[str], None] | None = None, calling_aet: str = "USNAV",
                 timeout_s: float = 5.0, max_backoff_s: float = 4.0, refusals: int = 3):
        self.node = node
        self.on_sent = on_sent or (lambda path: None)
        self.on_message = on_message or (lambda text: None)
        self.calling_aet, self.timeout_s = calling_aet, float(timeout_s)
        self.max_backoff_s, self.refusals = float(max_backoff_s), int(refusals)
        self.sent = 0
        self.refused: list[Path] = []
        self._queue: collections.deque[Path] = collections.deque()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._busy = False
        self._assoc = None
        self._ae = None
        self._backoff, self._down_since, self._failures = 0.5, None, 0
        self._thread = threading.Thread(target=self._run, name="usnav-c-store", daemon=True)

    # ------------------------------------------------------------ caller's side

    def start(self) -> CStoreSender:
        self._thread.start()
        return self

    def put(self, path) -> None:
        """Queue ``path`` for sending (after everything queued before it)."""
        with self._cond:
            self._queue.append(Path(path))
            self._cond.notify_all()

    @property
    def queued(self) -> int:
        """Files not yet acknowledged (the one being sent included)."""
        with self._cond:
            return len(self._queue)

    def drain(self, timeout_s: float) -> bool:
        """Wait until every queued file is acknowledged or refused; False on ``timeout_s``."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while self._queue and self._thread.is_alive():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.2))
        return True

    def close(self, wait_s: float = 0.0) -> int:
        """Drain for up to ``wait_s`` seconds, stop the thread; returns the files left unsent."""
        if self._thread.is_alive():
            self.drain(wait_s)
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(self.timeout_s * 3 + 1)
        self._release()
        return self.queued

    # ------------------------------------------------------------ the thread

    def _make_ae(self):
        from pydicom.uid import ExplicitVRLittleEndian, ImplicitVRLittleEndian
        from pynetdicom import AE

        ae = AE(ae_title=self.calling_aet)
        ae.add_requested_context(US_IMAGE_STORAGE, [ExplicitVRLittleEndian,
                                                    ImplicitVRLittleEndian])
        ae.acse_timeout = ae.dimse_timeout = ae.network_timeout = self.timeout_s
        ae.connection_timeout = self.timeout_s
        return ae

    def _associate(self) -> bool:
        if self._assoc is not None and self._assoc.is_established:
            return True
        self._release()
        if self._ae is None:
            self._ae = self._make_ae()
        assoc = self._ae.associate(self.node.host, self.node.port, ae_title=self.node.aet)
        if not assoc.is_established:
            return False
        self._assoc = assoc
        return True

    def _release(self) -> None:
        assoc, self._assoc = self._assoc, None
        if assoc is not None and assoc.is_established:
            try:
                assoc.release()
            except Exception:  # noqa: BLE001 - a broken link is aborted below
                assoc.abort()

    def _wait(self, seconds: float) -> None:
        self._stop.wait(seconds)

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                while not self._queue and not self._stop.is_set():
                    self._cond.wait(0.5)
                if self._stop.is_set():
                    break
                path = self._queue[0]
            try:
                self._send_head(path)
            except Exception as exc:  # noqa: BLE001 - the thread must not die with frames queued
                self._release()
                self.on_message(f"{self.node.key()}: {type(exc).__name__}: "
                                f"{' '.join(str(exc).split())[:160]}; retrying")
                self._back_off()
        self._release()

    def _back_off(self) -> None:
        self._wait(self._backoff)
        self._backoff = min(self._backoff * 2, self.max_backoff_s)

    def _send_head(self, path: Path) -> None:
        """One attempt at the file at the head of the queue."""
        if not path.is_file():
            self._pop(path, f"{path}: vanished from the archive before it was sent")
            return
        if not self._associate():
            if self._down_since is None:
                self._down_since = time.monotonic()
                self.on_message(f"{self.node.key()}: no association (node down?); the frames "
                                f"stay queued, retrying")
            self._back_off()
            return
        if self._down_since is not None:
            self.on_message(f"{self.node.key()}: association established after "
                            f"{time.monotonic() - self._down_since:.1f} s")
            self._down_since = None
        self._backoff = 0.5
        why = None
        try:
            status = self._assoc.send_c_store(path)
        except ValueError as exc:  # no accepted presentation context, unreadable file
            status, why = None, " ".join(str(exc).split())[:160]
        except (RuntimeError, OSError) as exc:  # the association dropped under us
            self._release()
            self.on_message(f"{self.node.key()}: association lost ({exc}); retrying")
            return
        if status is not None and _success(status):
            with self._cond:
                self._queue.popleft()
                self.sent += 1
                self._cond.notify_all()
            self._failures = 0
            self.on_sent(path)
            return
        if status is not None and getattr(status, "Status", None) is None:
            self._release()  # timeout, abort or an invalid answer: the link is gone
            self._back_off()
            return
        self._failures += 1
        if self._failures < self.refusals:
            self._back_off()
            return
        code = getattr(status, "Status", None)
        reason = why or (f"status 0x{code:04X}" if code is not None else "refused")
        self.refused.append(path)
        self._pop(path, f"{path}: {self.node.key()} refused it {self._failures} times "
                        f"({reason}); it stays unsent in the archive")
        self._failures = 0

    def _pop(self, path: Path, message: str) -> None:
        with self._cond:
            if self._queue and self._queue[0] == path:
                self._queue.popleft()
            self._cond.notify_all()
        self.on_message(message)
