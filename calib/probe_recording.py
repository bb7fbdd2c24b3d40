"""Probe calibration from tracked recordings of a wire phantom, as PLUS's fCal runs it.

From PLUS sequence files and a phantom definition (PLUS XML, our JSON/YAML,
or a built-in such as ``fcal-1.2``): segment the wire points in every frame
(:mod:`calib.wire_segmentation`), label them with whichever of the four
orientation conventions calibrates consistently, compute the middle-wire
points by similar triangles (:mod:`calib.nwire`), calibrate with the chosen
solver (:mod:`calib.probe_calibration`) and report PRE3D on the calibration
and validation frames, the 2D reprojection error per wire and seed 004's
e_d/e_θ, with a report picture.

Poses: ``probe_from_phantom = probe_from_tracker @ tracker_from_reference @
reference_from_phantom`` with ``ProbeToTracker`` and ``ReferenceToTracker``
from the sequence (or ``ProbeToReference`` alone) and Phantom→Reference from
the PLUS XML or ``--phantom-to-reference``. Frames whose transforms are not
OK, or where the pattern is not found, are skipped and counted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from calib.choices import LABELLINGS
from calib.io import FileFormatError
from calib.io.json_text import jsonable
from calib.io.phantom_files import load_phantom
from calib.io.transform_files import read_transform
from calib.phantom import PhantomDefinition
from calib.phantoms_builtin import BUILTIN_PHANTOMS, builtin_phantom
from calib.probe_calibration import (
    METHODS,
    MIN_FRAMES,
    ProbeCalibrationResult,
    calibrate_probe,
)
from calib.probe_errors import ipe_per_wire, pre3d, pre3d_errors, seed004_wire_errors
from calib.probe_observations import WireObservations
from calib.transforms import as_transform, check_rigid, invert
from calib.wire_detection import SegmentationSettings
from calib.wire_segmentation import (
    DEPTH_ORDERS,
    SegmentedFrames,
    WireSegmenter,
)

__all__ = [
    "LABELLINGS",
    "PhantomSetup",
    "ProbeCalibrationRun",
    "load_phantom_setup",
    "probe_poses",
    "choose_labelling",
    "run_probe_calibration",
    "draw_report",
]


# ---- inputs ---------------------------------------------------------------------------------


@dataclass(eq=False)
class PhantomSetup:
    """A phantom with what the command needs besides it."""

    phantom: PhantomDefinition
    reference_from_phantom: np.ndarray | None
    segmentation: dict = field(default_factory=dict)
    source: str = ""
    registration: dict = field(default_factory=dict)


def load_phantom_setup(spec: str, phantom_to_reference: str | None = None,
                       divots: str | None = None) -> PhantomSetup:
    """Phantom from a file (``.xml``: also its Phantom→Reference and segmentation) or a name.

    ``phantom_to_reference``: a transform file (``read_transform``) holding
    ``reference_from_phantom`` (PLUS's PhantomToReference); it overrides the
    XML's. ``divots``: a Slicer markups file of stylus-touched landmarks in the
    reference frame, labelled with the phantom's landmark names; the phantom
    is then registered to them (seed 003, Fig. 3c).
    """
    path = Path(spec)
    segmentation: dict = {}
    reference_from_phantom = None
    if not path.exists() and spec.lower() in BUILTIN_PHANTOMS:
        phantom = builtin_phantom(spec)
    elif path.suffix.lower() == ".xml":
        from calib.io import read_plus_config

        cfg = read_plus_config(path)
        if cfg.phantom is None:
            raise FileFormatError(path, "no <PhantomDefinition> in this PLUS configuration")
        phantom = cfg.phantom
        segmentation = cfg.segmentation
        if ("Phantom", "Reference") in cfg.transforms or ("Reference", "Phantom") in cfg.transforms:
            reference_from_phantom = cfg.get("Reference", "Phantom")
    elif path.exists() or path.suffix.lower() in (".json", ".yaml", ".yml"):
        phantom = load_phantom(path)
    else:
        raise ValueError(f"phantom {spec!r}: no such file and not a built-in phantom "
                         f"({', '.join(BUILTIN_PHANTOMS)})")
    registration = {"source": "PLUS XML"} if reference_from_phantom is not None else {}
    if phantom_to_reference is not None and divots is not None:
        raise ValueError("give either --phantom-to-reference or --divots, not both")
    if phantom_to_reference is not None:
        m = read_transform(phantom_to_reference)
        try:
            reference_from_phantom = check_rigid(m, f"{phantom_to_reference}")
        except ValueError as exc:
            raise FileFormatError(phantom_to_reference, str(exc).split(": ", 1)[-1]) from None
        registration = {"source": str(phantom_to_reference)}
    if divots is not None:
        from calib.io.markups import read_markups
        from calib.probe_calibration import register_phantom

        points, labels = read_markups(divots)
        try:
            reg = register_phantom(phantom, points, labels)
        except ValueError as exc:
            raise FileFormatError(divots, str(exc)) from None
        reference_from_phantom = reg.transform
        registration = {"source": str(divots), "divots": labels, "fre_mm": reg.fre,
                        "residuals_mm": reg.residuals.tolist()}
    return PhantomSetup(phantom, reference_from_phantom, segmentation, str(spec), registration)


def probe_poses(seq, reference_from_phantom, what: str = "sequence"
                ) -> tuple[np.ndarray, np.ndarray]:
    """``(probe_from_phantom (F, 4, 4), valid (F,))`` from a tracked sequence.

    Uses ``ProbeToReference`` if the sequence has it, else ``ProbeToTracker``
    and ``ReferenceToTracker``. Raises ``ValueError`` naming ``what`` when the
    probe transform is missing; invalid frames get the identity and
    ``valid=False``.
    """
    names = seq.transform_names
    ref_from_ph = as_transform(reference_from_phantom, "reference_from_phantom")
    n = len(seq)
    if "ProbeToReferenceTransform" in names:
        ref_from_probe = seq.transform("ProbeToReference")
        valid = seq.valid("ProbeToReference")
        chain = [(ref_from_probe, None)]
    elif "ProbeToTrackerTransform" in names:
        if "ReferenceToTrackerTransform" not in names:
            raise ValueError(f"{what}: has ProbeToTracker but no ReferenceToTracker transform "
                             f"(has: {', '.join(names)})")
        chain = [(seq.transform("ProbeToTracker"), seq.transform("ReferenceToTracker"))]
        valid = seq.valid("ProbeToTracker") & seq.valid("ReferenceToTracker")
    else:
        raise ValueError(f"{what}: no ProbeToTracker or ProbeToReference transform (has: "
                         f"{', '.join(names) or 'no transforms'})")
    out = np.repeat(np.eye(4)[None], n, axis=0)
    a, b = chain[0]
    for i in np.flatnonzero(valid):
        if b is None:
            out[i] = invert(a[i]) @ ref_from_ph
        else:
            out[i] = invert(a[i]) @ b[i] @ ref_from_ph
    return out, np.asarray(valid, dtype=bool)


def _observations(seg: SegmentedFrames, poses, valid, order, lateral) -> WireObservations:
    pts = seg.points(order, lateral)
    pts[~valid] = np.nan
    return WireObservations(seg.phantom, pts, poses)


def choose_labelling(seg: SegmentedFrames, poses, valid, conventions=None) -> tuple[tuple, dict]:
    """The (depth, lateral) labelling whose PLUS-style linear calibration fits best.

    A wrong labelling mirrors the phantom, so no single calibration fits all
    poses; returns the chosen pair and each tried pair's calibration PRE3D
    mean (mm; NaN where too few frames).
    """
    scores = {}
    for conv in conventions or seg.conventions():
        obs = _observations(seg, poses, valid, *conv)
        try:
            res = calibrate_probe(obs, "linear")
            scores[conv] = res.pre3d_mm["mean"]
        except ValueError:
            scores[conv] = float("nan")
    finite = {k: v for k, v in scores.items() if np.isfinite(v)}
    if not finite:
        raise ValueError("labelling: no convention has enough segmented frames")
    best = min(finite, key=finite.get)
    return best, {f"{k[0]}/{k[1]}": v for k, v in scores.items()}


@dataclass(eq=False)
class ProbeCalibrationRun:
    """Everything :func:`run_probe_calibration` computed (see ``to_json``)."""

    result: ProbeCalibrationResult
    labelling: tuple[str, str]
    labelling_scores: dict
    calibration: WireObservations
    validation: WireObservations | None
    frames_total: int
    frames_segmented: int
    frames_tracked: int
    validation_total: int = 0
    validation_segmented: int = 0
    validation_pre3d: dict | None = None
    ipe: dict = field(default_factory=dict)
    wire_errors: list = field(default_factory=list)
    segmentation_seconds: float = 0.0
    segmented_frames: int = 0
    detector: str = "morphology"
    example_frame: np.ndarray | None = None
    example_index: int = 0

    def to_json(self, inputs: dict | None = None) -> dict:
        """The result document written by ``usnav calibrate probe --out``."""
        r = self.result
        val = self.validation_pre3d
        doc = {
            "method": r.method,
            "image_to_probe": r.probe_from_image.tolist(),
            "pixel_spacing_mm": list(r.pixel_spacing),
            "pre3d_mm": {
                "calibration": {"mean": r.pre3d_mm["mean"], "std": r.pre3d_mm["std"],
                                "points": r.pre3d_mm.get("n", 0)},
                "validation": None if val is None else {"mean": val["mean"], "std": val["std"],
                                                        "points": val.get("n", 0)},
                "definition": "mean and population std of the best 95% of middle-wire "
                              "3D reprojection errors (PLUS)",
            },
            "frames_used": r.frames_used,
            "frames_total": self.frames_total,
            "frames_segmented": self.frames_segmented,
            "frames_tracked": self.frames_tracked,
            "validation_frames_used": self.validation_segmented,
            "validation_frames_total": self.validation_total,
            "points_used": r.points_used,
            "points_rejected": r.points_rejected,
            "labelling": {"depth": self.labelling[0], "lateral": self.labelling[1],
                          "calibration_pre3d_mean_by_labelling_mm": self.labelling_scores},
            "ipe_px": self.ipe,
            "wire_errors_seed004": self.wire_errors,
            "segmentation": {"detector": self.detector, "frames": self.segmented_frames,
                             "seconds": self.segmentation_seconds,
                             "frames_per_second": (self.segmented_frames
                                                   / self.segmentation_seconds
                                                   if self.segmentation_seconds > 0 else None)},
            "solver": r.info,
        }
        if inputs:
            doc["inputs"] = inputs
        return jsonable(doc)


def run_probe_calibration(setup: PhantomSetup, calibration, validation=None, *,
                          method: str = "linear", labelling: str = "auto",
                          settings: SegmentationSettings | None = None, pixel_spacing=None,
                          progress: bool = False, names=("calibration", "validation")
                          ) -> ProbeCalibrationRun:
    """Segment, label, calibrate and validate; ``calibration``/``validation`` are TrackedSequences.

    Raises ``ValueError`` naming the recording when the probe transform is
    missing or the pattern is found in too few frames.
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    if labelling not in LABELLINGS:
        raise ValueError(f"labelling: expected one of {', '.join(LABELLINGS)}, got {labelling!r}")
    if setup.reference_from_phantom is None:
        raise ValueError(f"phantom {setup.source!r}: no Phantom→Reference transform; give "
                         "--phantom-to-reference or --divots (or a PLUS XML that has one)")
    settings = settings or SegmentationSettings.from_plus(setup.segmentation)
    if labelling == "auto":
        orders = DEPTH_ORDERS
    else:
        orders = (labelling.split("/")[0],)
    segmenter = WireSegmenter(setup.phantom, settings, orders)
    poses, valid = probe_poses(calibration, setup.reference_from_phantom, names[0])
    if len(calibration.frames) == 0:
        raise ValueError(f"{names[0]}: has no frames")
    t0 = time.perf_counter()
    seg = segmenter.segment_frames(calibration.frames, progress=progress,
                                   desc=f"segmenting {Path(names[0]).name}")
    seconds = time.perf_counter() - t0
    found = seg.found_any()
    n_seg = int(found.sum())
    usable = int((found & valid).sum())
    if usable < MIN_FRAMES:
        raise ValueError(
            f"{names[0]}: the phantom's wire pattern was found in {n_seg} of {len(seg)} frames "
            f"({usable} with valid tracking), need at least {MIN_FRAMES}; is the phantom in view "
            "and is the phantom definition the right one?")
    if labelling == "auto":
        conv, scores = choose_labelling(seg, poses, valid)
    else:
        conv = tuple(labelling.split("/"))
        scores = {}
    cal_obs = _observations(seg, poses, valid, *conv)
    n_found_conv = int(seg.found(conv[0]).sum())
    result = calibrate_probe(cal_obs, method, pixel_spacing=pixel_spacing)
    run = ProbeCalibrationRun(result, conv, scores, cal_obs, None, len(seg), n_found_conv,
                              int(valid.sum()), segmentation_seconds=seconds,
                              segmented_frames=len(seg), detector=settings.detector)
    # a frame for the report: the segmented frame with the most central middle point
    ok = np.flatnonzero(np.all(np.isfinite(cal_obs.points_px), axis=(1, 2)))
    if len(ok):
        run.example_index = int(ok[len(ok) // 2])
        run.example_frame = np.asarray(calibration.frames[run.example_index])
    target = cal_obs
    if validation is not None:
        vposes, vvalid = probe_poses(validation, setup.reference_from_phantom, names[1])
        t0 = time.perf_counter()
        vseg = WireSegmenter(setup.phantom, settings, (conv[0],)).segment_frames(
            validation.frames, progress=progress, desc=f"segmenting {Path(names[1]).name}")
        run.segmentation_seconds += time.perf_counter() - t0
        run.segmented_frames += len(vseg)
        val_obs = _observations(vseg, vposes, vvalid, *conv)
        run.validation = val_obs
        run.validation_total = len(vseg)
        run.validation_segmented = int((vseg.found(conv[0]) & vvalid).sum())
        if run.validation_segmented == 0:
            raise ValueError(f"{names[1]}: the phantom's wire pattern was found in none of its "
                             f"{len(vseg)} frames with valid tracking")
        run.validation_pre3d = pre3d(result.probe_from_image, val_obs)
        target = val_obs
    run.ipe = ipe_per_wire(result.probe_from_image, target)
    run.wire_errors = seed004_wire_errors(result.probe_from_image, target)
    return run


# ---- report figure (OpenCV: the calib layer does not depend on matplotlib) -----------------


def _put(img, text, org, scale=0.5, color=(230, 230, 230), thickness=1):
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, thickness, cv2.LINE_AA)


def draw_report(run: ProbeCalibrationRun) -> np.ndarray:
    """A BGR figure: a frame with segmented and predicted wire points, and the PRE3D histogram."""
    from calib.probe_errors import reprojection_errors_2d

    panel_h = 616
    if run.example_frame is not None:
        frame = np.asarray(run.example_frame)
        if frame.dtype != np.uint8:
            frame = cv2.normalize(frame, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        left = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR) if frame.ndim == 2 else frame.copy()
        scale = panel_h / left.shape[0]
        left = cv2.resize(left, (int(round(left.shape[1] * scale)), panel_h),
                          interpolation=cv2.INTER_AREA)
        f = run.example_index
        obs = run.calibration.subset(slice(f, f + 1))
        seg_pts = obs.points_px[0]
        pred = seg_pts - reprojection_errors_2d(run.result.probe_from_image, obs)[0]
        colours = [(80, 200, 255), (120, 255, 120), (255, 160, 80), (220, 120, 255)]
        index = {w.name: i for i, w in enumerate(run.calibration.phantom.wires)}
        for p, pattern in enumerate(run.calibration.phantom.patterns):
            col = colours[p % len(colours)]
            for w in pattern.wires:
                i = index[w.name]
                if np.all(np.isfinite(seg_pts[i])):
                    c = tuple(int(round(x * scale)) for x in seg_pts[i])
                    cv2.circle(left, c, 7, col, 1, cv2.LINE_AA)
                    _put(left, w.name.split(":")[0], (c[0] + 8, c[1] - 8), 0.4, col)
                if np.all(np.isfinite(pred[i])):
                    c = tuple(int(round(x * scale)) for x in pred[i])
                    cv2.drawMarker(left, c, (0, 0, 255), cv2.MARKER_CROSS, 9, 1)
        _put(left, f"calibration frame {f}: circles segmented, red crosses predicted",
             (10, 20), 0.5)
    else:
        left = np.zeros((panel_h, 820, 3), np.uint8)
        _put(left, "no fully segmented frame", (10, 30))
    right = np.full((panel_h, 560, 3), 24, np.uint8)
    obs = run.validation if run.validation is not None else run.calibration
    label = "validation" if run.validation is not None else "calibration"
    uv, probe, _, _ = obs.middle_points()
    errors = pre3d_errors(run.result.probe_from_image, uv, probe)
    x0, y0, w, h = 60, 80, 470, 420
    cv2.rectangle(right, (x0, y0), (x0 + w, y0 + h), (90, 90, 90), 1)
    if len(errors):
        top = max(1e-6, float(np.percentile(errors, 99)) * 1.1)
        bins = np.linspace(0, top, 26)
        counts, _ = np.histogram(np.clip(errors, 0, top), bins)
        cmax = max(1, counts.max())
        bw = w / (len(bins) - 1)
        for k, c in enumerate(counts):
            bh = int(round(h * c / cmax))
            cv2.rectangle(right, (int(x0 + k * bw) + 1, y0 + h - bh),
                          (int(x0 + (k + 1) * bw) - 1, y0 + h), (200, 170, 90), -1)
        stats = run.validation_pre3d if run.validation is not None else run.result.pre3d_mm
        xm = int(x0 + w * stats["mean"] / top)
        cv2.line(right, (xm, y0), (xm, y0 + h), (0, 0, 255), 1)
        for k in range(6):
            val = top * k / 5
            xt = int(x0 + w * k / 5)
            cv2.line(right, (xt, y0 + h), (xt, y0 + h + 5), (200, 200, 200), 1)
            _put(right, f"{val:.1f}", (xt - 12, y0 + h + 20), 0.4)
        _put(right, str(cmax), (x0 - 40, y0 + 10), 0.4)
        _put(right, "0", (x0 - 20, y0 + h), 0.4)
        _put(right, "PRE3D (mm), middle-wire points", (x0 + 110, y0 + h + 45), 0.5)
        _put(right, f"{label}: {stats['mean']:.3f} +/- {stats['std']:.3f} mm (best 95%)",
             (x0, y0 - 40), 0.55)
        _put(right, f"method {run.result.method}, {len(errors)} points, red line = mean",
             (x0, y0 - 15), 0.45)
    sx, sy = run.result.pixel_spacing
    _put(right, f"pixel spacing {sx:.4f} x {sy:.4f} mm;  frames {run.result.frames_used}/"
         f"{run.frames_total}", (x0, y0 + h + 75), 0.45)
    return np.hstack([left, right])
