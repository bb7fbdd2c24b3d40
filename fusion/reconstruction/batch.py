"""Batch femur reconstruction over many scans: local processes or an existing Dask cluster.

A manifest (CSV with a header row, or JSON: a list of objects or
``{"scans": [...]}``) names one scan per row: ``sequence`` (required),
``image_to_probe`` (a 4×4 file or a PLUS XML; optional when the sequence
holds ``ImageToProbe``), ``reference`` (default ``Tracker``) and ``name``
(default: the sequence's file stem). Relative paths are relative to the
manifest's folder. Each scan writes ``DIR/<name>/femur.stl``,
``report.png`` and ``result.json``; a scan whose ``result.json`` says done
and whose mesh exists is skipped (resume). A scan that fails records its
error in its row and the batch goes on. The batch ends with a summary
table (printed, and written to ``DIR/summary.json`` and ``summary.csv``).

Work runs in-process for one worker, in local processes for more (forked by a
forkserver that has the job's modules loaded)
(``concurrent.futures``), or on a Dask cluster given by its scheduler
address (``distributed.Client``); each worker limits ITK, torch and OpenCV
to ``threads`` threads so that workers do not oversubscribe the cores.
Progress per scan and per stage reaches the caller through a queue
(local processes) or Dask's event topics.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import multiprocessing
import time
import traceback
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from calib.io.atomic import atomic_write
from calib.io.tables import markdown_table

__all__ = ["ScanJob", "read_manifest", "run_scan", "run_batch", "summary_table",
           "write_summary", "DASK_TOPIC"]

DASK_TOPIC = "usnav-reconstruct-progress"
_COLUMNS = ("sequence", "image_to_probe", "reference", "name")


@dataclass
class ScanJob:
    """One manifest row, paths resolved."""

    name: str
    sequence: str
    image_to_probe: str | None = None
    reference: str = "Tracker"
    out_dir: str = ""
    options: dict = field(default_factory=dict)


def _rows_from_csv(path: Path) -> list[dict]:
    text = path.read_text(encoding="utf-8")
    reader = csv.DictReader(io.StringIO(text))
    if reader.fieldnames is None:
        raise ValueError(f"{path}: empty manifest (no header row)")
    fields = [f.strip() for f in reader.fieldnames]
    if "sequence" not in fields:
        raise ValueError(f"{path}: manifest needs a 'sequence' column (has: {', '.join(fields)})")
    unknown = [f for f in fields if f and f not in _COLUMNS]
    if unknown:
        raise ValueError(f"{path}: unknown manifest column(s) {', '.join(unknown)} "
                         f"(known: {', '.join(_COLUMNS)})")
    return [{k.strip(): (v or "").strip() for k, v in row.items() if k} for row in reader]


def _rows_from_json(path: Path) -> list[dict]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if isinstance(data, dict):
        data = data.get("scans")
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a list of scans or {{\"scans\": [...]}}")
    rows = []
    for i, row in enumerate(data):
        if isinstance(row, str):
            row = {"sequence": row}
        if not isinstance(row, dict) or not row.get("sequence"):
            raise ValueError(f"{path}: scan {i + 1} has no 'sequence'")
        unknown = [k for k in row if k not in _COLUMNS]
        if unknown:
            raise ValueError(f"{path}: scan {i + 1}: unknown key(s) {', '.join(unknown)}")
        rows.append({k: ("" if v is None else str(v)) for k, v in row.items()})
    return rows


def _scan_name(sequence: str) -> str:
    name = Path(sequence).name
    for suffix in (".igs.mha", ".seq.mha", ".igs.nrrd", ".seq.nrrd", ".mha", ".mhd", ".nrrd"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return Path(name).stem


def read_manifest(path, out_dir) -> list[ScanJob]:
    """Scans of a CSV/JSON manifest; a malformed manifest is one ValueError."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such manifest file")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        rows = _rows_from_csv(path)
    elif suffix == ".json":
        rows = _rows_from_json(path)
    else:
        raise ValueError(f"{path}: manifest must be .csv or .json")
    if not rows:
        raise ValueError(f"{path}: the manifest lists no scans")
    base = path.parent
    jobs, seen = [], set()
    for i, row in enumerate(rows):
        seq = row.get("sequence", "")
        if not seq:
            raise ValueError(f"{path}: row {i + 1} has an empty 'sequence'")
        name = row.get("name") or _scan_name(seq)
        if name in seen:
            raise ValueError(f"{path}: two scans are named {name!r}; give them a 'name' column")
        if any(c in name for c in "/\\") or name in (".", ".."):
            raise ValueError(f"{path}: row {i + 1}: name {name!r} must be a plain folder name")
        seen.add(name)
        ip = row.get("image_to_probe") or None
        jobs.append(ScanJob(
            name=name,
            sequence=str((base / seq) if not Path(seq).is_absolute() else Path(seq)),
            image_to_probe=None if ip is None else str(
                (base / ip) if not Path(ip).is_absolute() else Path(ip)),
            reference=row.get("reference") or "Tracker",
            out_dir=str(Path(out_dir) / name),
        ))
    return jobs


