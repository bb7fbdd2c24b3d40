"""A small OpenIGTLink client that keeps every message it receives, with its arrival time.

pyigtl's ``OpenIGTLinkClient`` keeps only the newest message per device name
and polls its socket every 10 ms, which hides how many answers came and when.
The benchmark and the tests need both, so this client reads on its own
thread with :class:`~fusion.service.protocol.FrameDecoder` (CRC checked) and
records ``(perf_counter time, message)`` for each message. The reader waits
on a selector, never by changing the socket's timeout: that timeout is
shared with :meth:`RecordingClient.send`, whose ``sendall`` of a large frame
may legitimately wait for the server to read.
"""

from __future__ import annotations

import json
import selectors
import socket
import threading
import time
from collections.abc import Callable

from fusion.service.protocol import FrameDecoder, ProtocolError, RawMessage, parse_string

__all__ = ["RecordingClient"]


class RecordingClient:
    """Connect to ``(host, port)``; :meth:`send` raw bytes; :meth:`wait_for` a message."""

    def __init__(self, host: str, port: int, timeout: float = 10.0):
        # ``timeout`` bounds connecting and each ``send`` (sendall's whole duration).
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.received: list[tuple[float, RawMessage]] = []
        self.errors: list[ProtocolError] = []
        self.closed_by_peer = False
        self._cond = threading.Condition()
        self._decoder = FrameDecoder(1 << 30)
        self._stop = False
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        sel = selectors.DefaultSelector()
        try:
            sel.register(self.sock, selectors.EVENT_READ)
        except (OSError, ValueError):
            sel.close()
            return
        try:
            self._read_loop(sel)
        finally:
            sel.close()

    def _read_loop(self, sel: selectors.BaseSelector) -> None:
        while not self._stop:
            try:
                if not sel.select(timeout=0.2):
                    continue  # nothing yet: look at _stop again
                data = self.sock.recv(1 << 20)  # readable: returns at once
            except (BlockingIOError, InterruptedError, TimeoutError):
                continue
            except (OSError, ValueError):
                data = b""
            now = time.perf_counter()
            with self._cond:
                if not data:
                    self.closed_by_peer = True
                    self._cond.notify_all()
                    return
                for item in self._decoder.feed(data):
                    if isinstance(item, RawMessage):
                        self.received.append((now, item))
                    else:
                        self.errors.append(item)
                self._cond.notify_all()

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def wait_for(self, predicate: Callable[[RawMessage], bool], timeout: float = 10.0,
                 start: int = 0) -> RawMessage | None:
        """The first message from index ``start`` on that satisfies ``predicate``, or None."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for _, msg in self.received[start:]:
                    if predicate(msg):
                        return msg
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self.closed_by_peer:
                    return None
                self._cond.wait(remaining)

    def wait_count(self, predicate: Callable[[RawMessage], bool], n: int,
                   timeout: float = 10.0) -> int:
        """Wait until ``n`` messages satisfy ``predicate`` (or the timeout); returns the count."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                count = sum(1 for _, m in self.received if predicate(m))
                remaining = deadline - time.monotonic()
                if count >= n or remaining <= 0 or self.closed_by_peer:
                    return count
                self._cond.wait(remaining)

    def strings(self, device: str) -> list[dict]:
        """The JSON documents of the STRING messages from ``device`` received so far."""
        with self._cond:
            msgs = [m for _, m in self.received
                    if m.header.message_type == "STRING" and m.header.device_name == device]
        return [json.loads(parse_string(m)) for m in msgs]

    def close(self) -> None:
        self._stop = True
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()
        self._thread.join(2.0)

    def __enter__(self) -> RecordingClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
