"""Rigid CPD for vessel point sets that overlap only partly: stays near its start, says how sure.

Real 3D US – CT vessel point sets do not describe the same tree (issue 16):
the US sees part of the liver, the CT also holds the cava and the portal
trunk, the US segmentation misses branches and adds clutter. Plain rigid CPD
(:func:`fusion.cpd.rigid_cpd`) slides on such pairs, and
:func:`register_partial` changes two settings of the same EM, each measured
on ``usnav bench cpd --protocol partial`` (chosen on the abdomen generator,
then checked on the coral one):

- **Start variance.** Plain CPD starts σ² at the mean squared distance over
  all pairs. For sets that overlap partly that is dominated by what does not
  match (the tree outside the US field, the cava), and at that σ² the first
  iterations pull the two centroids together: started at the *true*
  transform, plain CPD slid to 26–66° on 3 of 12 pairs at 30 % overlap. Here
  σ starts at ``start_sigma`` (10 mm: about half the largest start error
  the protocol draws, 20 mm), so only structures within reach of the start
  attract each other. (σ starting at 20 mm slid again on one pair in six.)
- **Variance floor.** σ is kept above ``min_sigma_fraction`` = 0.85 times the
  median nearest-neighbour spacing of the fixed points (plain CPD: 0.25). A
  mixture of sparse, noisy centroids with σ below their spacing is lumpy and
  the rotation follows the noise; with the floor, rotation errors at 50 %
  overlap fell from 0.76° to 0.49° (mean over six abdomen pairs).

Estimating the outlier weight by EM (``estimate_w``) was measured too and
made the errors larger (coral 50 %: 0.36 → 0.63°), so ``w`` stays fixed.

Confidence (:func:`assess`): the EM runs again, on random subsets, from
``checks`` perturbed copies of the start (``check_deg`` about the moving
centroid and ``check_mm`` along fixed directions), and each answer is scored
by its log-likelihood on all the points (multi-start scored on the points the
subsets left out too). A result is doubtful when a run that fits as well
(within :data:`LL_MARGIN` per point) ends elsewhere, when one fits better,
when it moved from the start by more than the
start's stated uncertainty (``prior_deg`` / ``prior_mm``), or when too few
moving points lie on the fixed surface. Written here because no library
gives a registration's reliability; the thresholds are measured in the
benchmark (:mod:`fusion.bench.cpd_partial`).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from calib import transforms as tf
from calib.registration import check_point_configuration
from fusion.cpd.registration import CPDResult, _spacing, _subset, cpd_log_likelihood, rigid_cpd

__all__ = ["Confidence", "assess", "register_partial", "START_SIGMA_MM", "SIGMA_FRACTION",
           "CENTROID_NOTE"]

START_SIGMA_MM = 10.0    # σ at the start when a start transform is given
SIGMA_FRACTION = 0.85    # σ floor / median nearest-neighbour spacing of the fixed points
CHECK_DEG, CHECK_MM = 10.0, 10.0   # perturbation of the start for the agreement check
PRIOR_DEG, PRIOR_MM = 30.0, 30.0   # the start's stated uncertainty
SPREAD_DEG, SPREAD_MM = 5.0, 3.0   # a check run this far from the result disagrees with it
LL_MARGIN = 0.003        # log-likelihood per fixed point within which two fits compete
MIN_INLIERS = 0.8        # smallest fraction of moving points within 3 σ of a fixed point
CENTROID_NOTE = ("no start given: the multi-start aligns the centroids of the two sets, which "
                 "is wrong for sets that overlap only partly (give a start, --init)")
# Rotation axes and shift directions of the check runs (cube corners, then its faces).
_DIRECTIONS = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1], [1, 0, 0],
                        [0, 1, 0], [0, 0, 1], [-1, 0, 0]], float)
_DIRECTIONS /= np.linalg.norm(_DIRECTIONS, axis=1, keepdims=True)


@dataclass
class Confidence:
    """Whether a rigid registration can be trusted, and why (see the module docstring)."""

    trustworthy: bool
    reasons: list[str]
    check_spread_deg: float     # largest rotation between a competing check run and the result
    check_spread_mm: float      # largest RMS displacement of the moving points between them
    moved_deg: float            # rotation from the start to the result
    moved_mm: float             # RMS displacement of the moving points from the start
    inlier_fraction: float      # moving points within 3 σ of a fixed point, mapped
    checks: int
    seconds: float
    note: str = ""
    check_runs: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def _difference(a: np.ndarray, b: np.ndarray, points: np.ndarray) -> tuple[float, float]:
    """Rotation (degrees) and RMS displacement of ``points`` (mm) between two transforms."""
    rot = math.degrees(tf.rotation_error(a[:3, :3], b[:3, :3]))
    d = tf.apply(a, points) - tf.apply(b, points)
    return rot, float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def _perturbed(start: np.ndarray, moving: np.ndarray, i: int, deg: float, mm: float
               ) -> np.ndarray:
    """``start`` turned by ``deg`` about the mapped moving centroid and shifted by ``mm``."""
    c = tf.apply(start, moving.mean(axis=0)[None])[0]
    axis = _DIRECTIONS[i % len(_DIRECTIONS)]
    shift = _DIRECTIONS[(i + 1) % len(_DIRECTIONS)] * mm
    rot = tf.transform_from_rotvec([0.0, 0.0, 0.0, *(math.radians(deg) * axis)])[:3, :3]
    return tf.make_transform(rot, c - rot @ c + shift) @ start


def assess(fixed, moving, fixed_from_moving, start, *, sigma2: float, w: float = 0.1,
           min_sigma: float | None = None, start_sigma: float = START_SIGMA_MM,
           checks: int = 4, check_deg: float = CHECK_DEG, check_mm: float = CHECK_MM,
           check_points: tuple[int, int] = (1000, 500), prior_deg: float = PRIOR_DEG,
           prior_mm: float = PRIOR_MM, max_iterations: int = 150, threads: int | None = None,
           device="auto", seed: int | np.random.Generator = 0) -> Confidence:
    """How far to trust ``fixed_from_moving`` (a registration of ``moving`` onto ``fixed``).

    ``start`` is the transform the registration started from; ``sigma2`` its
    final variance (sets the inlier distance, 3 σ). The check runs use the
    settings of :func:`register_partial` on ``check_points`` random
    (fixed, moving) subsets.
    """
    t0 = time.perf_counter()
    x = check_point_configuration(fixed, "fixed points")
    y = check_point_configuration(moving, "moving points")
    result = tf.as_transform(fixed_from_moving, "fixed_from_moving")
    start = tf.as_transform(start, "start")
    if not (isinstance(checks, int) and checks >= 0):
        raise ValueError(f"checks: expected a non-negative integer, got {checks!r}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    floor = SIGMA_FRACTION * _spacing(x) if min_sigma is None else float(min_sigma)
    moved_deg, moved_mm = _difference(result, start, y)
    from scipy.spatial import cKDTree

    reach = 3.0 * math.sqrt(max(float(sigma2), floor**2))
    d, _ = cKDTree(x).query(tf.apply(result, y), distance_upper_bound=reach)
    inliers = float(np.mean(np.isfinite(d)))
    runs, spread_deg, spread_mm, better = [], 0.0, 0.0, 0.0
    xs, ys = _subset(x, check_points[0], rng), _subset(y, check_points[1], rng)
    s2 = max(float(sigma2), floor**2)
    own = cpd_log_likelihood(x, y, result, s2, w) / len(x) if checks else 0.0
    for i in range(checks):
        init = _perturbed(start, y, i, check_deg, check_mm)
        r = rigid_cpd(xs, ys, w=w, init=init, sigma2=start_sigma**2, min_sigma=floor,
                      max_iterations=max_iterations, tolerance=1e-6, threads=threads,
                      device=device, seed=rng)
        rot, mm = _difference(r.fixed_from_moving, result, y)
        # Scored on all the points at the result's σ²: a check run stuck in a worse fit (the
        # subsets hold less to go by) does not count against the result.
        gain = cpd_log_likelihood(x, y, r.fixed_from_moving, s2, w) / len(x) - own
        runs.append({"rotation_deg": rot, "rms_mm": mm, "iterations": r.iterations,
                     "log_likelihood_gain": gain})
        if gain > -LL_MARGIN:
            spread_deg, spread_mm = max(spread_deg, rot), max(spread_mm, mm)
            better = max(better, gain)
    reasons = []
    if spread_deg > SPREAD_DEG or spread_mm > SPREAD_MM:
        reasons.append(f"starts disagree: runs from starts {check_deg:g}° / {check_mm:g} mm "
                       f"away fit as well or better {spread_deg:.1f}° / {spread_mm:.1f} mm "
                       f"from the result")
    elif better > LL_MARGIN:
        reasons.append(f"a run from a start {check_deg:g}° / {check_mm:g} mm away fits better "
                       f"(+{better:.3f} log-likelihood per point)")
    if moved_deg > prior_deg or moved_mm > prior_mm:
        reasons.append(f"moved {moved_deg:.1f}° / {moved_mm:.1f} mm from the start, beyond "
                       f"its stated uncertainty ({prior_deg:g}° / {prior_mm:g} mm)")
    if inliers < MIN_INLIERS:
        reasons.append(f"only {inliers:.0%} of the moving points lie within {reach:.1f} mm of "
                       f"a fixed point")
    return Confidence(trustworthy=not reasons, reasons=reasons, check_spread_deg=spread_deg,
                      check_spread_mm=spread_mm, moved_deg=moved_deg, moved_mm=moved_mm,
                      inlier_fraction=inliers, checks=checks,
                      seconds=time.perf_counter() - t0, check_runs=runs)


def register_partial(fixed, moving, init=None, *, w: float = 0.1,
                     start_sigma: float = START_SIGMA_MM, min_sigma: float | None = None,
                     min_sigma_fraction: float = SIGMA_FRACTION, max_iterations: int = 300,
                     tolerance: float = 1e-8, checks: int = 4, device="auto", dtype=None,
                     threads: int | None = None, callback=None, starts="robust",
                     seed: int | np.random.Generator = 0, **cpd_options) -> CPDResult:
    """Rigid CPD of ``moving`` onto ``fixed`` for partly overlapping sets, with a confidence.

    ``init`` (``fixed_from_moving``) is the start. Without it the multi-start
    of :func:`fusion.cpd.rigid_cpd` (``starts``: ``"robust"``, ``"axes"``,
    ``"centroid"`` or a list of 4×4) picks one, and those starts
    align the centroids, which is wrong for sets that overlap only partly:
    the result's confidence says so in its ``note``. The EM then runs from
    the start with σ starting at ``start_sigma`` (mm) and kept above
    ``min_sigma`` (default ``min_sigma_fraction`` times the fixed points'
    median nearest-neighbour spacing), at most ``max_iterations`` iterations
    or until the log-likelihood changes by at most ``tolerance``
    (relatively). ``checks`` perturbed starts feed :func:`assess`; the result
    carries its :class:`Confidence` as a dict in ``confidence``.
    """
    t0 = time.perf_counter()
    x = check_point_configuration(fixed, "fixed points")
    y = check_point_configuration(moving, "moving points")
    if not (isinstance(start_sigma, int | float) and start_sigma > 0
            and math.isfinite(start_sigma)):
        raise ValueError(f"start_sigma: expected a positive number (mm), got {start_sigma!r}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    floor = min_sigma_fraction * _spacing(x) if min_sigma is None else float(min_sigma)
    note, start_name = "", "init"
    if init is None:
        kind = "robust" if isinstance(starts, str) and starts in ("auto", "given") else starts
        # The EM below refines the winner: its own refinement on all the points can be short.
        found = rigid_cpd(x, y, w=w, starts=kind, max_iterations=min(max_iterations, 60),
                          tolerance=tolerance, device=device, dtype=dtype, threads=threads,
                          seed=rng, **cpd_options)
        init = found.fixed_from_moving
        start_name = f"multi-start:{found.start}"
        note = CENTROID_NOTE
    start = tf.as_transform(init, "init")
    result = rigid_cpd(x, y, w=w, init=start, sigma2=start_sigma**2, min_sigma=floor,
                       max_iterations=max_iterations, tolerance=tolerance, device=device,
                       dtype=dtype, threads=threads, callback=callback, seed=rng,
                       **cpd_options)
    conf = assess(x, y, result.fixed_from_moving, start, sigma2=result.sigma2, w=w,
                  min_sigma=floor, start_sigma=start_sigma, checks=checks, threads=threads,
                  device=device, seed=rng)
    conf.note = note
    result.method = "partial"
    result.start = start_name
    result.confidence = conf.to_dict()
    result.seconds = time.perf_counter() - t0
    return result
