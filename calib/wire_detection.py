"""Wire dots in B-mode frames: candidate spots ``(u, v, intensity)`` and the settings.

Two spot detectors give candidate dots ``(u, v, intensity)``:

- ``"morphology"`` — the robust pipeline of PLUS's fCal segmentation
  (PlusFidSegmentation, Lasso et al. 2014, doi:10.1109/TBME.2014.2322864):
  white top-hats with bars of ``2·bar + 1`` pixels at 0°, 45°, 90° and 135°
  remove echoes longer than the bar (walls, reverberation lines), an opening
  with a disk removes speckle smaller than a wire, a threshold at
  ``threshold_percent`` of the range keeps the spots; each 8-connected spot
  gives its intensity-weighted centroid and its summed intensity.
- ``"seed003"`` — seed 003 (Section III-B, Fig. 4b–d): a threshold per image
  (Otsu) finds the bright spots, a threshold per spot at ``core_fraction`` of
  its own peak keeps its bright core (the elongated artefact tail is dimmer),
  and the centre of the minimum enclosing circle of the core's contour is the
  wire point.

:class:`SegmentationSettings` holds the parameters of both the detection and
the line labelling that follows (:mod:`calib.wire_segmentation`), with PLUS's
names and defaults.

Written here rather than taken from a library: OpenCV provides the
morphology, components and contours (all the per-pixel work).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "SegmentationSettings",
    "detect_dots_morphology",
    "detect_dots_seed003",
]

_MIN_WINDOW_DIST = 8  # PLUS: dots this close (px) to the ROI border are dropped


@dataclass(frozen=True)
class SegmentationSettings:
    """Parameters of the dot detection and line labelling (PLUS's names and defaults).

    ``spacing_mm`` is the approximate pixel size used to turn the mm
    tolerances into pixels; ``clip_origin``/``clip_size`` the search rectangle
    ``(u, v)`` (default: the whole frame less the bar size).
    """

    spacing_mm: float = 0.078
    opening_circle_radius_mm: float = 0.27
    opening_bar_size_mm: float = 2.0
    clip_origin: tuple[int, int] | None = None
    clip_size: tuple[int, int] | None = None
    threshold_percent: float = 10.0
    collinear_max_distance_mm: float = 0.6
    max_line_pair_distance_error_percent: float = 10.0
    max_angle_difference_deg: float = 10.0
    min_theta_deg: float = -70.0
    max_theta_deg: float = 70.0
    max_line_shift_mm: float = 10.0
    max_candidates: int = 20
    max_tilt_deg: float = 35.0
    detector: str = "morphology"
    core_fraction: float = 0.5

    def __post_init__(self):
        for name in ("spacing_mm", "opening_bar_size_mm", "collinear_max_distance_mm"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"segmentation {name}: must be a positive number, got {v!r}")
        if self.detector not in ("morphology", "seed003"):
            raise ValueError(f"segmentation detector: expected 'morphology' or 'seed003', "
                             f"got {self.detector!r}")
        if not 0 < self.core_fraction < 1:
            raise ValueError(f"segmentation core_fraction: must be in (0, 1), got "
                             f"{self.core_fraction}")
        if int(self.max_candidates) < 3:
            raise ValueError("segmentation max_candidates: need at least 3")

    @classmethod
    def from_plus(cls, segmentation: dict, **overrides) -> SegmentationSettings:
        """Settings from a PLUS ``<Segmentation>`` element (as parsed by read_plus_config)."""
        keys = {
            "ApproximateSpacingMmPerPixel": "spacing_mm",
            "MorphologicalOpeningCircleRadiusMm": "opening_circle_radius_mm",
            "MorphologicalOpeningBarSizeMm": "opening_bar_size_mm",
            "ThresholdImagePercent": "threshold_percent",
            "CollinearPointsMaxDistanceFromLineMm": "collinear_max_distance_mm",
            "MaxLinePairDistanceErrorPercent": "max_line_pair_distance_error_percent",
            "MaxAngleDifferenceDegrees": "max_angle_difference_deg",
            "MinThetaDegrees": "min_theta_deg",
            "MaxThetaDegrees": "max_theta_deg",
            "MaxLineShiftMm": "max_line_shift_mm",
            "NumberOfMaximumFiducialPointCandidates": "max_candidates",
        }
        kwargs = {}
        for plus_name, name in keys.items():
            if plus_name in segmentation:
                value = segmentation[plus_name]
                if not isinstance(value, int | float):
                    raise ValueError(f"Segmentation {plus_name}: expected a number, got "
                                     f"{value!r}")
                kwargs[name] = int(value) if name == "max_candidates" else float(value)
        for plus_name, name in (("ClipRectangleOrigin", "clip_origin"),
                                ("ClipRectangleSize", "clip_size")):
            if plus_name in segmentation:
                value = segmentation[plus_name]
                if not (isinstance(value, tuple) and len(value) == 2):
                    raise ValueError(f"Segmentation {plus_name}: expected two numbers, got "
                                     f"{value!r}")
                kwargs[name] = (int(value[0]), int(value[1]))
        kwargs.update(overrides)
        return cls(**kwargs)

    def px(self, mm: float) -> float:
        """``mm`` in (approximate) pixels."""
        return mm / self.spacing_mm

    @property
    def bar_px(self) -> int:
        """Half length of the bar structuring element (PLUS's rounding)."""
        return int(math.floor(self.opening_bar_size_mm / self.spacing_mm + 0.5))

    @property
    def circle_px(self) -> int:
        """Radius of the opening disk (PLUS's rounding)."""
        return int(math.floor(self.opening_circle_radius_mm / self.spacing_mm + 0.5))

    def roi(self, cols: int, rows: int) -> tuple[int, int, int, int]:
        """``(u0, v0, u1, v1)`` search rectangle, kept a bar's length inside the frame."""
        bar = self.bar_px
        if self.clip_origin is None or self.clip_size is None:
            u0, v0, u1, v1 = bar + 1, bar + 1, cols - bar - 1, rows - bar - 1
        else:
            u0, v0 = self.clip_origin
            u1, v1 = u0 + self.clip_size[0], v0 + self.clip_size[1]
        u0, v0 = max(u0, bar + 1), max(v0, bar + 1)
        u1, v1 = min(u1, cols - bar - 1), min(v1, rows - bar - 1)
        if u1 - u0 < 2 * _MIN_WINDOW_DIST + 1 or v1 - v0 < 2 * _MIN_WINDOW_DIST + 1:
            raise ValueError(f"segmentation clip rectangle: leaves no search area in a "
                             f"{cols}x{rows} frame")
        return u0, v0, u1, v1


# ---- dot detection --------------------------------------------------------------------------


_KERNEL_CACHE: dict = {}


def _kernels(bar: int, radius: int):
    key = (bar, radius)
    if key not in _KERNEL_CACHE:
        n = 2 * bar + 1
        _KERNEL_CACHE[key] = (
            [np.ones((1, n), np.uint8), np.fliplr(np.eye(n, dtype=np.uint8)).copy(),
             np.ones((n, 1), np.uint8), np.eye(n, dtype=np.uint8)],
            cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1)),
        )
    return _KERNEL_CACHE[key]


