"""``usnav bench probe-calibration``: every probe-calibration solver on real and simulated data.

Puts every solver on PLUS's fCal 1.2 recordings beside PLUS's own result,
measures the segmentation rate, checks each solver against simulated ground
truth, and runs seed 003's Tables I–II protocol (10 data sets of 10 images)
beside the paper's values (:func:`run_probe_benchmark`).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from calib.choices import PROBE_METHODS as METHODS

SEED003_TABLE1 = {"(128, 96)": 0.78, "(0, 0)": 2.52, "(256, 0)": 2.16, "(0, 192)": 2.79,
                  "(256, 192)": 2.36, "mean": 2.12}
SEED003_TABLE2 = [1.21, 1.61, 1.53, 1.11, 1.02, 1.42, 1.05, 1.55, 1.17, 1.09]
PLUS_VALIDATION = (1.247, 0.494)
COLUMNS = ["section", "method", "measure", "ours", "reference", "note"]


def _default_data() -> Path:
    return Path(__file__).resolve().parents[3] / "shared" / "data"


def _fmt_pm(stats) -> str:
    return f"{stats['mean']:.3f} ± {stats['std']:.3f}"


def _real_rows(data: Path, quick: bool) -> list[dict]:
    import cv2
    import numpy as np

    from calib.io import read_plus_calibration_result, read_sequence
    from calib.probe_calibration import calibrate_probe
    from calib.probe_errors import compare_probe_calibrations, pre3d
    from calib.probe_recording import load_phantom_setup, run_probe_calibration
    from calib.wire_detection import SegmentationSettings
    from calib.wire_segmentation import WireSegmenter

    folder = data / "plus-fcal-1.2"
    xml = folder / "PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml"
    cal_path = folder / "fCal_Test_Calibration_3NWires.igs.mha"
    val_path = folder / "fCal_Test_Validation_3NWires.igs.mha"
    plus = read_plus_calibration_result(folder / "FreehandCalibration3NWires.results.xml")
    setup = load_phantom_setup(str(xml))
    cal, val = read_sequence(cal_path), read_sequence(val_path)
    rows = []
    # segmentation speed, single frames as the command does them
    settings = SegmentationSettings.from_plus(setup.segmentation)
    seg = WireSegmenter(setup.phantom, settings, ("as-listed",))
    frames = cal.frames[: 60 if quick else len(cal)]
    seg.segment_frames(frames[:5])  # warm up
    t0 = time.perf_counter()
    out = seg.segment_frames(frames)
    rate = len(frames) / (time.perf_counter() - t0)
    rows.append({"section": "segmentation", "method": "morphology + line labelling",
                 "measure": f"frames/s, {cal.frames.shape[2]}x{cal.frames.shape[1]}",
                 "ours": rate, "reference": "≥ 50 (issue 3)",
                 "note": f"{int(out.found('as-listed').sum())}/{len(frames)} frames found, "
                         f"OpenCV threads {cv2.getNumThreads()}"})
    detectors = ("morphology",) if quick else ("morphology", "seed003")
    for detector in detectors:
        st = SegmentationSettings.from_plus(setup.segmentation, detector=detector)
        base = None
        for method in METHODS:
            run = run_probe_calibration(setup, cal, val, method=method, settings=st)
            if base is None:
                base = run
                # PLUS's own matrix on our points: same PRE3D definition, same frames
                p_stats = pre3d(plus.probe_from_image, run.validation)
                rows.append({"section": f"fCal 1.2 ({detector})", "method": "PLUS's matrix",
                             "measure": "validation PRE3D (mm)", "ours": _fmt_pm(p_stats),
                             "reference": "PLUS 1.247 ± 0.494",
                             "note": "PLUS's Image→Probe on our segmented points"})
            cmp = compare_probe_calibrations(run.result.probe_from_image, plus.probe_from_image,
                                             (cal.frames.shape[2], cal.frames.shape[1]))
            rows.append({
                "section": f"fCal 1.2 ({detector})", "method": method,
                "measure": "validation PRE3D (mm)", "ours": _fmt_pm(run.validation_pre3d),
                "reference": f"PLUS {PLUS_VALIDATION[0]} ± {PLUS_VALIDATION[1]}",
                "note": (f"cal {_fmt_pm(run.result.pre3d_mm)}; vs PLUS matrix "
                         f"{cmp['rotation_deg']:.2f}°, {cmp['translation_mm']:.2f} mm; frames "
                         f"{run.frames_segmented}/{run.frames_total} + "
                         f"{run.validation_segmented}/{run.validation_total}"),
                "validation_pre3d_mean": run.validation_pre3d["mean"],
                "rotation_vs_plus_deg": cmp["rotation_deg"],
                "translation_vs_plus_mm": cmp["translation_mm"]})
    # how well this recording pins the transform: spread over disjoint thirds
    if not quick:
        st = SegmentationSettings.from_plus(setup.segmentation)
        full = run_probe_calibration(setup, cal, None, method="linear", settings=st)
        thirds = np.array_split(np.arange(len(full.calibration)), 3)
        from calib.probe_errors import calibration_reproducibility

        corners = np.array([[409.5, 307.5], [0, 0], [819, 0], [0, 615], [819, 615]])
        for method in METHODS:
            ms = [calibrate_probe(full.calibration.subset(t), method).probe_from_image
                  for t in thirds]
            cr = calibration_reproducibility(ms, corners)
            rows.append({"section": "fCal 1.2 reproducibility", "method": method,
                         "measure": "CR over 3 disjoint thirds (mm), centre / corners",
                         "ours": f"{cr[0]:.2f} / {cr[1:].mean():.2f}",
                         "reference": "seed 003 CR 0.78 / 2.46 (10 images each)",
                         "note": "spread of the transform this recording allows"})
    return rows


def _simulated_rows(quick: bool, seed: int) -> list[dict]:
    import numpy as np

    from calib.phantoms_builtin import fcal_1_2, seed004_five_wire
    from calib.probe_calibration import calibrate_probe
    from calib.probe_errors import compare_probe_calibrations
    from calib.probe_observations import WireObservations
    from calib.sim.ultrasound import GEOMETRIES, TrackingNoise, simulate_recording

    rows = []
    levels = {"noise-free": (0.0, TrackingNoise()),
              "typical": (0.5, TrackingNoise(0.1, 0.2))}
    n, trials = (40, 1) if quick else (100, 3)
    for level, (px_noise, tracking) in levels.items():
        for phantom, geo in ((fcal_1_2(), "fcal"), (seed004_five_wire(), "seed004")):
            g = GEOMETRIES[geo]
            methods = METHODS if phantom.n_patterns() else ("five-wire", "lm")
            errors = {m: [] for m in methods}
            rng = np.random.default_rng(seed)
            for _ in range(trials):
                rec = simulate_recording(phantom, n, geometry=g, tracking=tracking, render=False,
                                         seed=rng)
                pts = rec.points_px + rng.normal(0, px_noise, rec.points_px.shape)
                obs = WireObservations(phantom, pts, rec.probe_from_phantom())
                for method in methods:
                    res = calibrate_probe(obs, method, pixel_spacing=g.spacing)
                    c = compare_probe_calibrations(res.probe_from_image, rec.probe_from_image,
                                                   (g.cols, g.rows))
                    errors[method].append((c["max_point_mm"], c["rotation_deg"]))
            for method, e in errors.items():
                e = np.mean(e, axis=0)
                rows.append({"section": f"simulated {phantom.name} ({level})", "method": method,
                             "measure": "error vs truth: max over image (mm) / rotation (°)",
                             "ours": f"{e[0]:.4f} / {e[1]:.4f}",
                             "reference": "< 0.01 mm noise-free" if level == "noise-free"
                             else f"points σ {px_noise} px, tracking 0.1°/0.2 mm",
                             "note": f"{n} frames, mean of {trials} trial(s), points only",
                             "max_point_error_mm": float(e[0])})
    return rows


TABLE_LEVELS = {
    # per-pose robot noise (σ of the rotation angle, per-axis shift) and divot noise
    "low noise": (0.02, 0.1, 0.2),
    "hardware-like": (0.1, 0.3, 0.5),
}


def _tables_protocol(quick: bool, seed: int) -> tuple[list[dict], dict]:
    """Seed 003's Tables I–II: 10 data sets × 10 images, SVD calibration, CR and PRA."""
    import numpy as np

    from calib.phantoms_builtin import seed003_multilayer
    from calib.probe_calibration import calibrate_probe, register_phantom
    from calib.probe_errors import (
        calibration_reproducibility,
        compare_probe_calibrations,
        point_reconstruction_accuracy,
    )
    from calib.probe_observations import WireObservations
    from calib.sim.ultrasound import GEOMETRIES, TrackingNoise, simulate_recording
    from calib.wire_detection import SegmentationSettings
    from calib.wire_segmentation import WireSegmenter

    phantom = seed003_multilayer()
    geo = GEOMETRIES["seed003"]
    n_sets, n_images = (4, 10) if quick else (10, 10)
    levels = dict(list(TABLE_LEVELS.items())[:1]) if quick else TABLE_LEVELS
    settings = SegmentationSettings(spacing_mm=geo.spacing[0], detector="seed003",
                                    collinear_max_distance_mm=1.0)
    segmenter = WireSegmenter(phantom, settings, ("as-listed",))
    corners_mm = [(128, 96), (0, 0), (256, 0), (0, 192), (256, 192)]
    px = np.minimum(np.array(corners_mm, dtype=float) / np.array(geo.spacing),
                    [geo.cols - 1, geo.rows - 1])
    rows, doc = [], {"n_sets": n_sets, "n_images": n_images, "detector": "seed003",
                     "geometry": {"cols": geo.cols, "rows": geo.rows,
                                  "spacing": list(geo.spacing)}, "levels": {}}
    for level, (rot_deg, shift_mm, divot_mm) in levels.items():
        rng = np.random.default_rng(seed)
        tracking = TrackingNoise(rotation_deg=rot_deg, translation_mm=shift_mm)
        recs = [simulate_recording(phantom, n_images, geometry=geo, tracking=tracking, seed=rng,
                                   slide_fraction=0.5, min_separation_mm=4.0)
                for _ in range(n_sets)]
        # one stylus registration of the phantom from its divots (Fig. 3c)
        ref_from_ph = recs[0].reference_from_phantom
        divots = phantom.landmark_positions()
        measured = (divots @ ref_from_ph[:3, :3].T + ref_from_ph[:3, 3]
                    + rng.normal(0, divot_mm, divots.shape))
        reg = register_phantom(phantom, measured)
        calibs, datasets, found = [], [], 0
        for rec in recs:
            seg = segmenter.segment_frames(rec.frames)
            found += int(seg.found("as-listed").sum())
            obs = WireObservations(phantom, seg.points("as-listed", "right-to-left"),
                                   rec.probe_from_phantom(reg.transform))
            datasets.append(obs)
            calibs.append(calibrate_probe(obs, "svd", pixel_spacing=geo.spacing,
                                          min_frames=5).probe_from_image)
        cr = calibration_reproducibility(np.array(calibs), px)
        pra = [point_reconstruction_accuracy(calibs[k], datasets[(k + 1) % n_sets])
               for k in range(n_sets)]
        err = [compare_probe_calibrations(m, recs[0].probe_from_image,
                                          (geo.cols, geo.rows))["max_point_mm"] for m in calibs]
        section = f"seed 003 Table I, simulated ({level})"
        for (label, ref), value in zip(list(SEED003_TABLE1.items())[:5], cr, strict=True):
            rows.append({"section": section, "method": "svd", "measure": f"CR at {label} mm",
                         "ours": float(value), "reference": ref,
                         "note": f"{n_sets} calibrations of {n_images} images"})
        rows.append({"section": section, "method": "svd", "measure": "CR mean (mm)",
                     "ours": float(cr.mean()), "reference": SEED003_TABLE1["mean"],
                     "note": f"robot {rot_deg}°/{shift_mm} mm per pose, divots {divot_mm} mm"})
        section = f"seed 003 Table II, simulated ({level})"
        for k, value in enumerate(pra):
            ref = SEED003_TABLE2[k] if k < len(SEED003_TABLE2) else float("nan")
            rows.append({"section": section, "method": "svd",
                         "measure": f"PRA experiment {k + 1} (mm)", "ours": float(value),
                         "reference": ref, "note": "calibration k tested on data set k+1"})
        rows.append({"section": section, "method": "svd", "measure": "PRA mean (mm)",
                     "ours": float(np.mean(pra)), "reference": 1.28,
                     "note": f"{found}/{n_sets * n_images} images segmented; error vs truth "
                             f"max {max(err):.2f} mm over the image"})
        doc["levels"][level] = {"robot_rotation_deg": rot_deg, "robot_shift_mm": shift_mm,
                                "divot_noise_mm": divot_mm, "registration_fre_mm": reg.fre,
                                "images_segmented": found}
    return rows, doc


