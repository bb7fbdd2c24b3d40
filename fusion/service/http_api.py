"""The service's HTTP interface: health, status, and registering an uploaded frame.

Routes (JSON answers):

- ``GET /healthz`` — no authentication: ``{"ok": true}`` while the service runs.
- ``GET /status`` — the session, counters, latency statistics, the last result.
- ``POST /register`` — ``multipart/form-data`` with ``image`` (an NRRD or MHA
  file holding one 2D frame and its pixel spacing), ``pose`` (the flange pose
  ``ib_from_if`` as JSON: a 4×4, ``{"ib_from_if": 4x4}`` or a usnav transforms
  file, LPS mm as usnav writes it) and optionally ``timestamp``; answers the
  registration (``us2d_from_us3d``, ``pb_from_ct``, target and entry in the
  puncture base, similarity, times) and the same matrices as 3D Slicer's RAS
  "to parent" ones. The answer is also sent to the OpenIGTLink clients. A
  result the pose-consistency check doubts (:mod:`fusion.service.consistency`)
  is answered 422 with ``status`` ``"doubtful"``, its reasons in ``doubts``
  and the candidate's numbers but no ``slicer`` matrices (and no TRANSFORM
  goes to the OpenIGTLink clients); a refused frame is 422 with ``"error"``.
- ``POST /reset`` — as the STRING command ``reset``: the next registration
  starts from the session's reference, the consistency check and the pose
  buffers forget what they had; answers ``{"status": "ok", "command": "reset"}``.

Every route but ``/healthz`` needs ``Authorization: Bearer <token>`` (the
session's ``token`` file), compared in constant time. A request whose
``Content-Length`` exceeds ``max_request_bytes`` is refused (413) before its
body is read; bad input is a 4xx with ``{"error": ...}``. An uploaded MHA or
NRRD is decoded by the strict reader of :mod:`fusion.service.upload`: it must
carry its pixels inline (a header pointing at another file is refused, since
a reader would otherwise open files on the server), its declared size is
checked against the session's frame before anything is inflated, and a
mirrored frame is flipped into its +x/+y order. The pose JSON is bounded in
size (``MAX_JSON_BYTES``) and nesting (``MAX_JSON_DEPTH``).

Written on the standard library's :class:`http.server.ThreadingHTTPServer`
(RFC 9110 semantics, RFC 6750 bearer tokens, RFC 7578 multipart form data
parsed by :mod:`email`), which is enough for a handful of clients in an
operating room and adds no dependency.
"""

from __future__ import annotations

import hmac
import json
import logging
import math
import re
import threading
import time
from email import policy
from email.parser import BytesParser
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np

from calib.io.transform_files import lps_to_ras
from calib.transforms import check_rigid, make_transform
from fusion.service.protocol import checksum
from fusion.service.upload import MAX_PIXEL_BYTES, UploadError, decode_upload

__all__ = ["HTTPService", "read_upload_image", "parse_pose"]

log = logging.getLogger(__name__)

MAX_JSON_BYTES = 256 * 1024  # a pose, or a usnav transforms file holding it
MAX_JSON_DEPTH = 32  # a transforms file nests 5 deep
_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')


class HTTPError(Exception):
    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code
        self.message = message


def read_upload_image(data: bytes, size=None, max_bytes: int = MAX_PIXEL_BYTES
                      ) -> tuple[np.ndarray, tuple[float, float]]:
    """Pixels (rows, columns) float32 and spacing (sx, sy) of an uploaded NRRD/MHA frame.

    Decoded by :func:`fusion.service.upload.decode_upload` (self-contained
    files only, sizes checked before inflating, mirrored frames flipped);
    ``size`` (cols, rows) is the session's frame size when known.
    """
    try:
        return decode_upload(data, size, max_bytes)
    except UploadError as exc:
        raise HTTPError(exc.code, str(exc)) from None


def _json_field(text: bytes | str, field: str):
    """``json.loads`` of a form field, bounded in size and nesting; :class:`HTTPError` 400."""
    if len(text) > MAX_JSON_BYTES:
        raise HTTPError(400, f"{field}: JSON of {len(text)} bytes exceeds the limit of "
                        f"{MAX_JSON_BYTES}")
    raw = text.decode("utf-8", "replace") if isinstance(text, bytes) else text
    depth = deepest = 0
    for bracket in re.findall(r"[\[\]{}]", _JSON_STRING.sub('""', raw)):
        depth += 1 if bracket in "[{" else -1
        deepest = max(deepest, depth)
    if deepest > MAX_JSON_DEPTH:
        raise HTTPError(400, f"{field}: JSON nested {deepest} levels deep, more than the limit "
                        f"of {MAX_JSON_DEPTH}")
    try:
        return json.loads(text)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, bad UTF-8, huge integers
        reason = " ".join(str(exc).split())[:200]
        raise HTTPError(400, f"{field}: not valid JSON ({reason})") from None


