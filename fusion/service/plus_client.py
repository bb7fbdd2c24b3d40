"""Frames from PlusServer: one OpenIGTLink client per PLUS source, reconnecting, deduplicating.

PlusServer (the PLUS toolkit's OpenIGTLink server; Lasso et al., "PLUS:
open-source toolkit for ultrasound-guided intervention systems", IEEE TBME
61(10), 2014) is the OpenIGTLink *server* of a tracked ultrasound set-up: it
streams to every client that connects, for each tracked frame, an IMAGE
(device e.g. ``Image_Reference``; its matrix is the image's pose in the
reference frame, the pixel spacing in its columns) and one TRANSFORM per
transform it is configured to send (``ProbeToReference``,
``StylusToReference``, ...), all with the frame's timestamp. So the service
connects to it as a client, :class:`PlusClient`, one per source (``usnav
serve --plus HOST:PORT``, repeatable):

- it takes two devices by name: IMAGE of ``image_device`` (``""``: any) and
  TRANSFORM of ``pose_device`` (the flange pose: the user's choice, there is
  no default among the several PLUS sends); the others are counted
  (``ignored``) and dropped, neither passed on nor stored as rejected;
- it reconnects: a refused or lost connection is tried again after
  ``retry_s``, doubled up to ``max_retry_s`` while it keeps failing (back to
  ``retry_s`` once a connection delivered a message); a connection that
  completes no message for ``idle_timeout_s``, stalls mid-message for
  ``body_timeout_s`` or loses its framing is closed and made again;
- it never passes a message on twice: ``(type, device, timestamp, SHA-256 of
  the content)`` of the last ``remember`` messages is kept across reconnects,
  and a message seen before (a PlusServer restarted and re-sending, a replay
  overlapping) is counted (``duplicates``) and dropped;
- each source has a connection id of its own, negative (a listening
  client's are ≥ 1) and constant over its reconnects, so that the service's
  per-connection pairing (:mod:`.pairing`) pairs a PLUS frame with that
  source's poses only.

The handler hooks are :class:`~fusion.service.igtl_server.IGTLServer`'s:
``on_connect(conn)``, ``on_message(conn, RawMessage)``, ``on_error(conn,
ProtocolError)``, ``on_disconnect(conn, pending)``, with ``conn`` a
:class:`PlusConnection`; they are called from the client's own thread, and
an exception they raise is logged, never stops the client. Nothing is sent
to PlusServer.
"""

from __future__ import annotations

import hashlib
import logging
import selectors
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

from fusion.service.protocol import (
    DEFAULT_MAX_BODY_BYTES,
    FrameDecoder,
    MessageError,
    ProtocolError,
    RawMessage,
    content_of,
)

__all__ = ["PlusConnection", "PlusClient", "parse_plus_address", "make_plus_clients"]

log = logging.getLogger(__name__)

_READ_CHUNK = 1 << 20


