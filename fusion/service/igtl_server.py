"""An OpenIGTLink TCP server for several clients on one selector loop, with bounded buffers.

pyigtl's ``OpenIGTLinkServer`` cannot serve the operating room: it binds to
127.0.0.1 or an interface it looks up by name, serves one client at a time
(``socketserver.TCPServer``), installs SIGTERM/SIGINT handlers that re-raise
the signal, and its handler spins in a 10 ms receive loop after the client
goes. So the loop is written here with :mod:`selectors` (non-blocking
sockets, one thread): any bind address, up to ``max_clients`` clients,
:class:`~fusion.service.protocol.FrameDecoder` per connection (CRC checked,
body size bounded), a timeout for a client that stops mid-message, and an
outgoing buffer per client with a cap, so a client that stops reading is
dropped instead of making the service queue without bound.

Against idle and hostile peers: a message must arrive whole within
``body_timeout_s`` of its first byte (a peer dripping bytes is closed, not
only one that stops), a connection that completes no message for
``idle_timeout_s`` and takes none of the answers sent to it meanwhile is
closed (3D Slicer only listens when PlusServer feeds the frames), one
address holds at most
``max_clients_per_address`` of the ``max_clients`` slots, ``allow`` (IP
addresses and CIDR networks; empty = any) is checked at accept, and with a
``secret`` a client's first message must be the STRING :data:`AUTH_DEVICE`
carrying it (compared in constant time); any other message before that is
answered with an error and the connection closed, and broadcasts go only
to authenticated clients. Other threads
hand messages over with :meth:`IGTLServer.send` / :meth:`IGTLServer.broadcast`;
a socket pair wakes the loop.

The loop calls a handler's ``on_message(client, RawMessage)``,
``on_error(client, ProtocolError)`` and ``on_disconnect(client,
pending)`` (``pending`` describes a message cut off by the disconnect, or is
None), and ``on_authenticated(client, RawMessage)`` after a correct secret.
Exceptions a handler raises are caught and logged: one bad message never
stops the loop.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import selectors
import socket
import threading
import time
from dataclasses import dataclass, field

from fusion.service.protocol import (
    DEFAULT_MAX_BODY_BYTES,
    FrameDecoder,
    MessageError,
    ProtocolError,
    parse_string,
)

__all__ = ["AUTH_DEVICE", "Client", "IGTLServer", "is_loopback", "parse_networks"]

log = logging.getLogger(__name__)

_READ_CHUNK = 1 << 20
AUTH_DEVICE = "usnavAuth"  # the STRING device a client sends the secret on


def parse_networks(values, name: str = "igtl.allow") -> list:
    """IP addresses and CIDR networks (``"10.0.0.0/24"``) as :mod:`ipaddress` networks."""
    if not isinstance(values, list | tuple):
        raise ValueError(f"settings {name}: expected a list of IP addresses or networks, "
                         f"got {values!r}")
    out = []
    for v in values:
        try:
            out.append(ipaddress.ip_network(v.strip(), strict=False))
        except (AttributeError, ValueError):
            raise ValueError(f"settings {name}: {v!r} is not an IP address or network "
                             "(e.g. '127.0.0.1' or '10.0.0.0/24')") from None
    return out


def _peer_ip(host: str):
    """The peer's address, an IPv4-mapped IPv6 one as IPv4; None if it does not parse."""
    try:
        ip = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return None
    if ip.version == 6 and ip.ipv4_mapped is not None:
        return ip.ipv4_mapped
    return ip


def is_loopback(host: str) -> bool:
    """True for a bind address only this machine can reach (127.0.0.0/8, ::1, localhost)."""
    if host.strip().lower() == "localhost":
        return True
    ip = _peer_ip(host.strip())
    return ip is not None and ip.is_loopback


@dataclass(eq=False)
class Client:
    """One connected peer; ``name`` is ``host:port`` as seen by the server, ``host`` its IP."""

    id: int
    sock: socket.socket
    name: str
    decoder: FrameDecoder
    outbuf: bytearray = field(default_factory=bytearray)
    closing: bool = False
    connected_at: float = field(default_factory=time.time)
    host: str = ""
    authenticated: bool = True
    last_message: float = field(default_factory=time.monotonic)  # a whole message completed
    last_delivered: float = field(default_factory=time.monotonic)  # it took bytes we sent
    message_started: float = field(default_factory=time.monotonic)  # first byte of pending one