def run_probe_benchmark(quick: bool = False, seed: int = 0, data: Path | None = None
                        ) -> tuple[list[dict], dict]:
    """All rows of ``usnav bench probe-calibration`` and the settings used."""
    data = _default_data() if data is None else Path(data)
    rows: list[dict] = []
    settings: dict = {"quick": quick, "seed": seed, "data": str(data)}
    if (data / "plus-fcal-1.2").is_dir():
        rows += _real_rows(data, quick)
    else:
        settings["real_data"] = f"absent ({data / 'plus-fcal-1.2'}); real-data rows skipped"
    rows += _simulated_rows(quick, seed)
    table_rows, table_settings = _tables_protocol(quick, seed)
    rows += table_rows
    settings["seed003_protocol"] = table_settings
    return rows, settings


def _bench(args: argparse.Namespace) -> int:
    from calib.bench.report import report

    t0 = time.perf_counter()
    rows, settings = run_probe_benchmark(args.quick, args.seed, args.data)
    report("probe-calibration", rows, args.out, settings, COLUMNS)
    print(f"\ntotal {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


def add_benchmarks(bench: argparse._SubParsersAction) -> None:
    """Register ``usnav bench probe-calibration``."""
    p = bench.add_parser(
        "probe-calibration",
        help="probe calibration solvers on PLUS's fCal 1.2 data, simulated truth, seed 003 "
             "Tables I-II",
        description="Every probe-calibration solver on PLUS's fCal 1.2 recordings beside PLUS's "
        "own PRE3D, the segmentation rate, each solver against simulated ground truth, and seed "
        "003's Tables I-II protocol (10 data sets of 10 images) beside the paper's values.")
    p.add_argument("--quick", action="store_true",
                   help="fewer frames, one detector, 4 data sets in the Tables protocol")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", type=Path, default=None,
                   help="folder holding plus-fcal-1.2/ (default ../shared/data)")
    p.add_argument("--out", metavar="DIR", help="folder (or .json file) for the JSON report")
    p.set_defaults(func=_bench)
