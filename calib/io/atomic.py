"""Write files so that a reader never sees a half-written one.

The output goes to a temporary file beside the target (same folder, hence
same file system) and is renamed over the target with :func:`os.replace`
only once writing succeeded; on any exception the temporary file is removed
and the target is left as it was. No ``fsync``: this protects against our own
failures (an exception, a full disk, a killed process), not against power
loss.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_write", "atomic_path", "full_suffix"]


def full_suffix(path) -> str:
    """Every suffix of the file name, e.g. ``".igs.mha"``, ``".nii.gz"``, ``".mrk.json"``."""
    return "".join(Path(path).suffixes)


def _target(path) -> Path:
    target = Path(path)
    if target.is_dir():
        raise ValueError(f"{target}: is a folder, expected a file name")
    if not target.parent.is_dir():
        raise ValueError(f"{target}: folder {target.parent} does not exist")
    return target


def _create_temp(target: Path) -> Path:
    """Create an empty, unique file beside ``target`` with the same suffixes.

    ``os.open`` with mode 0o666 lets the umask decide the permissions, as for a
    plain ``open``; ``tempfile.mkstemp`` would leave the result private (0o600).
    """
    suffix = full_suffix(target)
    stem = target.name[: len(target.name) - len(suffix)] if suffix else target.name
    for _ in range(100):
        tmp = target.with_name(f".{stem}.tmp-{secrets.token_hex(4)}{suffix}")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return tmp
    raise ValueError(f"{target}: could not create a temporary file beside it")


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
    tmp = _create_temp(target)
    try:
        yield tmp
        os.replace(tmp, target)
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