def parse_plus_address(text: str, what: str = "--plus") -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6) as ``(host, port)``; ValueError naming ``what``."""
    value = str(text).strip()
    host, sep, port_text = value.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host or not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ValueError(f"{what}: expected HOST:PORT of a PlusServer (e.g. 127.0.0.1:18944), "
                         f"got {text!r}")
    return host, int(port_text)


@dataclass(frozen=True)
class PlusConnection:
    """One PLUS source as the handler sees it: ``id`` (negative), ``name`` ``plus:HOST:PORT``."""

    id: int
    name: str
    host: str
    port: int


class PlusClient:
    """Connect to the PlusServer at ``(host, port)``; :meth:`start`, :meth:`stop`, status."""

    def __init__(self, handler, host: str, port: int, connection_id: int, *,
                 pose_device: str, image_device: str = "",
                 max_body_bytes: int = DEFAULT_MAX_BODY_BYTES, idle_timeout_s: float = 30.0,
                 body_timeout_s: float = 5.0, retry_s: float = 0.25, max_retry_s: float = 5.0,
                 connect_timeout_s: float = 2.0, remember: int = 16384):
        if connection_id >= 0:
            raise ValueError(f"connection_id: expected a negative id, got {connection_id}")
        if not pose_device:
            raise ValueError("pose_device: name the flange pose's TRANSFORM device (PlusServer "
                             "sends several, e.g. ProbeToReference)")
        self.handler = handler
        self.conn = PlusConnection(int(connection_id), f"plus:{host}:{int(port)}", host,
                                   int(port))
        self.image_device, self.pose_device = str(image_device), str(pose_device)
        self.max_body_bytes = int(max_body_bytes)
        self.idle_timeout_s, self.body_timeout_s = float(idle_timeout_s), float(body_timeout_s)
        self.retry_s, self.max_retry_s = float(retry_s), float(max_retry_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.remember = int(remember)
        self._seen: OrderedDict[bytes, None] = OrderedDict()
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self.connected = False
        self.counts = {"connections": 0, "messages": 0, "ignored": 0, "duplicates": 0,
                       "errors": 0}
        self.last_error: str | None = None

    @property
    def id(self) -> int:
        return self.conn.id

    @property
    def address(self) -> str:
        return f"{self.conn.host}:{self.conn.port}"

    # ---- lifecycle -------------------------------------------------------------------------

    def start(self) -> PlusClient:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"usnav-{self.conn.name}",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def wait_connected(self, connections: int = 1, timeout: float = 10.0) -> bool:
        """Wait until connected for the ``connections``-th time (or the timeout)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not (self.connected and self.counts["connections"] >= connections):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)
            return True

    def status(self) -> dict:
        with self._cond:
            return {"address": self.address, "id": self.id, "connected": self.connected,
                    "image_device": self.image_device, "pose_device": self.pose_device,
                    **self.counts, "last_error": self.last_error}

    # ---- the loop (client thread) ----------------------------------------------------------

    def _run(self) -> None:
        delay = self.retry_s
        reported = False  # one warning per outage, not one per attempt
        while not self._stop.is_set():
            try:
                sock = socket.create_connection((self.conn.host, self.conn.port),
                                                timeout=self.connect_timeout_s)
            except OSError as exc:
                why = exc.strerror or type(exc).__name__
                self._note_error(f"cannot connect to {self.address} ({why})")
                (log.debug if reported else log.warning)(
                    "plus: cannot connect to %s (%s); retrying in %.2g s", self.address, why,
                    delay)
                reported = True
                self._stop.wait(delay)
                delay = min(2 * delay, self.max_retry_s)
                continue
            reported = False
            got, pending = self._serve(sock)
            self._call("on_disconnect", self.conn, pending)
            if not self._stop.is_set():
                log.warning("plus: %s went away; reconnecting", self.address)
            if got:
                delay = self.retry_s
            self._stop.wait(delay)
            delay = delay if got else min(2 * delay, self.max_retry_s)

    def _serve(self, sock: socket.socket) -> tuple[bool, str | None]:
        """Read one connection until it ends; (whether a message came, what was cut off)."""
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
        sock.setblocking(False)
        with self._cond:
            self._sock = sock
            self.connected = True
            self.counts["connections"] += 1
            self._cond.notify_all()
        log.info("plus: connected to %s", self.address)
        self._call("on_connect", self.conn)
        decoder = FrameDecoder(self.max_body_bytes)
        sel = selectors.DefaultSelector()
        sel.register(sock, selectors.EVENT_READ)
        got = False
        last_message = message_started = time.monotonic()
        try:
            while not self._stop.is_set():
                if sel.select(timeout=0.25):
                    try:
                        data = sock.recv(_READ_CHUNK)
                    except (BlockingIOError, InterruptedError):
                        continue
                    except OSError:
                        data = b""
                    if not data:
                        return got, decoder.pending_description if decoder.pending else None
                    was_pending = decoder.pending
                    items = decoder.feed(data)
                    now = time.monotonic()
                    if items:
                        last_message = now
                    if decoder.pending and (items or not was_pending):
                        message_started = now
                    for item in items:
                        if isinstance(item, ProtocolError):
                            self._error(item)
                            if item.fatal:
                                return got, None
                        else:
                            got = True
                            self._take(item)
                problem = self._timeout(decoder, last_message, message_started)
                if problem:
                    self._error(ProtocolError(problem, fatal=True))
                    return got, None
            return got, None
        finally:
            sel.close()
            with self._cond:
                self._sock = None
                self.connected = False
                self._cond.notify_all()
            sock.close()

    def _timeout(self, decoder: FrameDecoder, last_message: float,
                 message_started: float) -> str | None:
        now = time.monotonic()
        if decoder.pending and now - message_started > self.body_timeout_s:
            return (f"{self.address}: message not complete {self.body_timeout_s:g} s after its "
                    f"first byte ({decoder.pending_description}); reconnecting")
        if not decoder.pending and now - last_message > self.idle_timeout_s:
            return (f"{self.address}: no message for {self.idle_timeout_s:g} s "
                    "(igtl.idle_timeout_s); reconnecting")
        return None

    def _take(self, raw: RawMessage) -> None:
        h = raw.header
        wanted = ((h.message_type == "IMAGE"
                   and (not self.image_device or h.device_name == self.image_device))
                  or (h.message_type == "TRANSFORM" and h.device_name == self.pose_device))
        if not wanted:
            self._bump("ignored")
            return
        try:
            content = content_of(raw)
        except MessageError:
            content = raw.body  # the handler rejects it; its bytes still identify it
        key = hashlib.sha256(f"{h.message_type}\0{h.device_name}\0{h.timestamp!r}\0".encode()
                             + content).digest()
        with self._cond:
            duplicate = key in self._seen
            if not duplicate:
                self._seen[key] = None
                if len(self._seen) > self.remember:
                    self._seen.popitem(last=False)
            self.counts["duplicates" if duplicate else "messages"] += 1
        if duplicate:
            log.info("plus: %s: %s %r at %.6f seen before; not processed again", self.address,
                     h.message_type, h.device_name, h.timestamp)
            return
        self._call("on_message", self.conn, raw)

    def _error(self, error: ProtocolError) -> None:
        self._note_error(error.message)
        self._bump("errors")
        self._call("on_error", self.conn, error)

    def _note_error(self, text: str) -> None:
        with self._cond:
            self.last_error = text

    def _bump(self, key: str) -> None:
        with self._cond:
            self.counts[key] += 1

    def _call(self, name: str, *args) -> None:
        hook = getattr(self.handler, name, None)
        if hook is None:
            return
        try:
            hook(*args)
        except Exception:  # a handler bug must not stop the client
            log.exception("plus: %s raised", name)


