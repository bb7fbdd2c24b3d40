"""One running service per session folder: an exclusive ``flock`` on ``DIR/service.lock``.

Two services on one session would share one store and one warm start while
each answers its own clients. :class:`SessionLock` takes a non-blocking
exclusive :func:`fcntl.flock` on a file in the session folder and writes the
holder's pid into it. The operating system releases the lock when the
process ends, ``kill -9`` included, so a lock file left behind never blocks a
restart: only a live holder does.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

__all__ = ["LOCK_NAME", "SessionLock"]

LOCK_NAME = "service.lock"


class SessionLock:
    """``acquire()`` or a ValueError naming the folder and the running server's pid."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> None:
        if self._fd is not None:
            return
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise ValueError(f"{self.folder}: cannot create the lock file {LOCK_NAME} "
                             f"({exc.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                pid = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
            except OSError:
                pid = "unknown"
            os.close(fd)
            raise ValueError(f"{self.folder}: the session is already being served (usnav "
                             f"serve pid {pid}); stop that server first or serve another "
                             "session folder") from None
        except OSError as exc:
            os.close(fd)
            raise ValueError(f"{self.folder}: cannot lock {LOCK_NAME} ({exc.strerror})") \
                from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            os.ftruncate(fd, 0)  # while still held: no reader sees a stale pid
        except OSError:
            pass
        finally:
            os.close(fd)  # closing the only descriptor releases the flock

    def __enter__(self) -> SessionLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