def parse_pose(text: bytes | str) -> np.ndarray:
    """``ib_from_if`` from JSON: a 4×4 or 16 numbers, ``{"ib_from_if": ...}``, a transforms file."""
    doc = _json_field(text, "pose")
    if isinstance(doc, dict):
        entries = doc.get("transforms", doc)
        entry = entries.get("ib_from_if") if isinstance(entries, dict) else None
        if entry is None:
            raise HTTPError(400, "pose: JSON object without an 'ib_from_if' transform")
        doc = entry.get("matrix") if isinstance(entry, dict) else entry
    try:
        m = np.array(doc, dtype=np.float64)
    except (TypeError, ValueError):
        raise HTTPError(400, "pose: the matrix is not numbers") from None
    if m.shape == (16,):
        m = m.reshape(4, 4)
    if m.shape != (4, 4):
        raise HTTPError(400, f"pose: expected a 4x4 matrix, got shape {list(m.shape)}")
    if not np.all(np.isfinite(m)):
        raise HTTPError(400, "pose: matrix has NaN or infinite entries")
    try:
        return check_rigid(m, "pose ib_from_if")
    except ValueError as exc:
        raise HTTPError(400, str(exc)) from None


def _form(content_type: str, body: bytes) -> dict[str, bytes]:
    if not content_type.lower().startswith("multipart/form-data"):
        raise HTTPError(415, "POST /register: expected multipart/form-data with 'image' and "
                        "'pose' fields")
    try:
        msg = BytesParser(policy=policy.HTTP).parsebytes(
            b"Content-Type: " + content_type.encode("latin-1") + b"\r\n\r\n" + body)
    except RecursionError:  # multipart parts nested inside parts, thousands deep
        raise HTTPError(400, "POST /register: the multipart body nests parts too deeply "
                        "(send the fields 'image' and 'pose' at its top level)") from None
    if not msg.is_multipart():
        raise HTTPError(400, "POST /register: the multipart body could not be parsed")
    fields: dict[str, bytes] = {}
    for part in msg.iter_parts():
        name = part.get_param("name", header="content-disposition")
        if name:
            payload = part.get_payload(decode=True)
            fields[str(name)] = payload if isinstance(payload, bytes) else b""
    return fields