def make_plus_clients(handler, addresses: Sequence, settings: dict,
                      image_device: str | None = None,
                      pose_device: str | None = None) -> list[PlusClient]:
    """One :class:`PlusClient` per address (``"HOST:PORT"`` or ``(host, port)``), ids −1, −2, ...

    The devices are ``image_device`` / ``pose_device`` when given, else the
    session's ``pairing.image_device`` / ``pairing.pose_device``; with no pose
    device from either, ValueError (PlusServer sends several transforms and
    only the user knows which is the flange pose). Limits and timeouts are
    the session's ``igtl`` settings.
    """
    if not addresses:
        return []
    sources: list[tuple[str, int]] = []
    for address in addresses:
        host, port = (parse_plus_address(address) if isinstance(address, str)
                      else (str(address[0]), int(address[1])))
        if (host, port) in sources:
            raise ValueError(f"--plus: {host}:{port} given twice")
        sources.append((host, port))
    pairing, igtl = settings["pairing"], settings["igtl"]
    image = pairing["image_device"] if image_device is None else image_device
    pose = pairing["pose_device"] if pose_device is None else pose_device
    if not pose:
        raise ValueError("--plus-pose: name the flange pose's TRANSFORM device among those "
                         "PlusServer sends (e.g. ProbeToReference), or set pairing.pose_device "
                         "in the session settings")
    for name, value in (("--plus-image", image), ("--plus-pose", pose)):
        if len(str(value).encode("utf-8")) > 20:
            raise ValueError(f"{name}: {value!r} is longer than an OpenIGTLink device name "
                             "(20 bytes)")
    clients = []
    for k, (host, port) in enumerate(sources):
        clients.append(PlusClient(handler, host, port, -(k + 1), pose_device=pose,
                                  image_device=image, max_body_bytes=igtl["max_body_bytes"],
                                  idle_timeout_s=igtl["idle_timeout_s"],
                                  body_timeout_s=igtl["body_timeout_s"]))
    return clients
