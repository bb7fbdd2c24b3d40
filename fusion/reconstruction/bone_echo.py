"""Bone echo on real B-mode without an initial region: field, shadow score, dynamic programming.

Seed 002's contour starts from a region around the bone, found on its
images as the bright echo over a shadow that is dark to the bottom of the
frame. Real B-mode is harder: the frame holds a black margin beside the
linear field, the skin and the fascia between muscles are echoes as bright
as the bone, and the shadow under the bone carries reverberation and is not
black. This module finds the bone surface on such frames:

1. *field*: the columns and rows where any frame of the sweep has signal
   (:func:`imaging_field`); everything else is the scanner's black margin;
2. *score* per pixel (:func:`echo_score`), after a small Gaussian blur ``S``:
   ``e · (1 − max_below / S) · (1 − mean_below / S)`` with ``e`` the
   brightness against the sweep's brightest echoes, ``max_below`` the
   brightest pixel further down the beam and ``mean_below`` the mean down to
   the bottom of the field, times ``(1 − w) + w · dark`` where ``dark`` is
   how much darker the beam is below than the sweep's tissue at the same
   depths (a high percentile over the columns). Bone is the *last* bright
   structure along a beam
   with only a dim shadow below it; a fascia line has the bone (or more
   fascia) below it and bright tissue under it, so both factors reject it
   (the bone-shadow features of B. Foroughi et al., "Ultrasound bone
   segmentation using dynamic programming", IEEE Ultrasonics Symp. 2007, and
   A. Karamalis et al.'s confidence along the beam, Med. Image Anal. 2012);
   the first ``skin_mm`` below the top of the field are left out (skin), and
   so are the last ``min_shadow_mm`` (no room to see a shadow). Only an
   intensity maximum along the beam (within ``ridge_mm``) scores: the lower
   flank of the bright band under the skin also has "nothing brighter below"
   and, in frames that do not reach the bone, it was taken for bone. And
   "nothing as bright below" tells bone from fascia only when the beam is
   seen well past the next muscle layer: ``min_shadow_mm`` is 10 mm, so in
   the L14 frames cut at 20 mm (muscle and fascia only) the deepest fascia
   no longer passes for bone with the image's end as its "shadow", and a
   frame cut through the bone or less than 10 mm below it is refused, not
   guessed (that recording's shadow is barely darker than the tissue beside
   it, so no darkness test alone separates the two);
3. *path* per frame: the row in each column maximising the summed score
   less a threshold, with a cost per row the path jumps between neighbouring
   columns and a cost to start a run (dynamic programming over the columns,
   as Foroughi et al.); the best-scoring run is the bone;
4. *continuity across frames*: a second pass weights each frame's score by
   how close it lies to the median path of its neighbouring frames, so an
   echo that jumps away from the sweep's bone loses; a frame's *confidence*
   is the median score along its path, and a frame with a short path or a
   low confidence is reported as having no visible bone (skipped, never
   guessed), and so is a frame whose bone is not seen in at least
   ``min_run_frames`` consecutive frames; a sweep where bone shows in fewer
   than ``min_found_fraction`` of its frames has none (:func:`detect_bone`
   raises);
5. *surface row*: in each column the sub-pixel intensity maximum of the
   blurred frame within a few pixels of the path (a parabola through the
   peak), the echo being centred on the interface.

Hand-written because no library segments bone in B-mode; the dynamic
programme is a few vectorised lines per column, and scikit-image's
``route_through_array`` finds minimal paths but has no "no bone here" state
or run cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

__all__ = ["EchoSettings", "EchoDetection", "imaging_field", "tissue_profile", "echo_score",
           "best_path", "detect_bone", "surface_rows"]


@dataclass(frozen=True)
class EchoSettings:
    """Parameters of the detection, in mm where they are lengths (see the module docstring)."""

    smooth_mm: float = 0.25         # Gaussian blur before scoring
    gap_mm: float = 1.0             # echo tail skipped before the shadow starts
    skin_mm: float = 5.0            # no bone this close to the top of the field (skin, fat)
    min_shadow_mm: float = 10.0     # nor this close to its bottom: a shadow must show below,
    #                                 deeper than the next muscle layer (fascia 5-15 mm apart)
    bright_percentile: float = 99.5  # the sweep's brightest echoes: e = 1
    threshold: float = 0.08         # score a path pixel must beat to count for the path
    slope: float = 2.5              # largest row change per column (the steepest surface seen)
    jump_cost: float = 0.01         # per row the path moves between neighbouring columns
    run_cost: float = 0.5           # to start a run of bone columns
    weak_mm: float = 0.75           # a run is cut where it is this long below the threshold
    band_mm: float = 1.5            # continuity: width of the weight around the neighbours' path
    neighbours: int = 3             # frames on either side whose paths make that median
    min_columns_mm: float = 10.0    # a frame's path must span this much to count as bone
    #                                 (L14: bone 19-25 mm; fascia, band under the skin < 8)
    min_confidence: float = 0.12    # median score along the path (L14 bone: 0.15-0.18)
    min_run_frames: int = 3         # bone must show in this many consecutive frames
    min_found_fraction: float = 0.1  # ... and in this share of the sweep's frames
    refine_px: int = 2              # surface row: peak searched this far around the path
    shadow_weight: float = 0.5      # weight of "darker below than the tissue at that depth"
    ridge_mm: float = 0.5           # an echo is the brightest pixel this far up and down the beam

    def __post_init__(self):
        if min(self.smooth_mm, self.gap_mm, self.band_mm, self.slope) <= 0:
            raise ValueError("echo settings: smooth_mm, gap_mm, band_mm and slope must be > 0")
        if not 50 <= self.bright_percentile <= 100:
            raise ValueError(f"echo settings: bright_percentile in [50, 100], got "
                             f"{self.bright_percentile}")


@dataclass
class EchoDetection:
    """Per frame: surface row per column (NaN: no bone), path score, confidence, found or not."""

    rows: np.ndarray            # (N, cols) sub-pixel surface rows, NaN where no bone
    confidence: np.ndarray      # (N,) median score along the path (0 with no path)
    columns: np.ndarray         # (N,) columns on the path
    found: np.ndarray           # (N,) bool: bone visible (path long and confident enough)

    @property
    def skipped(self) -> list[int]:
        return [int(k) for k in np.flatnonzero(~self.found)]


def imaging_field(frames, level: float = 1.0, min_fraction: float = 0.02
                  ) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1), inclusive: the columns and rows where the sweep has signal.

    A column (row) belongs to the field when more than ``min_fraction`` of its
    pixels exceed ``level`` in the sweep's maximum image: the scanner's
    black margins beside a linear field (and below a short depth) are exactly
    zero. The whole frame when everything has signal.
    """
    f = np.asarray(frames)
    if f.ndim == 2:
        f = f[None]
    if f.ndim != 3 or f.shape[0] == 0:
        raise ValueError(f"frames: expected (N, rows, cols) with N ≥ 1, got {f.shape}")
    top = f.max(axis=0) > level
    cols = np.flatnonzero(top.mean(axis=0) > min_fraction)
    rows = np.flatnonzero(top.mean(axis=1) > min_fraction)
    if cols.size < 8 or rows.size < 8:
        raise ValueError(f"frames: no imaging field (only {cols.size} columns and {rows.size} "
                         f"rows hold signal); the sweep is blank")
    return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])


