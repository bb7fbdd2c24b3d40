"""Wire intersections in B-mode frames: collinear lines, labelled wires, the segmenter.

Candidate dots come from one of the spot detectors of
:mod:`calib.wire_detection` (PLUS's morphological pipeline or seed 003's
threshold and minimum enclosing circle). They then go through the same
labelling, from the phantom geometry:
the wires of one N-wire pattern (or of one seed-003 layer) are coplanar, so
their dots lie on a line. All lines through pairs of dots are scored at once
(numpy), kept when they hold exactly as many dots as a pattern has wires
within ``collinear_max_distance_mm`` and lie within the allowed angles; then
a depth-first search picks one line per pattern, top to bottom, disjoint and
near-parallel, with the spacing between lines matching the spacing of the
pattern planes (allowing ``max_tilt_deg`` of probe tilt, which only
lengthens it) and consistent ratios between spacings, each line as wide as
its pattern, maximising the summed dot intensity. PLUS's line finder and
labelling (PlusFidLineFinder, PlusFidLabeling) use the same cues with a
hard-wired fCal layout; this one reads the layout off any phantom.

Which end of a line is the pattern's first wire, and whether the pattern
nearest the probe is the first listed, depend on how the probe was held.
:class:`SegmentedFrames` keeps the matched lines and gives the wire points for
any of the four conventions; :mod:`calib.probe_recording` picks the one that
calibrates consistently.

Written here rather than taken from a library: the labelling is specific to
wire phantoms.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from dataclasses import dataclass, field, replace

import numpy as np

from calib.choices import DEPTH_ORDERS, LATERAL_ORDERS
from calib.phantom import MULTI_NWIRE, NWIRE, PhantomDefinition
from calib.wire_detection import SegmentationSettings, detect_dots_morphology, detect_dots_seed003

__all__ = [
    "PatternLayout",
    "LineMatch",
    "pattern_layout",
    "find_pattern_lines",
    "WireSegmenter",
    "SegmentedFrames",
    "DEPTH_ORDERS",
    "LATERAL_ORDERS",
]


# ---- phantom layout -------------------------------------------------------------------------


@dataclass(frozen=True)
class PatternLayout:
    """What the labelling needs of each coplanar pattern, in phantom order.

    ``sizes``: wires per pattern; ``widths_mm``: distance between its outer
    wires across the wire direction; ``centres_mm``: its lateral centre (along
    the first pattern's lateral axis); ``gaps_mm``: distance between the planes
    of consecutive patterns; ``patterns``: indices into ``phantom.patterns``;
    ``wires``: for each, the indices into ``phantom.wires``.
    """

    sizes: tuple[int, ...]
    widths_mm: tuple[float, ...]
    centres_mm: tuple[float, ...]
    gaps_mm: tuple[float, ...]
    patterns: tuple[int, ...]
    wires: tuple[tuple[int, ...], ...]

    def reversed(self) -> PatternLayout:
        """The layout with the patterns in the opposite order."""
        return PatternLayout(self.sizes[::-1], self.widths_mm[::-1], self.centres_mm[::-1],
                             self.gaps_mm[::-1], self.patterns[::-1], self.wires[::-1])


def pattern_layout(phantom: PhantomDefinition) -> PatternLayout:
    """The coplanar wire patterns of ``phantom`` (``"NWire"``, ``"MultiNWire"``) as a layout.

    Raises ``ValueError`` when the phantom has none (then its wires cannot be
    labelled from the image alone).
    """
    index = {w.name: i for i, w in enumerate(phantom.wires)}
    sizes, widths, centres, planes, pats, wires = [], [], [], [], [], []
    lateral_axis = None
    for p, pattern in enumerate(phantom.patterns):
        if pattern.kind not in (NWIRE, MULTI_NWIRE):
            continue
        first, last = pattern.wires[0], pattern.wires[-1]
        d = np.subtract(first.back, first.front)
        d /= np.linalg.norm(d)
        offset = np.subtract(last.front, first.front)
        across = offset - (offset @ d) * d
        width = float(np.linalg.norm(across))
        if width < 1e-6:
            raise ValueError(f"phantom {phantom.name!r}: pattern {p + 1} has its outer wires "
                             "on one line")
        normal = np.cross(d, across / width)
        if lateral_axis is None:
            lateral_axis = across / width
        ends = np.array([w.front for w in pattern.wires] + [w.back for w in pattern.wires])
        lateral = ends @ lateral_axis
        sizes.append(len(pattern.wires))
        widths.append(width)
        centres.append(float(0.5 * (lateral.min() + lateral.max())))
        planes.append((np.asarray(first.front, dtype=np.float64), normal))
        pats.append(p)
        wires.append(tuple(index[w.name] for w in pattern.wires))
    if not sizes:
        raise ValueError(f"phantom {phantom.name!r}: has no N-wire pattern; its wires cannot be "
                         "found and labelled in the image")
    gaps = []
    for (p0, n0), (p1, _) in zip(planes[:-1], planes[1:], strict=True):
        gaps.append(float(abs(n0 @ (p1 - p0))))
    if any(g < 1e-6 for g in gaps):
        raise ValueError(f"phantom {phantom.name!r}: two wire patterns lie in the same plane; "
                         "the labelling needs one pattern per plane")
    return PatternLayout(tuple(sizes), tuple(widths), tuple(centres), tuple(gaps), tuple(pats),
                         tuple(wires))


# ---- line finding and labelling -------------------------------------------------------------


@dataclass(frozen=True)
class LineMatch:
    """One line per pattern, top to bottom: ``lines[p]`` is (k_p, 2), sorted along +u.

    ``patterns[p]`` is the index into ``phantom.patterns`` of the pattern
    assigned to line ``p`` (depth order ``order``); ``score`` the summed dot
    intensity.
    """

    lines: tuple[np.ndarray, ...]
    patterns: tuple[int, ...]
    order: str
    score: float


@dataclass
class _Line:
    idx: tuple[int, ...]
    mask: int
    centre: np.ndarray
    direction: np.ndarray
    normal: np.ndarray
    span: float
    score: float
    points: np.ndarray


def _fit_line(pts: np.ndarray):
    c = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - c)
    d = vt[0]
    if d[0] < 0 or (d[0] == 0 and d[1] < 0):
        d = -d
    n = np.array([-d[1], d[0]])
    return c, d, n


def _candidate_lines(dots: np.ndarray, sizes: set[int], s: SegmentationSettings) -> list[_Line]:
    k = len(dots)
    if k < min(sizes):
        return []
    xy = dots[:, :2]
    i, j = np.triu_indices(k, 1)
    d = xy[j] - xy[i]
    length = np.linalg.norm(d, axis=1)
    ok = length > 0
    i, j, d, length = i[ok], j[ok], d[ok], length[ok]
    d = d / length[:, None]
    theta = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    theta = (theta + 90.0) % 180.0 - 90.0
    ok = (theta >= s.min_theta_deg) & (theta <= s.max_theta_deg)
    i, d = i[ok], d[ok]
    n = np.column_stack([-d[:, 1], d[:, 0]])
    rel = xy[None, :, :] - xy[i][:, None, :]                       # (pairs, K, 2)
    dist = np.abs(rel[..., 0] * n[:, None, 0] + rel[..., 1] * n[:, None, 1])
    tol = s.px(s.collinear_max_distance_mm)
    inlier = dist <= tol
    weights = 1 << np.arange(k, dtype=np.int64)
    masks = np.unique(inlier.astype(np.int64) @ weights)
    lines: list[_Line] = []
    seen: set[int] = set()
    max_size = max(sizes)
    for mask in masks.tolist():
        idx = [b for b in range(k) if mask >> b & 1]
        if len(idx) < min(sizes) or len(idx) > max_size + 3:
            continue
        subsets = []
        if len(idx) in sizes:
            subsets.append(idx)
        if len(idx) > min(sizes):
            c, dd, _ = _fit_line(xy[idx])
            order = [idx[t] for t in np.argsort((xy[idx] - c) @ dd)]
            for size in sizes:
                if size < len(order):
                    # a stray echo on the line: try leaving out any of the extra dots
                    subsets += [list(combo) for combo in itertools.combinations(order, size)]
        for sub in subsets:
            m = sum(1 << b for b in sub)
            if m in seen:
                continue
            seen.add(m)
            pts = xy[sub]
            c, dd, nn = _fit_line(pts)
            if np.max(np.abs((pts - c) @ nn)) > tol:
                continue
            along = (pts - c) @ dd
            order = np.argsort(along)
            lines.append(_Line(tuple(sub[t] for t in order), m, c, dd, nn,
                               float(along.max() - along.min()), float(dots[sub, 2].sum()),
                               pts[order]))
    return lines


def find_pattern_lines(dots, layout: PatternLayout, settings: SegmentationSettings | None = None,
                       order: str = "as-listed") -> LineMatch | None:
    """The best set of pattern lines among candidate ``dots`` (K, ≥2), or None if none fits.

    ``order="as-listed"``: the top line is ``layout``'s first pattern;
    ``"reversed"``: its last.
    """
    s = settings or SegmentationSettings()
    if order not in DEPTH_ORDERS:
        raise ValueError(f"order: expected one of {DEPTH_ORDERS}, got {order!r}")
    lay = layout if order == "as-listed" else layout.reversed()
    dots = np.asarray(dots, dtype=np.float64).reshape(-1, 3) if np.size(dots) else np.zeros((0, 3))
    lines = _candidate_lines(dots, set(lay.sizes), s)
    if not lines:
        return None
    n_pat = len(lay.sizes)
    cos_tilt = math.cos(math.radians(s.max_tilt_deg))
    tol = s.max_line_pair_distance_error_percent / 100.0
    max_angle = math.radians(s.max_angle_difference_deg)
    width_ok = []
    for p in range(n_pat):
        lo, hi = (1 - 1.5 * tol) * s.px(lay.widths_mm[p]), s.px(lay.widths_mm[p]) / cos_tilt
        width_ok.append([ln for ln in lines if len(ln.idx) == lay.sizes[p] and lo <= ln.span <= hi])
    best: tuple[float, list[_Line]] | None = None

    def extend(chain: list[_Line], used: int, score: float):
        nonlocal best
        p = len(chain)
        if p == n_pat:
            if best is None or score > best[0]:
                best = (score, list(chain))
            return
        first, prev = chain[0], chain[-1]
        gap_px = s.px(lay.gaps_mm[p - 1])
        for ln in width_ok[p]:
            if ln.mask & used:
                continue
            if math.acos(min(1.0, abs(float(ln.direction @ first.direction)))) > max_angle:
                continue
            offset = float(first.normal @ (ln.centre - prev.centre))
            if not (gap_px * (1 - tol) <= offset <= gap_px * (1 + tol) / cos_tilt):
                continue
            if p >= 2:
                first_gap = float(first.normal @ (chain[1].centre - first.centre))
                expected = lay.gaps_mm[p - 1] / lay.gaps_mm[0]
                if abs(offset / first_gap - expected) > 2 * tol * expected:
                    continue
            shift = abs(float(first.direction @ (ln.centre - prev.centre)))
            expected_shift = abs(lay.centres_mm[p] - lay.centres_mm[p - 1])
            if shift > s.px(s.max_line_shift_mm + expected_shift):
                continue
            chain.append(ln)
            extend(chain, used | ln.mask, score + ln.score)
            chain.pop()

    for ln in width_ok[0]:
        extend([ln], ln.mask, ln.score)
    if best is None:
        return None
    score, chain = best
    return LineMatch(tuple(ln.points.copy() for ln in chain), lay.patterns, order, score)


# ---- the segmenter --------------------------------------------------------------------------


@dataclass(eq=False)
class SegmentedFrames:
    """Line matches of many frames; wire points under any labelling convention.

    ``matches[f][order]`` is the :class:`LineMatch` of frame ``f`` for depth
    order ``order`` (None when no pattern fits); ``dots[f]`` its candidates.
    """

    phantom: PhantomDefinition
    layout: PatternLayout
    matches: list[dict]
    dots: list[np.ndarray] = field(default_factory=list)
    seconds: float = 0.0

    def __len__(self) -> int:
        return len(self.matches)

    def found(self, order: str = "as-listed") -> np.ndarray:
        """(F,) mask of frames where the pattern was found in depth order ``order``."""
        return np.array([m.get(order) is not None for m in self.matches], dtype=bool)

    def found_any(self) -> np.ndarray:
        """(F,) mask of frames where a pattern was found in any depth order."""
        return np.array([any(v is not None for v in m.values()) for m in self.matches],
                        dtype=bool)

    def points(self, order: str = "as-listed", lateral: str = "left-to-right") -> np.ndarray:
        """(F, W, 2) wire points (u, v) labelled with the given convention; NaN where not found.

        ``lateral="left-to-right"``: each pattern's first wire is its leftmost dot.
        """
        if lateral not in LATERAL_ORDERS:
            raise ValueError(f"lateral: expected one of {LATERAL_ORDERS}, got {lateral!r}")
        n_wires = len(self.phantom.wires)
        out = np.full((len(self.matches), n_wires, 2), np.nan)
        wires_of = dict(zip(self.layout.patterns, self.layout.wires, strict=True))
        for f, m in enumerate(self.matches):
            match = m.get(order)
            if match is None:
                continue
            for line, p in zip(match.lines, match.patterns, strict=True):
                pts = line if lateral == "left-to-right" else line[::-1]
                out[f, list(wires_of[p])] = pts
        return out

    def conventions(self) -> list[tuple[str, str]]:
        """The (depth order, lateral order) pairs segmented."""
        orders = sorted({o for m in self.matches for o in m}, key=DEPTH_ORDERS.index)
        return [(o, lat) for o in orders for lat in LATERAL_ORDERS]


class WireSegmenter:
    """Configured once for a phantom, applied to many frames (SimpleITK's filter style).

    ``depth_orders``: which depth conventions to try (``"as-listed"``: the
    pattern nearest the top of the image is the first listed).
    """

    def __init__(self, phantom: PhantomDefinition, settings: SegmentationSettings | None = None,
                 depth_orders: Iterable[str] = DEPTH_ORDERS):
        self.phantom = phantom
        self.settings = settings or SegmentationSettings()
        self.layout = pattern_layout(phantom)
        self.depth_orders = tuple(depth_orders)
        for o in self.depth_orders:
            if o not in DEPTH_ORDERS:
                raise ValueError(f"depth order: expected one of {DEPTH_ORDERS}, got {o!r}")
        if not self.depth_orders:
            raise ValueError("depth orders: need at least one")
        # a symmetric layout matches both orders with the same lines: search once
        lay, rev = self.layout, self.layout.reversed()
        self._symmetric = (lay.sizes == rev.sizes
                           and np.allclose(lay.widths_mm, rev.widths_mm, rtol=1e-9)
                           and np.allclose(lay.centres_mm, rev.centres_mm, rtol=1e-9)
                           and np.allclose(lay.gaps_mm, rev.gaps_mm, rtol=1e-9))

    def with_settings(self, **changes) -> WireSegmenter:
        """A copy with some settings changed."""
        return WireSegmenter(self.phantom, replace(self.settings, **changes), self.depth_orders)

    def detect(self, image) -> np.ndarray:
        """Candidate dots of one frame (the configured detector)."""
        if self.settings.detector == "seed003":
            return detect_dots_seed003(image, self.settings)
        return detect_dots_morphology(image, self.settings)

    def match(self, dots) -> dict:
        """Depth order → :class:`LineMatch` (or None) for one frame's dots."""
        out = {}
        for o in self.depth_orders:
            if self._symmetric and o == "reversed" and "as-listed" in out:
                m = out["as-listed"]
                out[o] = None if m is None else LineMatch(
                    m.lines, tuple(self.layout.patterns[::-1]), o, m.score)
                continue
            out[o] = find_pattern_lines(dots, self.layout, self.settings, o)
        return out

    def segment(self, image) -> tuple[np.ndarray, dict]:
        """``(dots, matches)`` of one frame."""
        dots = self.detect(image)
        return dots, self.match(dots)

    def segment_frames(self, frames, progress: bool = False, desc: str = "segmenting"
                       ) -> SegmentedFrames:
        """Segment every frame of ``frames`` (N, rows, cols); tqdm bar on stderr if ``progress``."""
        import time

        frames = np.asarray(frames)
        if frames.ndim != 3:
            raise ValueError(f"frames: expected (N, rows, cols), got shape {frames.shape}")
        iterator = range(len(frames))
        if progress:
            from tqdm import tqdm

            iterator = tqdm(iterator, desc=desc, unit="frame", leave=False)
        t0 = time.perf_counter()
        dots, matches = [], []
        for f in iterator:
            d, m = self.segment(frames[f])
            dots.append(d)
            matches.append(m)
        return SegmentedFrames(self.phantom, self.layout, matches, dots,
                               time.perf_counter() - t0)
