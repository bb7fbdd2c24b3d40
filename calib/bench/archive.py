"""``usnav bench archive``: frame-grabber JPGs to archived DICOM, with and without C-STORE.

Seed 003's image archiving module converts the frame grabber's JPGs into
DICOM with one scanner DICOM's tags, archives them and sends them on at a
stable 10 Hz (DCMTK, multithreaded). This benchmark makes ``--frames``
820 × 616 speckle-like JPGs (grey content in colour JPGs, as a grabber
gives them) and a template DICOM in a temporary folder, then measures the
frames per second of :func:`calib.io.dicom_archive.run_archive` from JPG to
DICOM written, and again with every frame sent by C-STORE to an in-process
storage SCP on loopback (:class:`calib.sim.dicom_node.StorageNode`), timed
until the last frame is acknowledged. The reference row is the paper's
10 Hz; the goal is ≥ 30 frames/s.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

    from calib.sim.dicom_node import StorageNode

__all__ = ["add_benchmarks", "run_archive_benchmark", "speckle_frame", "write_template"]

SEED003_HZ = 10.0
GOAL_HZ = 30.0
SIZE = (820, 616)  # columns, rows
SPACING_MM = (0.2, 0.2)
COLUMNS = ["method", "measure", "ours", "reference", "note"]


def speckle_frame(rng: np.random.Generator, cols: int = SIZE[0], rows: int = SIZE[1]
                  ) -> np.ndarray:
    """A B-mode-like uint8 frame: Rayleigh speckle in a sector, bright layers, black around."""
    import cv2
    import numpy as np

    speckle = rng.rayleigh(1.0, (rows, cols)).astype(np.float32)
    speckle = cv2.GaussianBlur(speckle, (0, 0), sigmaX=1.2, sigmaY=0.6)
    yy, xx = np.mgrid[0:rows, 0:cols].astype(np.float32)
    tissue = 0.6 + 0.4 * np.sin(yy / 37.0 + rng.uniform(0, 6)) ** 2
    for depth in rng.uniform(0.2, 0.9, 3) * rows:
        tissue += 1.5 * np.exp(-((yy - depth - 20 * np.sin(xx / 90.0)) / 4.0) ** 2)
    image = speckle * tissue * 70.0 * np.exp(-yy / (2.5 * rows))
    apex_x, apex_y = cols / 2.0, -0.1 * rows
    angle = np.abs(np.arctan2(xx - apex_x, yy - apex_y))
    radius = np.hypot(xx - apex_x, yy - apex_y)
    image[(angle > 0.6) | (radius < 0.15 * rows) | (radius > 1.05 * rows)] = 0
    return np.clip(image, 0, 255).astype(np.uint8)


def write_template(path, spacing_mm=SPACING_MM, size=SIZE, region: bool = True) -> Path:
    """A scanner-like US DICOM (patient, study, equipment, an ultrasound region) at ``path``.

    ``spacing_mm`` (x, y) goes into the region (in cm), covering ``size``
    (columns, rows); ``region=False`` leaves the region out. No pixels.
    """
    from pydicom.dataset import Dataset, FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian

    from calib.io.dicom_frames import US_IMAGE_STORAGE, new_uid, write_dicom

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = US_IMAGE_STORAGE
    meta.MediaStorageSOPInstanceUID = new_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(None, Dataset(), file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID, ds.SOPInstanceUID = US_IMAGE_STORAGE, meta.MediaStorageSOPInstanceUID
    ds.PatientName, ds.PatientID, ds.PatientBirthDate, ds.PatientSex = \
        "Phantom^Abdomen", "USNAV-0001", "19700101", "O"
    ds.StudyInstanceUID, ds.StudyID, ds.AccessionNumber = new_uid(), "1", "A0001"
    ds.StudyDate, ds.StudyTime, ds.StudyDescription = "20250312", "101500", "puncture"
    ds.ReferringPhysicianName = ""
    ds.Manufacturer, ds.ManufacturerModelName = "Philips", "Affiniti 30"
    ds.InstitutionName, ds.StationName, ds.SoftwareVersions = "Bench", "US01", "1.0"
    ds.Modality, ds.SeriesInstanceUID, ds.SeriesNumber = "US", new_uid(), 1
    if not region:
        return write_dicom(path, ds)
    item = Dataset()
    item.RegionSpatialFormat, item.RegionDataType, item.RegionFlags = 1, 1, 0
    item.RegionLocationMinX0, item.RegionLocationMinY0 = 0, 0
    item.RegionLocationMaxX1, item.RegionLocationMaxY1 = size[0] - 1, size[1] - 1
    item.PhysicalUnitsXDirection = item.PhysicalUnitsYDirection = 3
    item.PhysicalDeltaX, item.PhysicalDeltaY = spacing_mm[0] / 10.0, spacing_mm[1] / 10.0
    ds.SequenceOfUltrasoundRegions = [item]
    return write_dicom(path, ds)


def _make_frames(folder: Path, n: int, seed: int) -> None:
    import cv2
    import numpy as np

    rng = np.random.default_rng(seed)
    base = [speckle_frame(rng) for _ in range(min(n, 8))]
    for i in range(n):
        grey = np.roll(base[i % len(base)], i, axis=1)
        cv2.imwrite(str(folder / f"frame_{i:05d}.jpg"), cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 90])


def _one_run(frames: Path, template: Path, out: Path, node: StorageNode | None):
    """Seconds from the first frame to the last written (and acknowledged), and the counts."""
    from calib.io.dicom_archive import FrameArchive, run_archive
    from calib.io.dicom_send import CStoreSender, parse_node

    archive = FrameArchive(out, frames, template)
    sender = None
    try:
        if node is not None:
            sender = CStoreSender(parse_node(node.address),
                                  lambda p: archive.mark_sent(p, node.address))
            sender.start()
        t0 = time.perf_counter()
        archived, skipped = run_archive(archive, sender=sender)
        written = time.perf_counter() - t0
        if sender is not None:
            if not sender.drain(120.0):
                raise RuntimeError(f"the loopback node did not acknowledge {sender.queued} "
                                   f"frames in 120 s")
        total = time.perf_counter() - t0
    finally:
        left = sender.close(0.0) if sender is not None else 0
        archive.close()
    return written, total, archived, skipped, left


NODE_DOWN_S = 10.0


def _node_down_row(frames: Path, template: Path, out: Path, down_s: float) -> dict:
    """Frames archived at 10 Hz while the DICOM node is down for ``down_s``, then up."""
    import threading

    from calib.io.dicom_archive import FrameArchive, run_archive
    from calib.io.dicom_send import CStoreSender, parse_node
    from calib.sim.dicom_node import StorageNode, free_port

    node = StorageNode(port=free_port(), keep_pixels=False)
    archive = FrameArchive(out, frames, template)
    sender = CStoreSender(parse_node(node.address),
                          lambda path: archive.mark_sent(path, node.address), timeout_s=2.0)
    sender.start()
    timer = threading.Timer(down_s, node.start)
    t0 = time.perf_counter()
    timer.start()
    try:
        archived, _ = run_archive(archive, sender=sender,
                                  on_result=lambda result: time.sleep(0.1))  # 10 Hz
        drained = sender.drain(120.0)
        total = time.perf_counter() - t0
    finally:
        timer.join()
        left = sender.close(0.0)
        archive.close()
        received, unique = node.count, len(set(node.uids))
        node.stop()
    return {"method": f"usnav archive --send, node down for the first {down_s:g} s",
            "measure": "frames received / archived (none lost, none twice)",
            "ours": f"{unique}/{archived}", "reference": f"{archived}/{archived}",
            "note": f"frames at 10 Hz; {received} C-STOREs received ({received - unique} "
                    f"repeated), {left} left unsent, all acknowledged after {total:.1f} s"
                    + ("" if drained else "; NOT drained in 120 s")}


def run_archive_benchmark(n_frames: int = 200, seed: int = 0) -> tuple[list[dict], dict]:
    """The rows (see the module's docstring) and the settings."""
    import cv2
    import numpy as np

    from calib.sim.dicom_node import StorageNode

    rows = []
    with tempfile.TemporaryDirectory(prefix="usnav-bench-archive-") as tmp:
        tmp = Path(tmp)
        frames = tmp / "frames"
        frames.mkdir()
        _make_frames(frames, n_frames, seed)
        template = write_template(tmp / "template.dcm")
        jpg_kb = np.mean([p.stat().st_size for p in frames.iterdir()]) / 1024
        _one_run(frames, template, tmp / "warm-up", None)  # imports, caches
        written, _, archived, skipped, _ = _one_run(frames, template, tmp / "plain", None)
        fps = archived / written
        rows.append({"method": "usnav archive (pydicom, OpenCV)",
                     "measure": "frames/s, JPG → DICOM written", "ours": round(fps, 1),
                     "reference": SEED003_HZ,
                     "note": f"{archived} frames {SIZE[0]}×{SIZE[1]} ({jpg_kb:.0f} kB JPG), "
                             f"{1000 * written / archived:.1f} ms each, one thread; goal ≥ "
                             f"{GOAL_HZ:g}" + (f"; {skipped} skipped" if skipped else "")})
        with StorageNode(keep_pixels=False) as node:
            written, total, archived, _, left = _one_run(frames, template, tmp / "sent", node)
            received = node.count
        rows.append({"method": "usnav archive --send (pynetdicom)",
                     "measure": "frames/s, JPG → DICOM written + C-STORE acknowledged",
                     "ours": round(archived / total, 1), "reference": SEED003_HZ,
                     "note": f"loopback SCP in this process; {received}/{archived} received, "
                             f"{left} unsent; archiving alone {archived / written:.1f} frames/s "
                             f"meanwhile"})
        rows.append(_node_down_row(frames, template, tmp / "down", NODE_DOWN_S))
        rows.append({"method": "seed 003 (DCMTK, multithreaded)",
                     "measure": "stable storage and transmission rate (Hz)", "ours": "—",
                     "reference": SEED003_HZ, "note": "§III software, module 1"})
    settings = {"frames": n_frames, "size": list(SIZE), "spacing_mm": list(SPACING_MM),
                "seed": seed, "cpus": os.cpu_count(), "goal_hz": GOAL_HZ,
                "opencv_threads": cv2.getNumThreads()}
    return rows, settings


def add_benchmarks(bench: argparse._SubParsersAction) -> None:
    """Register ``usnav bench archive``."""
    p = bench.add_parser(
        "archive", help="frame-grabber JPGs to DICOM: frames/s archived, and with C-STORE",
        description="Frames per second of usnav archive from 820×616 JPGs to DICOM written, and "
        "with C-STORE to an in-process storage SCP on loopback, beside seed 003's 10 Hz.")
    p.add_argument("--frames", type=int, default=200, metavar="N",
                   help="number of frames (default 200)")
    p.add_argument("--quick", action="store_true", help="60 frames")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", metavar="DIR", help="folder (or .json file) for the JSON report")
    p.set_defaults(func=_bench)


def _bench(args: argparse.Namespace) -> int:
    from calib.bench.report import report

    n = 60 if args.quick else args.frames
    if n < 1:
        raise ValueError(f"--frames: expected a positive number, got {n}")
    rows, settings = run_archive_benchmark(n, args.seed)
    report("archive", rows, args.out, settings, COLUMNS)
    return 0