def _finite(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


class _Handler(BaseHTTPRequestHandler):
    server_version = "usnav-service"
    protocol_version = "HTTP/1.1"
    timeout = 30  # seconds a client may take to send its request

    service = None  # set on the subclass HTTPService makes
    token = b""
    max_request_bytes = 0

    def log_message(self, fmt, *args):  # route http.server's stderr log to logging
        log.debug("http %s: " + fmt, self.address_string(), *args)

    def _send(self, code: int, doc: dict, extra: dict | None = None) -> None:
        body = (json.dumps(_finite(doc), allow_nan=False, default=str) + "\n").encode()
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _authorised(self) -> None:
        header = self.headers.get("Authorization", "")
        scheme, _, given = header.partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(
                given.strip().encode("utf-8", "replace"), self.token):
            raise HTTPError(401, "missing or wrong bearer token (Authorization: Bearer <token>)")

    def _body(self) -> bytes:
        if self.headers.get("Transfer-Encoding"):
            raise HTTPError(411, "chunked uploads are not accepted; send a Content-Length")
        length = self.headers.get("Content-Length")
        if length is None:
            raise HTTPError(411, "Content-Length required")
        try:
            n = int(length)
        except ValueError:
            raise HTTPError(400, f"Content-Length {length[:20]!r} is not a number") from None
        if n < 0:
            raise HTTPError(400, "Content-Length is negative")
        if n > self.max_request_bytes:
            raise HTTPError(413, f"request of {n} bytes exceeds the limit of "
                            f"{self.max_request_bytes}")
        data = self.rfile.read(n)
        if len(data) != n:
            raise HTTPError(400, f"request body ended after {len(data)} of {n} bytes")
        return data

    def _dispatch(self, method: str) -> None:
        path = self.path.split("?", 1)[0]
        try:
            if path == "/healthz":
                if method != "GET":
                    raise HTTPError(405, "/healthz: use GET")
                self._send(200, {"ok": True, "service": "usnav"})
                return
            if path not in ("/status", "/register", "/reset"):
                raise HTTPError(404, f"no route {path[:80]!r} (routes: /healthz, /status, "
                                "/register, /reset)")
            self._authorised()
            if path == "/status":
                if method != "GET":
                    raise HTTPError(405, "/status: use GET")
                self._send(200, self.service.status())
                return
            if method != "POST":
                raise HTTPError(405, f"{path}: use POST")
            if path == "/reset":
                self.close_connection = True  # any body is not read: not a next request
                self.service.reset()
                self._send(200, {"status": "ok", "command": "reset"})
                return
            self._register(self._body())
        except HTTPError as exc:
            self.close_connection = True  # the unread body (if any) must not be parsed as a request
            extra = {"WWW-Authenticate": 'Bearer realm="usnav"'} if exc.code == 401 else None
            if exc.code == 405:
                extra = {"Allow": "POST" if path in ("/register", "/reset") else "GET"}
            self._send(exc.code, {"error": exc.message}, extra)
        except Exception:  # a bug must not kill the server thread
            log.exception("http %s %s", method, path)
            self.close_connection = True
            self._send(500, {"error": "internal error (see the service log)"})

    def _register(self, body: bytes) -> None:
        fields = _form(self.headers.get("Content-Type", ""), body)
        for name in ("image", "pose"):
            if name not in fields:
                raise HTTPError(400, f"POST /register: missing form field {name!r}")
        pixels, spacing = read_upload_image(fields["image"],
                                            self.service.session.settings["image"]["size"])
        ib_from_if = parse_pose(fields["pose"])
        timestamp = time.time()
        if "timestamp" in fields:
            try:
                timestamp = float(fields["timestamp"])
            except ValueError:
                raise HTTPError(400, "timestamp: expected seconds as a number") from None
            if not math.isfinite(timestamp):
                raise HTTPError(400, "timestamp: must be finite")
        try:
            outcome = self.service.register_upload(
                pixels, spacing, ib_from_if, timestamp, f"http:{self.address_string()}",
                checksum(fields["image"]))
        except ValueError as exc:
            raise HTTPError(422, str(exc)) from None
        doc = outcome.to_json()
        if outcome.status != "ok":
            self._send(422, doc)
            return
        s = self.service.session
        doc["slicer"] = {
            "coordinates": "RAS, to parent",
            self.service.outputs["ct"]: lps_to_ras(outcome.pb_from_ct).tolist(),
            self.service.outputs["target"]: lps_to_ras(
                outcome.pb_from_ct @ make_transform(None, s.target_ct)).tolist(),
            self.service.outputs["entry"]: lps_to_ras(
                outcome.pb_from_ct @ make_transform(None, s.entry_ct)).tolist(),
        }
        self._send(200, doc)

    def do_GET(self):  # noqa: N802 - http.server's naming
        self._dispatch("GET")

    def do_POST(self):  # noqa: N802
        self._dispatch("POST")

    def do_PUT(self):  # noqa: N802
        self._dispatch("PUT")

    def do_DELETE(self):  # noqa: N802
        self._dispatch("DELETE")


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True


class HTTPService:
    """The HTTP routes of one :class:`~fusion.service.service.RegistrationService`."""

    def __init__(self, service, host: str = "127.0.0.1", port: int = 18980, token: str = "",
                 max_request_bytes: int = 32 * 1024 * 1024):
        if len(token) < 16:
            raise ValueError("token: the HTTP bearer token must have at least 16 characters")
        self.service = service
        self.host, self.port = host, int(port)
        self.handler = type("Handler", (_Handler,), {
            "service": service, "token": token.encode("utf-8"),
            "max_request_bytes": int(max_request_bytes)})
        self._server: _Server | None = None
        self._thread: threading.Thread | None = None
        self.address: tuple[str, int] | None = None

    def start(self) -> tuple[str, int]:
        try:
            self._server = _Server((self.host, self.port), self.handler)
        except OSError as exc:
            raise ValueError(f"http: cannot listen on {self.host}:{self.port} "
                             f"({exc.strerror})") from None
        self.address = self._server.server_address[:2]
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={
            "poll_interval": 0.25}, name="usnav-http", daemon=True)
        self._thread.start()
        return self.address

    def stop(self) -> None:
        if self._server is None:
            return
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(5.0)
        self._server = None