@contextlib.contextmanager
def _limited_threads(threads: int | None):
    """Limit ITK, torch and OpenCV to ``threads`` threads inside the block (None: no limit);
    the previous limits come back afterwards (a worker may be a thread of this process)."""
    if threads is None:
        yield
        return
    import cv2
    import SimpleITK as sitk
    import torch

    before = (sitk.ProcessObject.GetGlobalDefaultNumberOfThreads(), torch.get_num_threads(),
              cv2.getNumThreads())
    n = max(1, int(threads))
    sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(n)
    torch.set_num_threads(n)
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(before[0])
        torch.set_num_threads(before[1])
        cv2.setNumThreads(before[2])


def _outputs(job: ScanJob) -> dict[str, Path]:
    out = Path(job.out_dir)
    return {"mesh": out / "femur.stl", "report": out / "report.png", "json": out / "result.json"}


def _is_done(job: ScanJob) -> bool:
    files = _outputs(job)
    if not (files["json"].is_file() and files["mesh"].is_file()):
        return False
    try:
        return json.loads(files["json"].read_text(encoding="utf-8")).get("status") == "done"
    except (OSError, json.JSONDecodeError):
        return False


def _reconstruct_into(job: ScanJob, row: dict, emit) -> None:
    from calib.io import load_image_to_probe, read_sequence
    from fusion.reconstruction.pipeline import FemurSettings, reconstruct_femur, write_femur_outputs

    emit("read")
    seq = read_sequence(job.sequence)
    row["frames"] = len(seq)
    p = load_image_to_probe(job.image_to_probe) if job.image_to_probe else None
    settings = FemurSettings(**job.options) if job.options else FemurSettings()
    result = reconstruct_femur(seq, p, job.reference, settings,
                               progress=lambda s, d, t: emit(s, d, t))
    emit("write")
    Path(job.out_dir).mkdir(parents=True, exist_ok=True)
    files = _outputs(job)
    write_femur_outputs(result, files["mesh"], None, files["report"], files["json"],
                        extra={"status": "done", "scan": job.name, "sequence": job.sequence})
    row.update(status="done", triangles=int(result.mesh.n_cells))


def run_scan(job: ScanJob, report: Callable[[tuple], None] | None = None,
             threads: int | None = None) -> dict:
    """Reconstruct one scan into ``job.out_dir``; never raises for a bad scan (status 'failed')."""
    t0 = time.perf_counter()
    row = {"scan": job.name, "status": "failed", "frames": 0, "seconds": 0.0, "triangles": 0,
           "error": ""}

    def emit(stage, done=0, total=0):
        if report is not None:
            report((job.name, stage, done, total))

    if _is_done(job):
        row["status"] = "skipped"
        try:
            prev = json.loads(_outputs(job)["json"].read_text(encoding="utf-8"))
            row.update(frames=prev.get("frames", 0), triangles=prev.get("triangles", 0))
        except (OSError, json.JSONDecodeError):
            pass
        emit("skipped")
        return row
    try:
        with _limited_threads(threads):
            _reconstruct_into(job, row, emit)
    except (ValueError, OSError, RuntimeError, MemoryError) as exc:
        row["error"] = " ".join(str(exc).split()) or type(exc).__name__
    except Exception as exc:  # noqa: BLE001 - a batch records any failure and goes on
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
        row["error"] = f"{type(exc).__name__}: {' '.join(str(exc).split())}{where}"
    row["seconds"] = round(time.perf_counter() - t0, 2)
    emit(row["status"])
    return row


def _run_scan_queued(job: ScanJob, queue, threads: int) -> dict:
    return run_scan(job, queue.put, threads)


def _run_scan_dask(job: ScanJob, threads: int) -> dict:
    from distributed import get_worker

    worker = get_worker()
    return run_scan(job, lambda msg: worker.log_event(DASK_TOPIC, list(msg)), threads)


class _Progress:
    """Two tqdm bars: scans finished, and the stage each running scan is in."""

    def __init__(self, n_scans: int, enabled: bool | None):
        from tqdm import tqdm

        # enabled None: tqdm decides (off when stderr is not a terminal)
        disable = None if enabled is None else not enabled
        self.scans = tqdm(total=n_scans, desc="scans", unit="scan", disable=disable, position=0)
        self.stage = tqdm(total=0, desc="stage", bar_format="{desc}: {postfix}",
                          disable=self.scans.disable, position=1)
        self.current: dict[str, str] = {}

    def event(self, msg) -> None:
        name, stage, done, total = msg
        if stage in ("done", "failed", "skipped"):
            self.current.pop(name, None)
        else:
            self.current[name] = f"{stage} {done}/{total}" if total else stage
        self.stage.set_postfix_str("; ".join(f"{k}: {v}" for k, v in self.current.items()))

    def finished(self, row: dict) -> None:
        self.scans.update(1)
        self.scans.set_postfix_str(f"{row['scan']} {row['status']}")

    def close(self) -> None:
        self.stage.close()
        self.scans.close()


