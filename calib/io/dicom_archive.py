"""The frame archive of seed 003's image archiving module: a folder of DICOM series and its journal.

``<out>/<SeriesInstanceUID>/<InstanceNumber>.dcm`` holds the frames, one new
series each time an archive is opened (:class:`FrameArchive`), and
``<out>/archive-state.jsonl`` the journal: one JSON line per event, appended
and flushed as it happens, so that a restart neither redoes nor skips a
frame and the archive is the C-STORE queue:

* ``{"event": "series", "series": UID, "frames": FOLDER, "template": FILE, "time": ...}``
* ``{"event": "archived", "frame": NAME, "file": "UID/7.dcm", "instance": 7}``
* ``{"event": "skipped", "frame": NAME, "reason": "..."}`` (a corrupt frame, not retried)
* ``{"event": "sent", "file": "UID/7.dcm", "node": "HOST:PORT:AET"}`` (acknowledged)

A frame is taken once, by file name, in natural name order (``f2`` before
``f10``); the DICOM file is written (atomically) before its ``archived``
line, so a crash in between redoes that frame rather than losing it. A
torn last line (a crash while appending) is ignored. One process at a time
uses an archive (an exclusive lock on the journal).

With ``watch=True`` :meth:`FrameArchive.ready_frames` leaves a frame that
may still be being written (its size or time changed since the last poll,
or a JPG/PNG without its end marker, while younger than ``settle_s``) for
the next poll, and everything after it, so the order is kept.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from calib.io.atomic import check_output
from calib.io.dicom_frames import (
    FRAME_SUFFIXES,
    frame_dataset,
    frame_looks_complete,
    frame_time,
    new_uid,
    read_frame,
    read_template,
    template_spacing,
    write_dicom,
)
from calib.io.errors import FileFormatError, file_kind

__all__ = ["STATE_NAME", "ArchiveState", "FrameArchive", "FrameResult", "natural_key",
           "run_archive"]

STATE_NAME = "archive-state.jsonl"


def natural_key(name: str) -> tuple:
    """Sort key putting ``frame2.jpg`` before ``frame10.jpg`` (digit runs compared as numbers)."""
    parts = re.split(r"(\d+)", name)
    return tuple(int(p) if i % 2 else p.lower() for i, p in enumerate(parts)) + (name,)


@dataclass
class FrameResult:
    """What became of one frame: ``file`` (the DICOM written) or ``error`` (why it was skipped)."""

    frame: Path
    file: Path | None = None
    instance: int | None = None
    error: str | None = None


class ArchiveState:
    """The journal ``<out>/archive-state.jsonl``: what was archived, skipped and sent where."""

    def __init__(self, out: Path):
        self.out = Path(out)
        self.path = self.out / STATE_NAME
        self.archived: dict[str, str] = {}   # frame name -> file, relative to out
        self.skipped: dict[str, str] = {}    # frame name -> reason
        self.files: list[str] = []           # archived files, in order
        self.sent: dict[str, set[str]] = {}  # node -> files acknowledged
        self.frames_dir: str | None = None
        self.unreadable_lines = 0
        self._lock = threading.Lock()
        kind = file_kind(self.path)
        if kind not in (None, "a regular file"):
            raise ValueError(f"--out {self.out}: {STATE_NAME} is {kind}, not a regular file")
        self._read()
        self._fh = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - held open
        try:
            import fcntl

            fcntl.flock(self._fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except ImportError:  # not POSIX: no lock
            pass
        except OSError:
            self._fh.close()
            raise ValueError(f"--out {self.out}: another usnav archive is using this archive "
                             f"(its {STATE_NAME} is locked)") from None
        if self._torn:
            self._fh.write("\n")
            self._fh.flush()

    def _read(self) -> None:
        self._torn = False
        if not self.path.exists():
            return
        text = self.path.read_text(encoding="utf-8", errors="replace")
        self._torn = bool(text) and not text.endswith("\n")
        for line in text.splitlines():
            if not line.strip():
                continue
            try:
                event = json.loads(line)
                self._apply(event)
            except (ValueError, TypeError, KeyError, AttributeError):
                self.unreadable_lines += 1

    def _apply(self, e: dict) -> None:
        kind = e["event"]
        if kind == "series":
            self.frames_dir = self.frames_dir or str(e["frames"])
        elif kind == "archived":
            self.archived[str(e["frame"])] = str(e["file"])
            self.files.append(str(e["file"]))
        elif kind == "skipped":
            self.skipped[str(e["frame"])] = str(e.get("reason", ""))
        elif kind == "sent":
            self.sent.setdefault(str(e["node"]), set()).add(str(e["file"]))

    def done(self, name: str) -> bool:
        return name in self.archived or name in self.skipped

    def unsent(self, node: str) -> list[str]:
        """Archived files (relative to ``out``) not yet acknowledged by ``node``, in order."""
        sent = self.sent.get(node, set())
        return [f for f in self.files if f not in sent]

    def record(self, event: dict) -> None:
        """Apply ``event`` and append it to the journal (thread-safe)."""
        line = json.dumps(event, ensure_ascii=False)
        with self._lock:
            self._apply(event)
            self._fh.write(line + "\n")
            self._fh.flush()

    def close(self) -> None:
        with self._lock:
            if not self._fh.closed:
                self._fh.close()


class FrameArchive:
    """Turn the frame grabber's JPG/PNG files of ``frames`` into DICOM in ``out`` (see module doc).

    ``template`` is the scanner's DICOM (:func:`calib.io.dicom_frames.read_template`,
    read first: a file that is not DICOM fails before anything else);
    ``spacing_mm`` the (x, y) pixel spacing, else the template's ultrasound
    region, else a ``ValueError``. Use as a context manager, or :meth:`close`.
    """

    def __init__(self, out, frames, template, *, spacing_mm=None, colour: str = "auto",
                 settle_s: float = 1.0):
        self.template_path = Path(template)
        self.template = read_template(template)
        if spacing_mm is None:
            spacing_mm = template_spacing(self.template)
            if spacing_mm is None:
                raise ValueError(f"--template {template}: no pixel spacing in it (no ultrasound "
                                 f"region (0018,6011) in cm, no Pixel Spacing); give --spacing "
                                 f"SX,SY in mm")
        self.spacing_mm = (float(spacing_mm[0]), float(spacing_mm[1]))
        self.frames = Path(frames)
        kind = file_kind(self.frames)
        if kind != "a folder":
            raise ValueError(f"--frames {frames}: " + ("no such folder" if kind is None
                                                       else f"is {kind}, not a folder"))
        self.out = check_output(out, "--out", folder=True)
        self.out.mkdir(parents=True, exist_ok=True)
        self.colour, self.settle_s = colour, float(settle_s)
        self.state = ArchiveState(self.out)
        here = str(self.frames.resolve())
        if self.state.frames_dir is not None and self.state.frames_dir != here:
            self.state.close()
            raise ValueError(f"--out {out}: this archive holds the frames of "
                             f"{self.state.frames_dir}, not {here}; use another --out")
        self.series_uid = new_uid()
        self.started = dt.datetime.now().astimezone()
        self.instance = 0
        self._seen: dict[str, tuple[int, int]] = {}

    # ------------------------------------------------------------ frames

    def _candidates(self) -> list[Path]:
        names = []
        with os.scandir(self.frames) as it:
            for entry in it:
                name = entry.name
                if name.startswith((".", "~")) or not name.lower().endswith(FRAME_SUFFIXES):
                    continue
                if self.state.done(name):
                    continue
                try:
                    if not entry.is_file():
                        continue
                except OSError:
                    continue
                names.append(name)
        return [self.frames / n for n in sorted(names, key=natural_key)]

    def ready_frames(self, watch: bool = False) -> list[Path]:
        """The frames not yet taken, in name order; with ``watch``, only those surely complete."""
        frames = self._candidates()
        if not watch:
            return frames
        now, ready = time.time(), []
        for path in frames:
            try:
                st = path.stat()
            except OSError:
                break
            key = (st.st_size, st.st_mtime_ns)
            young = now - st.st_mtime < self.settle_s
            if young and self._seen.get(path.name) != key:
                self._seen[path.name] = key  # changed since the last poll: look again later
                break
            ready.append(path)
        return ready

    def archive(self, path, watch: bool = False) -> FrameResult | None:
        """Convert and archive one frame; None when (``watch``) it looks unfinished, for later."""
        path = Path(path)
        try:
            st = path.stat()
            data = path.read_bytes()
        except OSError as exc:
            return self._skip(path, f"cannot be read ({exc.strerror})")
        if watch and not frame_looks_complete(data, path.suffix) and \
                time.time() - st.st_mtime < self.settle_s * 2:
            return None
        try:
            pixels = read_frame(path, self.colour, data=data)
        except FileFormatError as exc:
            return self._skip(path, exc.problem)
        if self.instance == 0:
            (self.out / self.series_uid).mkdir(exist_ok=True)
            self.state.record({"event": "series", "series": self.series_uid,
                               "frames": str(self.frames.resolve()),
                               "template": str(self.template_path.resolve()),
                               "time": self.started.isoformat()})
        number = self.instance + 1
        ds = frame_dataset(pixels, self.template, series_uid=self.series_uid, instance=number,
                           spacing_mm=self.spacing_mm, acquired=frame_time(path, st),
                           series_time=self.started, source=path.name,
                           lossy=path.suffix.lower() != ".png")
        rel = f"{self.series_uid}/{number}.dcm"
        write_dicom(self.out / rel, ds)
        self.instance = number
        self.state.record({"event": "archived", "frame": path.name, "file": rel,
                           "instance": number})
        return FrameResult(path, self.out / rel, number)

    def _skip(self, path: Path, reason: str) -> FrameResult:
        self.state.record({"event": "skipped", "frame": path.name, "reason": reason})
        return FrameResult(path, error=f"{path}: {reason}")

    # ------------------------------------------------------------ sending

    def unsent(self, node: str) -> list[Path]:
        """Archived files ``node`` has not acknowledged (this run's and earlier runs'), in order."""
        return [self.out / rel for rel in self.state.unsent(node)]

    def mark_sent(self, file, node: str) -> None:
        """Record that ``node`` acknowledged ``file`` (thread-safe; the sender's callback)."""
        rel = Path(file).resolve().relative_to(self.out.resolve()).as_posix()
        self.state.record({"event": "sent", "file": rel, "node": node})

    def close(self) -> None:
        self.state.close()

    def __enter__(self) -> FrameArchive:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def run_archive(archive: FrameArchive, *, sender=None, watch: bool = False,
                stop_after: int | None = None, poll_s: float = 0.1,
                on_result: Callable[[FrameResult], None] | None = None,
                stop: threading.Event | None = None) -> tuple[int, int]:
    """Take the frames of ``archive.frames`` in name order; returns (archived, skipped).

    Every archived file is put on ``sender`` (a :class:`calib.io.dicom_send.CStoreSender`
    or anything with ``put(path)``). Without ``watch`` the frames there now
    are taken; with it the folder is polled every ``poll_s`` seconds until
    ``stop`` is set (or Ctrl-C). ``stop_after`` ends the run after that many
    frames (archived or skipped).
    """
    archived = skipped = 0
    while True:
        for path in archive.ready_frames(watch):
            if stop is not None and stop.is_set():
                return archived, skipped
            result = archive.archive(path, watch=watch)
            if result is None:  # unfinished: next poll, and the frames after it too
                break
            if result.file is not None:
                archived += 1
                if sender is not None:
                    sender.put(result.file)
            else:
                skipped += 1
            if on_result is not None:
                on_result(result)
            if stop_after is not None and archived + skipped >= stop_after:
                return archived, skipped
        if not watch or (stop is not None and stop.is_set()):
            return archived, skipped
        if stop is not None:
            stop.wait(poll_s)
        else:
            time.sleep(poll_s)