def _blur(image, sigma_px: float) -> np.ndarray:
    img = np.asarray(image, dtype=np.float32)
    return cv2.GaussianBlur(img, (0, 0), max(float(sigma_px), 0.3)) if sigma_px >= 0.3 else img


def tissue_profile(frames, pixel_mm: float, settings: EchoSettings | None = None,
                   percentile: float = 75.0) -> np.ndarray:
    """Tissue grey level at each depth (rows,): a high percentile over the sweep's columns."""
    st = settings or EchoSettings()
    f = np.asarray(frames, dtype=np.float32)
    s = np.stack([_blur(x, st.smooth_mm / pixel_mm) for x in f])
    return np.percentile(s, percentile, axis=(0, 2)).astype(np.float32)


def echo_score(image, pixel_mm: float, bright: float, settings: EchoSettings | None = None,
               tissue=None) -> np.ndarray:
    """Per-pixel bone score in [0, 1] of one frame (the field only), see the module docstring.

    ``bright``: the sweep's brightest echo level (``e = 1`` there); ``tissue``
    (rows,): the tissue level at each depth (:func:`tissue_profile`), which
    makes a shadow darker than the tissue beside it count (``shadow_weight``).
    """
    st = settings or EchoSettings()
    s = _blur(image, st.smooth_mm / pixel_mm)
    rows = s.shape[0]
    gap = max(1, int(round(st.gap_mm / pixel_mm)))
    if rows <= gap + 2:
        return np.zeros_like(s)
    e = np.clip(s / max(bright, 1e-6), 0.0, 1.0)
    # brightest and mean value further down each beam, starting ``gap`` below the pixel,
    # and the mean against the tissue's at the same depths (``tissue``)
    rev_max = np.flip(np.maximum.accumulate(np.flip(s, axis=0), axis=0), axis=0)
    rev_sum = np.flip(np.cumsum(np.flip(s, axis=0), axis=0), axis=0)
    count = (rows - np.arange(rows, dtype=np.float32))[:, None]
    max_below = np.zeros_like(s)
    mean_below = np.zeros_like(s)
    max_below[:-gap] = rev_max[gap:]
    mean_below[:-gap] = (rev_sum / count)[gap:]
    den = np.maximum(s, 1e-3)
    score = e * (1.0 - np.clip(max_below / den, 0.0, 1.0)) \
        * (1.0 - np.clip(mean_below / den, 0.0, 1.0))
    if tissue is not None:
        tis = np.asarray(tissue, dtype=np.float32).reshape(-1)
        if tis.size != rows:
            raise ValueError(f"tissue: expected {rows} depths, got {tis.size}")
        rev_tis = np.flip(np.cumsum(np.flip(tis)))[:, None]
        dark = np.zeros_like(s)
        dark[:-gap] = 1.0 - np.clip(rev_sum[gap:] / np.maximum(rev_tis[gap:], 1e-3), 0.0, 1.0)
        score *= (1.0 - st.shadow_weight) + st.shadow_weight * dark
    if st.ridge_mm > 0:
        # an echo is an intensity maximum along the beam: the pixels on the flank of a brighter
        # band above (the skin's, whose lower edge has "nothing brighter below" too) are none
        r = max(1, int(round(st.ridge_mm / pixel_mm)))
        score *= s >= cv2.dilate(s, np.ones((2 * r + 1, 1), np.uint8))
    score[: int(round(st.skin_mm / pixel_mm))] = 0.0
    score[max(0, rows - max(gap, int(round(st.min_shadow_mm / pixel_mm)))):] = 0.0  # no shadow
    return score.astype(np.float32)


