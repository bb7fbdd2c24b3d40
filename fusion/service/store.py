"""Append-only record of every request the service received and every result it gave (SQLite).

The store is what lets the service say afterwards what it answered and why,
and resume after a crash: each received message or upload becomes a
``requests`` row (with the SHA-256 of its body) as soon as it is read, and
each registration outcome a ``results`` row, committed *before* the answer
goes out. On start the service reads the last successful result of the same
session to warm-start the next registration (seed 003 §IV-C starts each
search from the previous transform).

SQLite in write-ahead-log mode (https://www.sqlite.org/wal.html): readers
do not block the writer, and a committed transaction survives the process
being killed. ``synchronous=NORMAL`` (the default here) keeps that guarantee
for process crashes and may lose the last commits on a power cut;
``FULL`` syncs every commit to disk as well. Rows are only ever inserted,
with one exception: on start (:meth:`Store.mark_interrupted`) a frame left
``accepted`` with no result, by a service killed before it answered, is
marked ``interrupted`` so that no request stays "in progress" forever.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from pathlib import Path

import numpy as np

__all__ = ["Store", "matrix_text", "matrix_from_text"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS requests (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    received_at REAL NOT NULL,
    session TEXT NOT NULL,
    source TEXT NOT NULL,
    kind TEXT NOT NULL,
    device TEXT,
    timestamp REAL,
    checksum TEXT,
    status TEXT NOT NULL,
    detail TEXT
);
CREATE TABLE IF NOT EXISTS results (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    request_id INTEGER NOT NULL REFERENCES requests(id),
    pose_request_id INTEGER REFERENCES requests(id),
    finished_at REAL NOT NULL,
    session TEXT NOT NULL,
    status TEXT NOT NULL,
    error TEXT,
    input_checksum TEXT,
    us2d_from_us3d TEXT,
    ib_from_if TEXT,
    pb_from_ct TEXT,
    similarity REAL,
    registration_s REAL,
    latency_s REAL
);
CREATE INDEX IF NOT EXISTS results_ok ON results(session, status, id);
"""


def matrix_text(m) -> str | None:
    """A 4×4 as JSON (row-major nested lists, full precision); None stays None."""
    if m is None:
        return None
    return json.dumps(np.asarray(m, dtype=np.float64).tolist())


def matrix_from_text(text: str | None) -> np.ndarray | None:
    if text is None:
        return None
    return np.array(json.loads(text), dtype=np.float64)


class Store:
    """One SQLite file, one connection shared by the service's threads under a lock."""

    def __init__(self, path, synchronous: str = "NORMAL"):
        self.path = Path(path)
        self._lock = threading.Lock()
        try:
            self._db = sqlite3.connect(str(self.path), check_same_thread=False,
                                       isolation_level=None, timeout=10.0)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute(f"PRAGMA synchronous={str(synchronous).upper()}")
            self._db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as exc:
            raise ValueError(f"{self.path}: cannot open the store ({exc})") from None

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def _insert(self, table: str, row: dict) -> int:
        cols = ", ".join(row)
        marks = ", ".join("?" for _ in row)
        with self._lock:
            cur = self._db.execute(f"INSERT INTO {table} ({cols}) VALUES ({marks})",
                                   tuple(row.values()))
            return int(cur.lastrowid)

    def add_request(self, session: str, source: str, kind: str, status: str,
                    device: str | None = None, timestamp: float | None = None,
                    checksum: str | None = None, detail: dict | None = None) -> int:
        """Append a received input; returns its id."""
        return self._insert("requests", {
            "received_at": time.time(), "session": session, "source": source, "kind": kind,
            "device": device, "timestamp": timestamp, "checksum": checksum, "status": status,
            "detail": json.dumps(detail, allow_nan=False, default=str) if detail else None,
        })

    def add_result(self, session: str, request_id: int, status: str, *,
                   pose_request_id: int | None = None, error: str | None = None,
                   input_checksum: str | None = None, us2d_from_us3d=None, ib_from_if=None,
                   pb_from_ct=None, similarity: float | None = None,
                   registration_s: float | None = None, latency_s: float | None = None) -> int:
        """Append the outcome of a frame (``ok``, ``error`` or ``dropped``); returns its id."""
        return self._insert("results", {
            "request_id": request_id, "pose_request_id": pose_request_id,
            "finished_at": time.time(), "session": session, "status": status, "error": error,
            "input_checksum": input_checksum, "us2d_from_us3d": matrix_text(us2d_from_us3d),
            "ib_from_if": matrix_text(ib_from_if), "pb_from_ct": matrix_text(pb_from_ct),
            "similarity": None if similarity is None else float(similarity),
            "registration_s": registration_s, "latency_s": latency_s,
        })

    def mark_interrupted(self, kinds=("IMAGE", "HTTP_IMAGE")) -> int:
        """Frames ``accepted`` but never answered (no result row) become ``interrupted``.

        Only for a service starting on this store (it holds the session lock, so no
        other service has frames in flight); returns how many were marked.
        """
        kinds = tuple(kinds)
        marks = ", ".join("?" for _ in kinds)
        with self._lock:
            cur = self._db.execute(
                f"UPDATE requests SET status = 'interrupted' WHERE status = 'accepted' "
                f"AND kind IN ({marks}) AND NOT EXISTS "
                "(SELECT 1 FROM results WHERE results.request_id = requests.id)", kinds)
            return int(cur.rowcount)

    def last_ok_result(self, session: str) -> dict | None:
        """The newest successful result of ``session`` (matrices as arrays), or None."""
        with self._lock:
            cur = self._db.execute(
                "SELECT * FROM results WHERE session = ? AND status = 'ok' "
                "ORDER BY id DESC LIMIT 1", (session,))
            row = cur.fetchone()
            names = [d[0] for d in cur.description]
        if row is None:
            return None
        out = dict(zip(names, row, strict=True))
        for key in ("us2d_from_us3d", "ib_from_if", "pb_from_ct"):
            out[key] = matrix_from_text(out[key])
        return out

    def counts(self, session: str | None = None) -> dict:
        """Requests by (kind, status) and results by status."""
        where, args = ("WHERE session = ?", (session,)) if session else ("", ())
        with self._lock:
            req = self._db.execute(
                f"SELECT kind, status, COUNT(*) FROM requests {where} GROUP BY kind, status",
                args).fetchall()
            res = self._db.execute(
                f"SELECT status, COUNT(*) FROM results {where} GROUP BY status", args).fetchall()
        return {"requests": {f"{k}:{s}": n for k, s, n in req},
                "results": {s: n for s, n in res}}

    def rows(self, table: str) -> list[dict]:
        """Every row of ``requests`` or ``results`` (for audits and tests)."""
        if table not in ("requests", "results"):
            raise ValueError(f"table: expected 'requests' or 'results', got {table!r}")
        with self._lock:
            cur = self._db.execute(f"SELECT * FROM {table} ORDER BY id")
            names = [d[0] for d in cur.description]
            return [dict(zip(names, r, strict=True)) for r in cur.fetchall()]
