"""Errors raised by usnav's file readers and writers.

Every problem with a file is a :class:`FileFormatError`, a ``ValueError`` whose
message is one line, ``"{path}: {problem}"``, so the CLI can print it as is.
A command that knows which flag the file came from adds it in front with
:func:`about_flag`: ``"--fixed {path}: {problem}"``. :func:`require_file` is
the one check that an input is a regular file, saying what it is instead (a
folder, a FIFO, a device) rather than "no such file".
"""

from __future__ import annotations

import contextlib
import os
import stat
from collections.abc import Iterator
from pathlib import Path

__all__ = ["FileFormatError", "SequenceFormatError", "about_flag", "file_kind", "require_file"]


class FileFormatError(ValueError):
    """A file is missing, unreadable or holds something it should not.

    ``path`` is the file and ``problem`` the short description; ``str(error)``
    is ``"{path}: {problem}"`` on one line, ``"{flag} {path}: {problem}"`` when
    ``flag`` (the command-line option that named the file) is given.
    """

    def __init__(self, path, problem: str, flag: str | None = None):
        self.path = Path(path)
        self.problem = " ".join(str(problem).split())
        self.flag = flag
        prefix = f"{flag} " if flag else ""
        super().__init__(f"{prefix}{self.path}: {self.problem}")


class SequenceFormatError(FileFormatError):
    """A PLUS tracked-sequence file (``.igs.mha``, ``.seq.nrrd``...) is malformed."""


_KINDS = ((stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a folder"),
          (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def file_kind(path) -> str | None:
    """What ``path`` is, following symbolic links: ``None`` when nothing is there.

    One of ``"a regular file"``, ``"a folder"``, ``"a FIFO (named pipe)"``,
    ``"a character device"``, ``"a block device"``, ``"a socket"``; a dangling
    link is ``None``. A path that cannot be examined (no permission to search
    its folder, a link loop) raises :class:`FileFormatError` saying why.
    """
    try:
        mode = os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as exc:
        raise FileFormatError(path, f"cannot be examined ({exc.strerror})") from None
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def require_file(path, error: type[FileFormatError] = FileFormatError) -> Path:
    """Return ``Path(path)`` if it is a regular file (or a link to one), else raise ``error``.

    The message says what is wrong: ``"{path}: no such file"``, ``"{path}: is
    a folder, not a file"``, ``"{path}: is a FIFO (named pipe), not a regular
    file"``.
    """
    p = Path(path)
    kind = file_kind(p)
    if kind is None:
        raise error(p, "no such file")
    if kind == "a folder":
        raise error(p, "is a folder, not a file")
    if kind != "a regular file":
        raise error(p, f"is {kind}, not a regular file")
    return p


@contextlib.contextmanager
def about_flag(flag: str) -> Iterator[None]:
    """Name the command-line ``flag`` in a :class:`FileFormatError` raised inside.

    ``with about_flag("--fixed"): read_points(args.fixed)`` turns
    ``"dir: is a folder, not a file"`` into ``"--fixed dir: is a folder, not a
    file"``; the error keeps its class. Other exceptions pass unchanged.
    """
    try:
        yield
    except FileFormatError as exc:
        if exc.flag:
            raise
        raise type(exc)(exc.path, exc.problem, flag) from None