def best_path(score, threshold: float, slope: float, jump_cost: float, run_cost: float,
              weak_columns: int = 3) -> np.ndarray:
    """Row per column of the best run through ``score`` (rows, cols); -1 where off the run.

    Maximises Σ (score − threshold) over the columns on the path, less
    ``jump_cost`` per row moved between neighbours (at most ``slope`` rows) and
    ``run_cost`` per run started; only the best-scoring run is kept, cut
    where ``weak_columns`` or more of its columns fall below the threshold.
    """
    sc = np.asarray(score, dtype=np.float64) - threshold
    rows, cols = sc.shape
    j = max(1, int(np.ceil(slope)))
    shifts = np.arange(-j, j + 1)
    pen = jump_cost * np.abs(shifts)
    # a run starts afresh (from 0, less run_cost), so ``on`` at a run's end is its own score
    on = np.empty((cols, rows))
    back = np.zeros((cols, rows), dtype=np.int64)      # previous row, or -1: the run starts
    on[0] = sc[:, 0] - run_cost
    back[0] = -1
    v = np.arange(rows)
    for u in range(1, cols):
        prev = on[u - 1]
        cand = np.full((len(shifts), rows), -np.inf)
        for i, d in enumerate(shifts):
            lo, hi = max(0, -d), min(rows, rows - d)
            cand[i, lo:hi] = prev[lo + d:hi + d] - pen[i]
        k = np.argmax(cand, axis=0)
        stay = cand[k, v]
        from_on = stay >= -run_cost
        on[u] = sc[:, u] + np.where(from_on, stay, -run_cost)
        back[u] = np.where(from_on, v + shifts[k], -1)
    # the single best run: where ``on`` peaks, traced back to where it started
    path = np.full(cols, -1, dtype=np.int64)
    u_end = int(np.argmax(on.max(axis=1)))
    if on[u_end].max() <= 0:
        return path
    r = int(np.argmax(on[u_end]))
    u = u_end
    while u >= 0 and r >= 0:
        path[u] = r
        r = int(back[u, r])
        u -= 1
    return _strongest_piece(path, sc, weak_columns)