def run_batch(jobs: list[ScanJob], workers: int = 1, dask: str | None = None,
              threads: int | None = None, progress: bool | None = None) -> list[dict]:
    """Run every scan; returns one row per scan in manifest order (see module docstring).

    ``threads`` per worker: default all of them for a single in-process worker,
    1 for local processes and Dask workers (so that they do not oversubscribe).
    """
    if workers < 1:
        raise ValueError(f"--workers: expected at least 1, got {workers}")
    if threads is not None and threads < 1:
        raise ValueError(f"--threads: expected at least 1, got {threads}")
    if threads is None and (dask or workers > 1):
        threads = 1
    rows: dict[str, dict] = {}
    bars = _Progress(len(jobs), progress)
    try:
        if dask:
            rows = _run_dask(jobs, dask, threads, bars)
        elif workers == 1:
            for job in jobs:
                row = run_scan(job, bars.event, threads)
                rows[job.name] = row
                bars.finished(row)
        else:
            rows = _run_local(jobs, workers, threads, bars)
    finally:
        bars.close()
    return [rows[j.name] for j in jobs]


def _drain(queue, bars: _Progress) -> None:
    import queue as queue_mod

    while True:
        try:
            bars.event(queue.get_nowait())
        except queue_mod.Empty:
            return
        except (EOFError, OSError):
            return


def _run_local(jobs, workers, threads, bars) -> dict[str, dict]:
    # forkserver: a clean server process (no torch threads started) imports the job's
    # modules once and forks each worker from itself, which is fork-safe and quick
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["fusion.reconstruction.pipeline", "fusion.reconstruction.batch"])
    rows: dict[str, dict] = {}
    with ctx.Manager() as manager:
        queue = manager.Queue()
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures = {pool.submit(_run_scan_queued, job, queue, threads): job for job in jobs}
            pending = set(futures)
            while pending:
                done, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
                _drain(queue, bars)
                for fut in done:
                    job = futures[fut]
                    try:
                        row = fut.result()
                    except Exception as exc:  # noqa: BLE001 - a crashed worker is a failed scan
                        row = {"scan": job.name, "status": "failed", "frames": 0,
                               "seconds": 0.0, "triangles": 0,
                               "error": f"worker died: {type(exc).__name__}: {exc}"}
                    rows[job.name] = row
                    bars.finished(row)
            _drain(queue, bars)
    return rows


def _run_dask(jobs, address: str, threads: int, bars) -> dict[str, dict]:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise ValueError("--dask: the 'distributed' package is not installed "
                         "(pip install 'dask[distributed]')") from None
    rows: dict[str, dict] = {}
    try:
        client = Client(address, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise ValueError(f"--dask {address}: cannot reach the scheduler ({exc})") from None
    try:
        client.subscribe_topic(DASK_TOPIC, lambda event: bars.event(tuple(event[1])))
        futures = {client.submit(_run_scan_dask, job, threads, pure=False, key=f"scan-{job.name}-"
                                 f"{time.time_ns()}"): job for job in jobs}
        for fut in as_completed(list(futures)):
            job = futures[fut]
            try:
                row = fut.result()
            except Exception as exc:  # noqa: BLE001 - a lost task is a failed scan
                row = {"scan": job.name, "status": "failed", "frames": 0, "seconds": 0.0,
                       "triangles": 0, "error": f"dask task failed: {type(exc).__name__}: {exc}"}
            rows[job.name] = row
            bars.finished(row)
        client.unsubscribe_topic(DASK_TOPIC)
    finally:
        client.close()
    return rows


def summary_table(rows: list[dict]) -> str:
    """Markdown table of the batch's rows."""
    return markdown_table(rows, ["scan", "status", "frames", "triangles", "seconds", "error"])


def write_summary(rows: list[dict], out_dir) -> dict[str, Path]:
    """``summary.json`` and ``summary.csv`` in ``out_dir``, atomically."""
    out = Path(out_dir)
    files = {"json": out / "summary.json", "csv": out / "summary.csv"}
    with atomic_write(files["json"]) as fh:
        json.dump({"scans": rows}, fh, indent=2)
    cols = ["scan", "status", "frames", "triangles", "seconds", "error"]
    with atomic_write(files["csv"]) as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
    return files
