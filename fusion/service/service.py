"""The intraoperative registration service: a session, its store, OpenIGTLink and HTTP together.

Seed 003 (Lei et al., §II-C) moves data between its modules with OpenIGTLink
at 10 Hz and shows the fused result in 3D Slicer; this is the module that
registers. It receives IMAGE messages (the live 2D US frame and its pixel
spacing) and TRANSFORM messages (the imaging arm's flange pose
``ib_from_if``), pairs them by timestamp, registers (:mod:`.engine`) and
sends to every client:

- TRANSFORM ``CTToPunctureBase``: ``pb_from_ct`` (seed 003 eq. 1/8),
- TRANSFORM ``TargetToPunctureBase`` / ``EntryToPunctureBase``: ``pb_from_ct``
  followed by the translation to the planned point, so their origins are the
  target and entry in the puncture robot's base,
- IMAGE ``usnavImage``: the registered frame placed in the puncture base, in
  the frame's own scalar type, its coordinate field saying the world of its
  matrix (1 = RAS with ``igtl.coordinates = "ras"``, 2 = LPS),
- STRING ``usnavStatus``: JSON with the frame's id, similarity, times and the
  dropped-frame count; STRING ``usnavError``: JSON with what was wrong.

A result the pose-consistency check doubts (:mod:`.consistency`: the flange
pose jumped since the last accepted one, or the similarity is much worse than
recent good ones) is answered with the STRING ``usnavStatus`` only, its
``status`` ``"doubtful"`` and its reasons in ``doubts`` (the candidate's
similarity and ``target_pb`` are there to be looked at): no TRANSFORM and no
IMAGE is sent for it, so 3D Slicer and the puncture robot keep the last good
transforms. Over HTTP it is answered 422 with ``status`` ``"doubtful"``.

Output timestamps are the frame's, so a client can tell which frame an
answer belongs to. With ``igtl.coordinates = "ras"`` (the default) matrices
are sent as 3D Slicer's RAS "to parent" matrices, ``F·M·F`` with ``F =
diag(−1, −1, 1, 1)``, the convention of the transform files usnav writes for
Slicer (:func:`calib.io.transform_files.slicer_matrix`); ``"lps"`` sends
usnav's own matrices. Incoming flange poses are taken as the robot reports
them (``igtl.pose_coordinates = "lps"``, the default: a robot driver or PLUS
sends its own numbers and 3D Slicer forwards them unchanged) or, with
``"ras"``, as ``F·M·F``. Names are set in the session's ``outputs`` settings.

Frames can also come from PlusServer (the OpenIGTLink server of a tracked
ultrasound set-up): with ``plus`` the service connects to it as a client
(:mod:`.plus_client`: reconnecting, never processing a message twice), its
frames paired with its own poses; the answers go to the listening clients
as for any frame.

Incoming STRING messages are commands: ``status`` (answered with the status
JSON) and ``reset`` (the next registration starts from the session's
reference pose again, the consistency check and the pose buffers forget what
they had; :meth:`RegistrationService.reset`). With ``igtl.secret`` set, a client's first message
must be the STRING ``usnavAuth`` carrying it (:mod:`.igtl_server`).

One service per session folder (:class:`~fusion.service.lock.SessionLock`);
on start, frames a killed predecessor accepted and never answered are marked
``interrupted`` in the store and counted in the status (``interrupted``).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from calib.io.transform_files import lps_to_ras
from calib.transforms import make_transform
from fusion.service.engine import Engine, Frame, FrameScheduler, Outcome, Pose
from fusion.service.igtl_server import AUTH_DEVICE, IGTLServer, is_loopback
from fusion.service.lock import SessionLock
from fusion.service.plus_client import make_plus_clients
from fusion.service.protocol import (
    MessageError,
    checksum,
    pack_image,
    pack_json_string,
    pack_transform,
    parse_image,
    parse_string,
    parse_transform,
)
from fusion.service.registration import RegisterFn, SliceRegistration
from fusion.service.session import Session
from fusion.service.store import Store

__all__ = ["RegistrationService"]

log = logging.getLogger(__name__)


class RegistrationService:
    """Serve one session; ``start()`` binds the ports (``port=0`` picks free ones), ``stop()`` ends.

    ``register_fn`` defaults to :class:`fusion.service.registration.SliceRegistration`
    built from the session; host/port arguments override the session settings.
    ``plus`` lists PlusServers (``"HOST:PORT"``) to take frames and poses from
    as a client (:mod:`.plus_client`), IMAGE ``plus_image_device`` and
    TRANSFORM ``plus_pose_device`` (default: the session's ``pairing`` devices).
    """

    def __init__(self, session: Session, register_fn: RegisterFn | None = None, *,
                 igtl_host: str | None = None, igtl_port: int | None = None,
                 http_host: str | None = None, http_port: int | None = None,
                 http: bool | None = None, plus=(), plus_image_device: str | None = None,
                 plus_pose_device: str | None = None):
        self.session = session
        st = session.settings
        self.settings = st
        self.outputs = st["outputs"]
        self._own_names = frozenset(self.outputs.values())
        self.ras = st["igtl"]["coordinates"] == "ras"
        self.pose_ras = st["igtl"]["pose_coordinates"] == "ras"
        # PlusServer sources (``usnav serve --plus``): clients with connection ids < 0.
        self.plus = make_plus_clients(self, plus, st, plus_image_device, plus_pose_device)
        self._plus = {c.id: c for c in self.plus}
        if register_fn is None:
            register_fn = SliceRegistration(session.volume, st["registration"], session.fan,
                                            st["image"]["ignore_zero"])
        self.store = Store(session.store_path, st["store"]["synchronous"])
        self.engine = Engine(session, self.store, register_fn)
        self.scheduler = FrameScheduler(self.engine, self._publish, st["pairing"]["max_dt_s"],
                                        st["pairing"]["wait_s"],
                                        st["pairing"]["across_connections"],
                                        st["pairing"]["clock_step_s"])
        igtl = st["igtl"]
        self.igtl = IGTLServer(self, host=igtl_host or igtl["host"],
                               port=igtl["port"] if igtl_port is None else igtl_port,
                               max_clients=igtl["max_clients"],
                               max_body_bytes=igtl["max_body_bytes"],
                               body_timeout_s=igtl["body_timeout_s"],
                               idle_timeout_s=igtl["idle_timeout_s"],
                               max_clients_per_address=igtl["max_clients_per_address"],
                               allow=igtl["allow"], secret=igtl["secret"])
        self.lock = SessionLock(session.path)
        self.interrupted = 0  # frames a killed predecessor accepted and never answered
        self.http = None
        want_http = st["http"]["enabled"] if http is None else http
        if want_http:
            from fusion.service.http_api import HTTPService

            self.http = HTTPService(self, host=http_host or st["http"]["host"],
                                    port=st["http"]["port"] if http_port is None else http_port,
                                    token=session.token,
                                    max_request_bytes=st["http"]["max_request_bytes"])
        self.started: float | None = None

    # ---- lifecycle -------------------------------------------------------------------------

    def start(self) -> RegistrationService:
        """Lock the session folder (ValueError if another service holds it), then serve."""
        try:
            self.lock.acquire()
            self.interrupted = self.store.mark_interrupted()
            if self.interrupted:
                log.warning("usnav service: %d frame(s) accepted by an earlier run were never "
                            "answered; marked 'interrupted' in the store", self.interrupted)
            self.scheduler.start()
            self.igtl.start()
            if self.http is not None:
                self.http.start()
            for source in self.plus:
                source.start()
        except BaseException:
            self.stop()
            raise
        self.started = time.time()
        http = "" if self.http is None else " , HTTP on {}:{}".format(*self.http.address)
        log.info("usnav service: OpenIGTLink on %s:%d%s", *self.igtl.address, http)
        return self

    def stop(self) -> None:
        for source in self.plus:
            source.stop()
        if self.http is not None:
            self.http.stop()
        self.igtl.stop()
        self.scheduler.stop()
        self.store.close()
        self.lock.release()

    def __enter__(self) -> RegistrationService:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def igtl_address(self) -> tuple[str, int]:
        return self.igtl.address

    @property
    def http_address(self) -> tuple[str, int] | None:
        return None if self.http is None else self.http.address

    # ---- coordinates -----------------------------------------------------------------------

    def _to_wire(self, m: np.ndarray) -> np.ndarray:
        return lps_to_ras(m) if self.ras else m

    def _pose_from_wire(self, m: np.ndarray) -> np.ndarray:
        return lps_to_ras(m) if self.pose_ras else m  # F·M·F is its own inverse

    # ---- OpenIGTLink handler hooks (server thread) -----------------------------------------

    def on_connect(self, client) -> None:
        log.info("igtl: %s connected", client.name)

    def on_authenticated(self, client, raw) -> None:
        # The body carries the secret: store neither it nor its checksum.
        h = raw.header
        self.store.add_request(self.session.checksum, f"igtl:{client.name}", "STRING",
                               "accepted", h.device_name, h.timestamp, None,
                               {"command": "auth"})
        self.igtl.send(client.id, pack_json_string(self.outputs["status"], {
            "status": "ok", "command": "auth", "secret_required": bool(self.igtl.secret)}))

    def on_message(self, client, raw) -> None:
        h = raw.header
        source = f"igtl:{client.name}"
        pairing = self.settings["pairing"]
        plus = self._plus.get(client.id)  # a PlusServer source: its own device names
        try:
            if h.message_type in ("IMAGE", "TRANSFORM") and h.device_name in self._own_names:
                # A client echoing our answers back (e.g. a 3D Slicer connector with the
                # output nodes set as outgoing) must not be read as a frame or a flange pose.
                raise MessageError(f"{h.message_type} {h.device_name!r}: is one of the "
                                   "service's own outputs, not an input")
            if h.message_type == "IMAGE":
                want = pairing["image_device"] if plus is None else plus.image_device
                if want and h.device_name != want:
                    raise MessageError(f"IMAGE {h.device_name!r}: the session takes frames from "
                                       f"device {want!r}")
                content = parse_image(raw)
                self.engine.check_frame(content.pixels, content.spacing,
                                        f"IMAGE {h.device_name!r}")
                rid = self.store.add_request(
                    self.session.checksum, source, "IMAGE", "accepted", h.device_name,
                    h.timestamp, raw.checksum,
                    {"size": [content.pixels.shape[1], content.pixels.shape[0]],
                     "spacing": list(content.spacing), "scalar_type": content.scalar_type})
                self.engine.count("frames")
                self.scheduler.submit_frame(Frame(rid, content.pixels, content.spacing,
                                                  h.timestamp, raw.checksum, source, client.id,
                                                  raw.received, content.raw_pixels))
            elif h.message_type == "TRANSFORM":
                want = pairing["pose_device"] if plus is None else plus.pose_device
                if want and h.device_name != want:
                    raise MessageError(f"TRANSFORM {h.device_name!r}: the session takes the "
                                       f"flange pose from device {want!r}")
                ib_from_if = self._pose_from_wire(parse_transform(raw))
                rid = self.store.add_request(
                    self.session.checksum, source, "TRANSFORM", "accepted", h.device_name,
                    h.timestamp, raw.checksum, {"ib_from_if": ib_from_if.tolist()})
                self.engine.count("poses")
                self.scheduler.submit_pose(Pose(rid, ib_from_if, h.timestamp, raw.checksum,
                                                client.id, h.device_name))
            elif h.message_type == "STRING":
                self._command(client, source, raw, parse_string(raw))
            else:
                raise MessageError(f"{h.message_type} {h.device_name!r}: message type not "
                                   "handled (the service takes IMAGE, TRANSFORM and STRING)")
        except ValueError as exc:
            self._reject(client, source, h.message_type, h.device_name, h.timestamp,
                         raw.checksum, str(exc))

    def on_error(self, client, error) -> None:
        self._reject(client, f"igtl:{client.name}", error.message_type or "STREAM",
                     error.device_name, None, error.checksum or None, error.message)

    def on_disconnect(self, client, pending) -> None:
        if pending:
            self._reject(None, f"igtl:{client.name}", "STREAM", None, None, None,
                         f"client disconnected in the middle of a message ({pending})")
        log.info("igtl: %s disconnected", client.name)

    def _reject(self, client, source, kind, device, timestamp, digest, message: str) -> None:
        message = " ".join(message.split())
        self.store.add_request(self.session.checksum, source, kind, "rejected", device,
                               timestamp, digest, {"error": message})
        self.engine.count("rejected")
        log.info("%s: rejected: %s", source, message)
        if client is not None:
            self.igtl.send(client.id, pack_json_string(
                self.outputs["error"], {"status": "error", "error": message, "kind": kind,
                                        "device": device}))

    def reset(self) -> None:
        """The ``reset`` command: warm start from the session's reference, poses forgotten.

        The consistency check's references go too, and so do the flange poses
        received so far (a sender whose clock misbehaved starts afresh).
        """
        self.engine.reset()
        self.scheduler.clear_poses()

    def _command(self, client, source, raw, text: str) -> None:
        h = raw.header
        command = text.strip().lower()
        if command not in ("status", "reset"):
            raise MessageError(f"STRING {h.device_name!r}: unknown command {text[:40]!r} "
                               "(expected 'status' or 'reset')")
        self.store.add_request(self.session.checksum, source, "STRING", "accepted",
                               h.device_name, h.timestamp, raw.checksum, {"command": command})
        if command == "reset":
            self.reset()
            doc = {"status": "ok", "command": "reset"}
        else:
            doc = {"status": "ok", "command": "status", **self._brief_status()}
        self.igtl.send(client.id, pack_json_string(self.outputs["status"], doc))

    # ---- answers (worker thread, or an HTTP thread) ----------------------------------------

    def _messages(self, out: Outcome, frame: Frame) -> bytes:
        o, ts = self.outputs, out.timestamp
        s = self.session
        if out.status not in ("ok", "doubtful"):
            return pack_json_string(o["error"], {"status": "error", "request_id": out.request_id,
                                                 "timestamp": ts, "error": out.error}, ts)
        status = pack_json_string(o["status"], {
            "status": out.status, "request_id": out.request_id, "timestamp": ts,
            "similarity": out.similarity,
            "registration_ms": round(1000 * out.registration_s, 1),
            "latency_ms": round(1000 * out.latency_s, 1),
            "dropped": self.engine.counters["dropped"],
            "target_pb": self._point_to_wire(out.target_pb),
            "coordinates": "RAS" if self.ras else "LPS", "doubts": list(out.doubts)}, ts)
        if out.status == "doubtful":  # nothing a client could take for a result: no TRANSFORM
            return status
        parts = [
            pack_transform(o["ct"], self._to_wire(out.pb_from_ct), ts),
            pack_transform(o["target"], self._to_wire(
                out.pb_from_ct @ make_transform(None, s.target_ct)), ts),
            pack_transform(o["entry"], self._to_wire(
                out.pb_from_ct @ make_transform(None, s.entry_ct)), ts),
        ]
        if self.settings["igtl"]["echo_image"]:
            scale = np.diag([frame.spacing[0], frame.spacing[1], 1.0, 1.0])
            pb_from_img = out.pb_from_us2d @ scale
            # IJK is not flipped: only the world side of the matrix changes to RAS.
            ijk_to_world = (np.diag([-1.0, -1.0, 1.0, 1.0]) @ pb_from_img if self.ras
                            else pb_from_img)
            # The frame as it came (a uint8 frame stays uint8), flagged with the matrix's world.
            pixels = frame.pixels if frame.raw_pixels is None else frame.raw_pixels
            parts.append(pack_image(o["image"], pixels, ijk_to_world, ts,
                                    coordinates="ras" if self.ras else "lps"))
        parts.append(status)
        return b"".join(parts)

    def _point_to_wire(self, p) -> list[float]:
        p = np.asarray(p, dtype=np.float64)
        return (p * np.array([-1.0, -1.0, 1.0]) if self.ras else p).tolist()

    def _publish(self, outcome: Outcome, frame: Frame) -> None:
        try:
            data = self._messages(outcome, frame)
        except ValueError as exc:  # e.g. a non-finite result slipped through
            log.error("publish: frame %s: %s", outcome.request_id, exc)
            return
        self.igtl.broadcast(data)
        if outcome.status == "ok":
            self.engine.note_sent(outcome, frame.received)

    def register_upload(self, pixels: np.ndarray, spacing, ib_from_if: np.ndarray,
                        timestamp: float, source: str, image_checksum: str) -> Outcome:
        """Register a frame that came over HTTP (pose in usnav's LPS convention)."""
        received = time.monotonic()
        self.engine.check_frame(pixels, spacing, "image")
        rid = self.store.add_request(
            self.session.checksum, source, "HTTP_IMAGE", "accepted", None, timestamp,
            image_checksum, {"size": [pixels.shape[1], pixels.shape[0]],
                             "spacing": list(spacing)})
        pose_sum = checksum(np.asarray(ib_from_if, dtype=np.float64).tobytes())
        pid = self.store.add_request(self.session.checksum, source, "HTTP_POSE", "accepted",
                                     None, timestamp, pose_sum,
                                     {"ib_from_if": np.asarray(ib_from_if).tolist()})
        self.engine.count("frames")
        self.engine.count("poses")
        frame = Frame(rid, pixels, spacing, timestamp, image_checksum, source, None, received)
        outcome = self.engine.register(frame, Pose(pid, ib_from_if, timestamp, pose_sum))
        self._publish(outcome, frame)
        return outcome

    # ---- status ----------------------------------------------------------------------------

    def _brief_status(self) -> dict:
        stats = self.engine.stats()
        return {"counters": stats["counters"], "latency_s": stats["latency_s"],
                "interrupted": self.interrupted}

    def exposure_warning(self) -> str | None:
        """A warning when OpenIGTLink listens beyond loopback with neither secret nor allow."""
        igtl = self.settings["igtl"]
        if is_loopback(self.igtl.host) or igtl["secret"] or igtl["allow"]:
            return None
        return (f"OpenIGTLink listens on {self.igtl.host or 'every interface'} with neither "
                "igtl.secret nor igtl.allow set: anyone on the network can send frames and "
                "poses and receive the registered image; set igtl.allow (3D Slicer) or "
                f"igtl.secret (scripted clients, STRING {AUTH_DEVICE!r}) in the session settings")

    def status(self) -> dict:
        stats = self.engine.stats()
        s = self.session
        return {
            "service": "usnav registration service",
            "session": {"name": s.name, "path": str(s.path), "checksum": s.checksum,
                        "image_size": s.settings["image"]["size"],
                        "image_spacing": s.settings["image"]["spacing"],
                        "registration": s.settings["registration"]},
            "uptime_s": None if self.started is None else time.time() - self.started,
            "cpu_s": time.process_time(),
            "igtl": {"address": list(self.igtl.address or ()), "clients": self.igtl.clients,
                     "coordinates": self.settings["igtl"]["coordinates"],
                     "secret_required": bool(self.igtl.secret),
                     "allow": [str(n) for n in self.igtl.allow],
                     "pose_coordinates": self.settings["igtl"]["pose_coordinates"]},
            "http": None if self.http is None else {"address": list(self.http.address)},
            "plus": [source.status() for source in self.plus],
            "busy": self.scheduler.busy,
            "interrupted": self.interrupted,
            **stats,
            "store": {"path": str(self.store.path), **self.store.counts(s.checksum)},
        }