def _strongest_piece(path: np.ndarray, sc: np.ndarray, weak_columns: int) -> np.ndarray:
    """Cut the run where it crosses ``weak_columns`` or more columns below the threshold (a
    bridge between two echoes, or an echo fading out) and keep the piece that scores most."""
    on = np.flatnonzero(path >= 0)
    if on.size == 0:
        return path
    gain = np.zeros(path.size)
    gain[on] = sc[path[on], on]
    weak = np.zeros(path.size, dtype=bool)
    weak[on] = gain[on] < 0
    lab, n = ndimage.label(weak)
    cut = weak & np.isin(lab, [i for i in range(1, n + 1)
                               if np.count_nonzero(lab == i) >= weak_columns])
    keep = (path >= 0) & ~cut
    pieces, m = ndimage.label(keep)
    if m <= 1:
        out = path.copy()
        out[~keep] = -1
        return out
    totals = ndimage.sum(gain, pieces, index=np.arange(1, m + 1))
    out = np.full(path.size, -1, dtype=np.int64)
    best = pieces == (1 + int(np.argmax(totals)))
    out[best] = path[best]
    return out


def surface_rows(image, path, pixel_mm: float, settings: EchoSettings | None = None
                 ) -> np.ndarray:
    """Sub-pixel intensity maximum of the blurred frame within ``refine_px`` of the path."""
    st = settings or EchoSettings()
    s = _blur(image, st.smooth_mm / pixel_mm).astype(np.float64)
    rows, cols = s.shape
    out = np.full(cols, np.nan)
    r = st.refine_px
    for u in np.flatnonzero(np.asarray(path) >= 0):
        lo, hi = max(0, path[u] - r), min(rows, path[u] + r + 1)
        k = lo + int(np.argmax(s[lo:hi, u]))
        off = 0.0
        if 0 < k < rows - 1:
            a, b, c = s[k - 1, u], s[k, u], s[k + 1, u]
            den = a - 2 * b + c
            if den < 0:
                off = float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
        out[u] = k + off
    return out


def _median_paths(paths: np.ndarray, k: int, n_side: int) -> np.ndarray:
    lo, hi = max(0, k - n_side), min(len(paths), k + n_side + 1)
    others = [paths[i] for i in range(lo, hi) if i != k]
    if not others:
        return np.full(paths.shape[1], np.nan)
    stack = np.stack(others).astype(np.float64)
    stack[stack < 0] = np.nan
    have = np.sum(np.isfinite(stack), axis=0)
    med = np.full(stack.shape[1], np.nan)
    ok = have * 2 >= len(others)
    if ok.any():
        med[ok] = np.nanmedian(stack[:, ok], axis=0)
    return med