class IGTLServer:
    """Listens on ``(host, port)`` (``port=0`` picks a free one; see :attr:`address`)."""

    def __init__(self, handler, host: str = "127.0.0.1", port: int = 18944,
                 max_clients: int = 16, max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
                 body_timeout_s: float = 5.0, max_outbuf_bytes: int = 64 * 1024 * 1024,
                 idle_timeout_s: float = 30.0, max_clients_per_address: int = 4,
                 allow=(), secret: str = ""):
        self.handler = handler
        self.host, self.port = host, int(port)
        self.max_clients = int(max_clients)
        self.max_body_bytes = int(max_body_bytes)
        self.body_timeout_s = float(body_timeout_s)
        self.max_outbuf_bytes = int(max_outbuf_bytes)
        self.idle_timeout_s = float(idle_timeout_s)
        self.max_clients_per_address = int(max_clients_per_address)
        self.allow = parse_networks(list(allow))
        self.secret = str(secret or "")
        self._clients: dict[int, Client] = {}
        self._lock = threading.Lock()
        self._next_id = 1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sel: selectors.BaseSelector | None = None
        self._listener: socket.socket | None = None
        self._wake_r = self._wake_w = None
        self.address: tuple[str, int] | None = None

    # ---- lifecycle -------------------------------------------------------------------------

    def start(self) -> tuple[str, int]:
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        listener = socket.socket(family, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((self.host, self.port))
        except OSError as exc:
            listener.close()
            raise ValueError(f"igtl: cannot listen on {self.host}:{self.port} ({exc.strerror})") \
                from None
        listener.listen(16)
        listener.setblocking(False)
        self._listener = listener
        self.address = listener.getsockname()[:2]
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(listener, selectors.EVENT_READ, "listen")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._loop, name="usnav-igtl", daemon=True)
        self._thread.start()
        return self.address

    def stop(self, timeout: float = 5.0) -> None:
        if self._thread is None:
            return
        self._stop.set()
        self._wake()
        self._thread.join(timeout)
        self._thread = None

    @property
    def clients(self) -> list[dict]:
        with self._lock:
            return [{"id": c.id, "peer": c.name, "connected_at": c.connected_at,
                     "authenticated": c.authenticated}
                    for c in self._clients.values()]

    # ---- sending (any thread) --------------------------------------------------------------

    def send(self, client_id: int, data: bytes) -> bool:
        """Queue ``data`` for one client; False if it is gone."""
        with self._lock:
            client = self._clients.get(client_id)
            if client is None or client.closing:
                return False
            self._queue(client, data)
        self._wake()
        return True

    def broadcast(self, data: bytes) -> int:
        """Queue ``data`` for every authenticated client; returns how many."""
        with self._lock:
            clients = [c for c in self._clients.values() if not c.closing and c.authenticated]
            for client in clients:
                self._queue(client, data)
        if clients:
            self._wake()
        return len(clients)

    def close_client(self, client_id: int) -> None:
        """Close a client once what is queued for it has been sent."""
        with self._lock:
            client = self._clients.get(client_id)
            if client is not None:
                client.closing = True
        self._wake()

    def _queue(self, client: Client, data: bytes) -> None:
        if len(client.outbuf) + len(data) > self.max_outbuf_bytes:
            log.warning("igtl: %s does not read its messages (%d bytes queued); dropping it",
                        client.name, len(client.outbuf))
            client.outbuf.clear()
            client.closing = True
            return
        client.outbuf += data

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"\0")
        except (BlockingIOError, OSError):
            pass  # already awake (buffer full) or shutting down

    # ---- the loop (server thread) ----------------------------------------------------------

    def _loop(self) -> None:
        sel = self._sel
        try:
            while not self._stop.is_set():
                for key, mask in sel.select(timeout=0.25):
                    if key.data == "listen":
                        self._accept()
                    elif key.data == "wake":
                        try:
                            while self._wake_r.recv(4096):
                                pass
                        except (BlockingIOError, OSError):
                            pass
                    else:
                        client = key.data
                        if mask & selectors.EVENT_READ:
                            self._read(client)
                        if mask & selectors.EVENT_WRITE and client.id in self._clients:
                            self._flush(client)
                self._housekeeping()
        finally:
            for client in list(self._clients.values()):
                self._drop(client, None)
            sel.close()
            self._listener.close()
            self._wake_r.close()
            self._wake_w.close()

    def _accept(self) -> None:
        try:
            sock, addr = self._listener.accept()
        except (BlockingIOError, OSError):
            return
        ip = _peer_ip(str(addr[0]))
        host = str(addr[0]) if ip is None else str(ip)
        if self.allow and (ip is None or not any(ip in net for net in self.allow
                                                 if net.version == ip.version)):
            log.warning("igtl: refused a connection from %s:%s: not in igtl.allow", host,
                        addr[1])
            sock.close()
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._lock:
            client = Client(self._next_id, sock, f"{addr[0]}:{addr[1]}",
                            FrameDecoder(self.max_body_bytes), host=host,
                            authenticated=not self.secret)
            self._next_id += 1
            live = [c for c in self._clients.values() if not c.closing]
            full = len(live) >= self.max_clients
            crowded = sum(c.host == host for c in live) >= self.max_clients_per_address
            self._clients[client.id] = client
        self._sel.register(sock, selectors.EVENT_READ, client)
        if full or crowded:
            why = (f"the service already has {self.max_clients} clients" if full else
                   f"{host} already has {self.max_clients_per_address} connections "
                   "(igtl.max_clients_per_address)")
            log.warning("igtl: refused %s: %s", client.name, why)
            self._call("on_error", client, ProtocolError(f"{why}; closing", fatal=True))
            client.closing = True
            return
        self._call("on_connect", client)

    def _read(self, client: Client) -> None:
        try:
            data = client.sock.recv(_READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            pending = client.decoder.pending_description if client.decoder.pending else None
            self._drop(client, pending)
            return
        if client.closing:
            return  # draining towards a close: ignore further input
        dec = client.decoder
        was_pending = dec.pending
        items = dec.feed(data)
        now = time.monotonic()
        if items:
            client.last_message = now
        if dec.pending and (items or not was_pending):
            client.message_started = now  # this chunk began the message now pending
        for item in items:
            if isinstance(item, ProtocolError):
                self._call("on_error", client, item)
                if item.fatal or not client.authenticated:
                    client.closing = True
                    break
            elif self._admit(client, item):
                self._call("on_message", client, item)
            elif client.closing:
                break

    def _admit(self, client: Client, raw) -> bool:
        """True if ``raw`` goes to the handler; handles the secret (:data:`AUTH_DEVICE`)."""
        h = raw.header
        if h.message_type == "STRING" and h.device_name == AUTH_DEVICE:
            try:
                given = parse_string(raw).encode("utf-8")
            except MessageError:
                given = b""
            if not self.secret or hmac.compare_digest(given, self.secret.encode("utf-8")):
                client.authenticated = True
                self._call("on_authenticated", client, raw)
            else:
                log.warning("igtl: %s sent a wrong secret; closing", client.name)
                self._call("on_error", client, ProtocolError(
                    f"STRING {AUTH_DEVICE!r}: wrong secret; closing the connection", fatal=True,
                    message_type="STRING", device_name=AUTH_DEVICE))
                client.closing = True
            return False
        if client.authenticated:
            return True
        self._call("on_error", client, ProtocolError(
            f"{h.message_type} {h.device_name!r}: not authenticated: the first message must be "
            f"a STRING on device {AUTH_DEVICE!r} carrying the session's igtl.secret; closing "
            "the connection", fatal=True, message_type=h.message_type,
            device_name=h.device_name))
        client.closing = True
        return False

    def _flush(self, client: Client) -> None:
        with self._lock:
            if not client.outbuf:
                return
            try:
                sent = client.sock.send(client.outbuf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                sent = -1
            if sent > 0:
                del client.outbuf[:sent]
                client.last_delivered = time.monotonic()
        if sent < 0:
            self._drop(client, None)

    def _housekeeping(self) -> None:
        now = time.monotonic()
        for client in list(self._clients.values()):
            dec = client.decoder
            problem = None
            if client.closing:
                pass
            elif dec.pending and now - dec.last_progress > self.body_timeout_s:
                problem = (f"no data for {self.body_timeout_s:g} s in the middle of a message "
                           f"({dec.pending_description}); closing the connection")
            elif dec.pending and now - client.message_started > self.body_timeout_s:
                problem = (f"message not complete {self.body_timeout_s:g} s after its first "
                           f"byte ({dec.pending_description}; igtl.body_timeout_s); closing "
                           "the connection")
            elif (not dec.pending and now - max(client.last_message, client.last_delivered)
                  > self.idle_timeout_s):
                problem = (f"no message for {self.idle_timeout_s:g} s (igtl.idle_timeout_s); "
                           "closing the idle connection")
            if problem is not None:
                log.info("igtl: %s: %s", client.name, problem)
                self._call("on_error", client, ProtocolError(problem, fatal=True))
                client.closing = True
            if client.outbuf:
                self._flush(client)  # optimistic: most sends complete without waiting
                if client.id not in self._clients:
                    continue
            with self._lock:
                want_write = bool(client.outbuf)
                done = client.closing and not client.outbuf
            if done:
                self._drop(client, None)
                continue
            events = selectors.EVENT_READ | (selectors.EVENT_WRITE if want_write else 0)
            try:
                if self._sel.get_key(client.sock).events != events:
                    self._sel.modify(client.sock, events, client)
            except (KeyError, ValueError):
                pass

    def _drop(self, client: Client, pending: str | None) -> None:
        with self._lock:
            if self._clients.pop(client.id, None) is None:
                return
        try:
            self._sel.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        client.sock.close()
        self._call("on_disconnect", client, pending)

    def _call(self, name: str, *args) -> None:
        hook = getattr(self.handler, name, None)
        if hook is None:
            return
        try:
            hook(*args)
        except Exception:  # a handler bug must not stop the server loop
            log.exception("igtl: %s raised", name)
