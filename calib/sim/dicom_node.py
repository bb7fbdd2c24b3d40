"""A DICOM storage node (C-STORE SCP, pynetdicom) in this process, on loopback.

The digital twin of the node that seed 003's archiving module sends its
frames to (PACS, the navigation host): :class:`StorageNode` accepts US
Image Storage on ``127.0.0.1``, keeps every dataset it receives (with its
file meta) in :attr:`StorageNode.received`, and can be started late,
stopped and restarted on the same port to play a node that is down.
``refuse`` (a status such as ``0xA700``, out of resources) makes it refuse
every C-STORE. Used by the tests and by ``usnav bench archive``.
"""

from __future__ import annotations

import socket
import threading

from calib.io.dicom_frames import US_IMAGE_STORAGE

__all__ = ["StorageNode", "free_port"]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on now (the OS's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class StorageNode:
    """A storage SCP on ``host:port`` (port 0: a free one, chosen at :meth:`start`)."""

    def __init__(self, port: int = 0, aet: str = "ANY-SCP", host: str = "127.0.0.1", *,
                 keep_pixels: bool = True, refuse: int | None = None):
        self.host, self.port, self.aet = host, int(port), aet
        self.keep_pixels, self.refuse = keep_pixels, refuse
        self.received: list = []
        self.uids: list[str] = []  # SOP instance UID of every C-STORE, repeats included
        self.count = 0
        self._lock = threading.Lock()
        self._server = None

    def _on_store(self, event) -> int:
        if self.refuse is not None:
            return self.refuse
        if self.keep_pixels:
            ds = event.dataset
            ds.file_meta = event.file_meta
        else:
            ds = None
        with self._lock:
            self.count += 1
            self.uids.append(str(event.request.AffectedSOPInstanceUID))
            if ds is not None:
                self.received.append(ds)
        return 0x0000

    def start(self) -> StorageNode:
        from pydicom.uid import ExplicitVRLittleEndian, ImplicitVRLittleEndian
        from pynetdicom import AE, evt

        if self._server is not None:
            return self
        ae = AE(ae_title=self.aet)
        ae.add_supported_context(US_IMAGE_STORAGE, [ExplicitVRLittleEndian,
                                                    ImplicitVRLittleEndian])
        ae.network_timeout = ae.acse_timeout = ae.dimse_timeout = 10
        self._server = ae.start_server((self.host, self.port), block=False,
                                       evt_handlers=[(evt.EVT_C_STORE, self._on_store)])
        self.port = int(self._server.server_address[1])
        return self

    def stop(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            server.shutdown()

    @property
    def address(self) -> str:
        """``HOST:PORT:AET``, as ``usnav archive --send`` takes it."""
        return f"{self.host}:{self.port}:{self.aet}"

    def __enter__(self) -> StorageNode:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