def detect_bone(frames, pixel_mm: float, settings: EchoSettings | None = None
                ) -> EchoDetection:
    """Bone surface rows in every frame of a sweep (see the module docstring).

    Raises ValueError (naming how many frames were tried) when the sweep shows
    no bone.
    """
    st = settings or EchoSettings()
    f = np.asarray(frames, dtype=np.float32)
    if f.ndim != 3 or f.shape[0] == 0:
        raise ValueError(f"frames: expected (N, rows, cols) with N ≥ 1, got {f.shape}")
    if not pixel_mm > 0:
        raise ValueError(f"pixel_mm: expected > 0, got {pixel_mm}")
    n, rows, cols = f.shape
    bright = float(np.percentile(_blur(f.reshape(-1, cols), st.smooth_mm / pixel_mm),
                                 st.bright_percentile))
    tissue = tissue_profile(f, pixel_mm, st) if st.shadow_weight > 0 else None
    scores = np.stack([echo_score(f[k], pixel_mm, bright, st, tissue) for k in range(n)])
    slope = st.slope
    args = (st.threshold, slope, st.jump_cost, st.run_cost,
            max(2, int(round(st.weak_mm / pixel_mm))))
    paths = np.stack([best_path(scores[k], *args) for k in range(n)])
    # second pass: continuity with the neighbouring frames' paths
    if n > 1:
        band = st.band_mm / pixel_mm
        v = np.arange(rows, dtype=np.float64)[:, None]
        second = paths.copy()
        for k in range(n):
            med = _median_paths(paths, k, st.neighbours)
            if not np.isfinite(med).any():
                continue
            w = np.exp(-0.5 * ((v - med[None, :]) / band) ** 2)
            w[:, ~np.isfinite(med)] = 0.25     # beyond the neighbours' bone: possible, less likely
            second[k] = best_path(scores[k] * w, *args)
        paths = second
    out = np.full((n, cols), np.nan)
    conf = np.zeros(n)
    ncol = np.zeros(n, dtype=np.int64)
    min_cols = max(3, int(np.ceil(st.min_columns_mm / pixel_mm)))
    for k in range(n):
        on = paths[k] >= 0
        ncol[k] = int(on.sum())
        if ncol[k] == 0:
            continue
        conf[k] = float(np.median(scores[k][paths[k][on], np.flatnonzero(on)]))
        out[k] = surface_rows(f[k], paths[k], pixel_mm, st)
    found = (ncol >= min_cols) & (conf >= st.min_confidence)
    if n >= st.min_run_frames:
        # a bone seen in a frame is seen in its neighbours too: isolated hits are not bone
        lab, m = ndimage.label(found)
        for i in range(1, m + 1):
            if np.count_nonzero(lab == i) < st.min_run_frames:
                found[lab == i] = False
    out[~found] = np.nan
    out = np.stack([_drop_outliers(r) for r in out])
    need = max(1, int(np.ceil(st.min_found_fraction * n)))
    if found.sum() < need:
        raise ValueError(f"segmentation: no bone surface found in the sweep: an echo with a "
                         f"shadow below it in {int(found.sum())} of the {n} frames tried "
                         f"(at least {need} needed)")
    return EchoDetection(rows=out, confidence=conf, columns=ncol, found=found)


def _drop_outliers(ridge: np.ndarray, outlier_px: float = 1.5, window: int = 9) -> np.ndarray:
    """Points more than ``outlier_px`` off the running median of their neighbours are dropped."""
    r = ridge.copy()
    ok = np.isfinite(r)
    if ok.sum() >= 3:
        idx = np.flatnonzero(ok)
        med = ndimage.median_filter(r[idx], size=window, mode="mirror")
        r[idx[np.abs(r[idx] - med) > outlier_px]] = np.nan
    return r
