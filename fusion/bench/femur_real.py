"""``usnav bench femur --real``: the bone surface on the real L14 sweep beside the two phantoms.

No true mesh exists for the real recording (``plus-bone-l14``: 21 tracked
frames of 820 × 616 pixels, 0.085 mm), so it is scored by checks that fail
when the surface is wrong (:mod:`fusion.reconstruction.real_checks`): the
mesh cut by each frame's plane against the frame's echo ridge (median and
95th percentile, mm) and the surfaces of the odd and the even frames
against each other (split half). The same checks run on the digital femur
phantom and on its ``fascia`` variant (bright fascia lines, a grey shadow,
black columns beside the field, like the recording), where the error to the
true bone mesh is known too, so the real figures can be read against it.
A row for 10 of the real frames at uneven spacing (gaps of 1 to 4 frames)
shows a freehand sweep's. Also: the frames where bone was found, the job's seconds, the whole
``usnav reconstruct femur`` command's on the real sweep (a fresh process:
start-up, reading, writing the mesh; for the phantoms the job's), and the
contour picture of the real
sweep (``femur_real_contours.png`` beside the JSON).
"""

from __future__ import annotations

import time
from pathlib import Path

__all__ = ["run_real_benchmark", "REAL_FOLDER"]

REAL_FOLDER = "plus-bone-l14"
_TARGETS = {"frames_found": 19, "ridge_median_mm": 0.3, "ridge_p95_mm": 0.8,
            "split_median_mm": 0.3, "command_s": 10.0}


def _default_data() -> Path:
    return Path(__file__).resolve().parents[3] / "shared" / "data"


def _checked(name: str, seq, probe_from_image, reference: str, frames, truth=None,
             visible=None, t_read: float = 0.0, picture=None) -> dict:
    from fusion.reconstruction.pipeline import reconstruct_femur, surface_errors
    from fusion.reconstruction.real_checks import contour_picture, ridge_distances, split_half

    t = time.perf_counter()
    res = reconstruct_femur(seq, probe_from_image, reference)
    job_s = time.perf_counter() - t
    ridge = ridge_distances(res, frames)
    half = split_half(seq, probe_from_image, reference)
    row = {"sweep": name, "segmentation": res.segmentation, "frames": res.frames_used,
           "frames_found": int(res.found.sum()), "skipped": res.skipped_frames,
           "ridge_median_mm": ridge["median_mm"], "ridge_p95_mm": ridge["p95_mm"],
           "ridge_points": ridge["points"], "ridge_window_edge": ridge["window_edge"],
           "split_median_mm": half["median_mm"], "split_p95_mm": half["p95_mm"],
           "job_s": job_s, "command_s": job_s + t_read}
    if res.confidence is not None:
        row["confidence_median"] = float(sorted(res.confidence)[len(res.confidence) // 2])
    if truth is not None:
        err = surface_errors(res.upper, truth, visible)
        row.update(truth_mean_mm=err["mean"], truth_p95_mm=err["p95"],
                   coverage_1mm=err.get("coverage_1mm", float("nan")))
    if picture is not None:
        contour_picture(res, frames, picture)
        row["picture"] = str(picture)
    return row


def _command_seconds(folder: Path) -> float:
    """Wall seconds of the whole ``usnav reconstruct femur`` on the real sweep (start-up,
    reading, the job and writing the mesh), in a fresh process."""
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "planning.cli", "reconstruct", "femur", "--sequence",
               str(folder / "BoneUltrasound_L14.igs.mha"), "--image-to-probe",
               str(folder / "BoneUltrasound_L14_config.xml"), "--reference", "Reference",
               "--out", str(Path(tmp) / "bone.stl")]
        t = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, encoding="utf-8", check=False)
        seconds = time.perf_counter() - t
    if done.returncode != 0:
        raise RuntimeError(f"usnav reconstruct femur failed: {done.stderr.strip()}")
    return seconds


def run_real_benchmark(quick: bool = False, seed: int = 2, data=None, out=None) -> list[dict]:
    """The real sweep's checks beside the digital and fascia phantoms' (module docstring)."""
    from calib.bench.report import report, write_benchmark_json
    from calib.io import load_image_to_probe, read_sequence
    from fusion.phantoms.femur import make_femur_case

    data = _default_data() if data is None else Path(data)
    folder = data / REAL_FOLDER
    out = None if out is None else Path(out)
    target = None if out is None else (out / "femur_real.json" if out.suffix != ".json"
                                       else out)
    rows: list[dict] = []
    settings = {"quick": quick, "seed": seed, "data": str(folder), "targets": _TARGETS}
    if (folder / "BoneUltrasound_L14.igs.mha").is_file():
        t = time.perf_counter()
        seq = read_sequence(folder / "BoneUltrasound_L14.igs.mha")
        p = load_image_to_probe(folder / "BoneUltrasound_L14_config.xml")
        t_read = time.perf_counter() - t
        pic = None if target is None else target.with_name("femur_real_contours.png")
        if pic is not None:
            pic.parent.mkdir(parents=True, exist_ok=True)
        row = _checked(f"{REAL_FOLDER} (real, no true mesh)", seq, p, "Reference",
                       seq.frames, t_read=t_read, picture=pic)
        row["command_s"] = _command_seconds(folder)
        rows.append(row)
        # freehand with uneven spacing: 10 of the 21 frames, gaps of 1 to 4 frames
        from fusion.reconstruction.real_checks import subsequence

        keep = [0, 1, 2, 5, 6, 10, 11, 12, 16, 20]
        sub = subsequence(seq, keep)
        rows.append(_checked(f"{REAL_FOLDER}, frames {','.join(map(str, keep))} (uneven)", sub,
                             p, "Reference", sub.frames))
    else:
        settings["real_data"] = f"absent ({folder}); the real sweep's row is skipped"
    n = 40 if quick else 297
    for style in ("digital", "fascia"):
        case = make_femur_case(seed=seed, size="paper", n_slices=n, style=style)
        rows.append(_checked(f"femur phantom, {style} ({n} slices)", case.sequence,
                             case.probe_from_image, "Tracker", case.sequence.frames,
                             case.surface_mesh(), case.visible_surface_points()))
    cols = ["sweep", "segmentation", "frames", "frames_found", "ridge_median_mm",
            "ridge_p95_mm", "split_median_mm", "split_p95_mm", "truth_mean_mm", "truth_p95_mm",
            "coverage_1mm", "job_s", "command_s"]
    report("femur-real", rows, None, settings, cols)
    if target is not None:
        write_benchmark_json(target, "femur-real", rows, settings)
        print(f"\nwrote {target}")
    return rows