def _as_frame(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(np.ascontiguousarray(img[..., :3]).astype(np.uint8),
                           cv2.COLOR_RGB2GRAY)
    if img.ndim != 2:
        raise ValueError(f"image: expected a 2D frame (rows, cols), got shape {img.shape}")
    if img.dtype != np.uint8:
        lo, hi = float(np.nanmin(img)), float(np.nanmax(img))
        scale = 255.0 / (hi - lo) if hi > lo else 0.0
        img = np.clip((np.nan_to_num(img, nan=lo) - lo) * scale, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


def _keep_inside(dots: np.ndarray, roi, settings: SegmentationSettings) -> np.ndarray:
    u0, v0, u1, v1 = roi
    m = _MIN_WINDOW_DIST
    ok = ((dots[:, 0] >= u0 + m) & (dots[:, 0] < u1 - m)
          & (dots[:, 1] >= v0 + m) & (dots[:, 1] < v1 - m))
    dots = dots[ok]
    order = np.argsort(-dots[:, 2], kind="stable")
    return dots[order][: int(settings.max_candidates)]


def detect_dots_morphology(image, settings: SegmentationSettings | None = None) -> np.ndarray:
    """Candidate wire dots ``(u, v, intensity)`` (K, 3), brightest first (PLUS's pipeline)."""
    s = settings or SegmentationSettings()
    img = _as_frame(image)
    rows, cols = img.shape
    u0, v0, u1, v1 = roi = s.roi(cols, rows)
    bar = s.bar_px
    bars, disk = _kernels(bar, s.circle_px)
    work = img[v0 - bar:v1 + bar, u0 - bar:u1 + bar]
    for k in bars:
        work = cv2.morphologyEx(work, cv2.MORPH_TOPHAT, k)
    work = cv2.morphologyEx(work, cv2.MORPH_OPEN, disk)[bar:-bar, bar:-bar]
    lo, hi, _, _ = cv2.minMaxLoc(work)
    if hi <= lo:
        return np.zeros((0, 3))
    thresh = lo + math.floor((hi - lo) * s.threshold_percent / 100.0 + 0.5)
    _, mask = cv2.threshold(work, thresh - 1, 255, cv2.THRESH_BINARY)
    n, labels = cv2.connectedComponents(mask, connectivity=8, ltype=cv2.CV_32S)
    if n <= 1:
        return np.zeros((0, 3))
    nz = cv2.findNonZero(mask).reshape(-1, 2)   # much faster than np.nonzero on sparse masks
    xs, ys = nz[:, 0], nz[:, 1]
    lab = labels[ys, xs]
    w = work[ys, xs].astype(np.float64)
    total = np.bincount(lab, w, n)[1:]
    cu = np.bincount(lab, w * xs, n)[1:] / total + u0
    cv = np.bincount(lab, w * ys, n)[1:] / total + v0
    return _keep_inside(np.column_stack([cu, cv, total / 255.0]), roi, s)


def detect_dots_seed003(image, settings: SegmentationSettings | None = None) -> np.ndarray:
    """Seed 003's spot centres ``(u, v, intensity)`` (K, 3), brightest first.

    Otsu threshold of the search area, then per spot its bright core (pixels
    at least ``core_fraction`` of the spot's peak), the core's outer contour
    and the centre of its minimum enclosing circle (cv2.minEnclosingCircle).
    """
    s = settings or SegmentationSettings()
    img = _as_frame(image)
    rows, cols = img.shape
    u0, v0, u1, v1 = roi = s.roi(cols, rows)
    work = img[v0:v1, u0:u1]
    if int(work.max()) == int(work.min()):
        return np.zeros((0, 3))
    _, mask = cv2.threshold(work, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    min_area = max(2, int(math.pi * s.circle_px**2 / 4))
    out = []
    for k in np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] >= min_area) + 1:
        x, y, w, h = stats[k, :4]
        spot = np.where(labels[y:y + h, x:x + w] == k, work[y:y + h, x:x + w], 0)
        peak = int(spot.max())
        core = (spot >= max(1, int(math.ceil(s.core_fraction * peak)))).astype(np.uint8)
        contours, _ = cv2.findContours(core, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            continue
        c = max(contours, key=cv2.contourArea)
        (cx, cy), _ = cv2.minEnclosingCircle(c)
        out.append((cx + x + u0, cy + y + v0, float(spot.sum()) / 255.0))
    if not out:
        return np.zeros((0, 3))
    return _keep_inside(np.array(out, dtype=np.float64), roi, s)
