"""Write files so that a reader never sees a half-written one.

The output goes to a temporary file beside the target (same folder, hence
same file system) and is renamed over the target with :func:`os.replace`
only once writing succeeded; on any exception the temporary file is removed
and the target is left as it was. No ``fsync``: this protects against our own
failures (an exception, a full disk, a killed process), not against power
loss.

The target must be absent or a regular file: a folder, a FIFO, a device or a
socket is refused with a one-line ``ValueError`` naming the path and what it
is (a rename would silently put a regular file in its place). A symbolic
link is followed: the file it points to is replaced and the link stays, as
``open(path, "w")`` would do; a dangling link creates the file it names.

:func:`check_output` does the same checks, and that the folder is writable,
before any computation, so a command fails at once on an unusable output.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path

from calib.io.errors import file_kind

__all__ = ["atomic_write", "atomic_path", "check_output", "full_suffix"]


def full_suffix(path) -> str:
    """Every suffix of the file name, e.g. ``".igs.mha"``, ``".nii.gz"``, ``".mrk.json"``."""
    return "".join(Path(path).suffixes)


def _followed(given: Path) -> Path:
    """The path a write to ``given`` lands on: a symbolic link is followed."""
    return Path(os.path.realpath(given)) if given.is_symlink() else given


def _file_problem(given: Path, target: Path) -> str | None:
    """Why ``target`` (``given``, links followed) cannot be replaced by a file; None if it can."""
    kind = file_kind(target)
    if kind == "a folder":
        return "is a folder, expected a file name"
    if kind not in (None, "a regular file"):
        what = kind if target == given else f"a link to {target}, {kind},"
        return f"is {what}, not a regular file; refusing to replace it"
    return None


def _target(path) -> Path:
    given = Path(path)
    target = _followed(given)
    problem = _file_problem(given, target)
    if problem:
        raise ValueError(f"{given}: {problem}")
    if not target.parent.is_dir():
        raise ValueError(f"{given}: folder {target.parent} does not exist")
    return target


def _create_temp(target: Path, shown=None) -> Path:
    """Create an empty, unique file beside ``target`` with the same suffixes.

    ``os.open`` with mode 0o666 lets the umask decide the permissions, as for a
    plain ``open``; ``tempfile.mkstemp`` would leave the result private (0o600).
    A folder that refuses the file is a ``ValueError`` naming ``shown`` (the
    path the caller gave; default ``target``) and the folder.
    """
    shown = target if shown is None else shown
    suffix = full_suffix(target)
    stem = target.name[: len(target.name) - len(suffix)] if suffix else target.name
    for _ in range(100):
        tmp = target.with_name(f".{stem}.tmp-{secrets.token_hex(4)}{suffix}")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        except OSError as exc:
            raise ValueError(f"{shown}: cannot create a file in folder {target.parent} "
                             f"({exc.strerror})") from None
        os.close(fd)
        return tmp
    raise ValueError(f"{shown}: could not create a temporary file beside it")


def _nearest_existing(folder: Path) -> Path:
    """``folder`` or its nearest ancestor that exists (what ``mkdir(parents=True)`` extends)."""
    while not os.path.lexists(folder) and folder.parent != folder:
        folder = folder.parent
    return folder


def check_output(path, flag: str, *, folder: bool = False, parents: bool | None = None) -> Path:
    """Refuse an output a command could not write, before any work is done; return ``Path(path)``.

    A file (``folder=False``, what :func:`atomic_write` and :func:`atomic_path`
    write): ``path`` must be absent or a regular file (a symbolic link is
    followed, as the writers follow it), never a folder, FIFO, device or
    socket, and its folder must exist, or with ``parents=True`` its nearest
    existing ancestor (the caller makes the rest with ``mkdir(parents=True)``).

    A folder (``folder=True``, for commands that fill one): ``path`` must be
    absent or a folder; ``parents`` defaults to True here, so an absent folder
    needs only its nearest existing ancestor.

    The folder that will receive the files must be writable: ``os.access``
    (write and search) and, to be sure (read-only mounts, ACLs, root, where
    ``os.access`` says yes), a temporary file created there and removed.

    Raises ``ValueError("{flag} {path}: {problem}")``, one line, e.g. ``"--out
    /tmp/p: is a FIFO (named pipe), not a regular file; refusing to replace
    it"`` or ``"--out /ro/x.json: folder /ro is not writable"``.
    """
    given = Path(path)

    def fail(problem: str):
        raise ValueError(f"{flag} {given}: {problem}")

    try:
        target = _followed(given)
        kind = file_kind(target)
    except ValueError as exc:
        fail(getattr(exc, "problem", str(exc)))
    if folder:
        if kind not in (None, "a folder"):
            fail(f"is {kind}, expected a folder")
    else:
        problem = _file_problem(given, target)
        if problem:
            fail(problem)
    if folder and kind == "a folder":
        where = target
    else:
        where = target.parent
        if folder if parents is None else parents:
            where = _nearest_existing(where)
        try:
            where_kind = file_kind(where)
        except ValueError as exc:
            fail(getattr(exc, "problem", str(exc)))
        if where_kind is None:
            fail(f"folder {where} does not exist")
        if where_kind != "a folder":
            fail(f"{where} is {where_kind}, not a folder")
    if not os.access(where, os.W_OK | os.X_OK):
        fail(f"folder {where} is not writable")
    probe = where / f".usnav-write-check-{secrets.token_hex(4)}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        fail(f"cannot create a file in folder {where} ({exc.strerror})")
    os.close(fd)
    os.unlink(probe)
    return given


def _remove(path: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)


@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yield a temporary path to write instead of ``path``; rename it over ``path`` on success.

    The temporary name keeps every suffix of ``path`` (``.seq.nrrd``,
    ``.igs.mha``, ``.tfm``, ``.h5``) because SimpleITK picks the format from
    the extension. The file exists (empty) when yielded.
    """
    target = _target(path)
    tmp = _create_temp(target, Path(path))
    try:
        yield tmp
        try:
            os.replace(tmp, target)
        except OSError as exc:
            raise ValueError(f"{path}: cannot put the written file in place "
                             f"({exc.strerror})") from None
    except BaseException:
        _remove(tmp)
        raise


@contextlib.contextmanager
def atomic_write(path, mode: str = "w", encoding: str = "utf-8"):
    """Open a temporary file for writing (``mode`` ``"w"`` or ``"wb"``); rename it on success."""
    if mode not in ("w", "wb"):
        raise ValueError(f"mode: expected 'w' or 'wb', got {mode!r}")
    kwargs = {} if mode == "wb" else {"encoding": encoding, "newline": "\n"}
    with atomic_path(path) as tmp, open(tmp, mode, **kwargs) as f:
        yield f
