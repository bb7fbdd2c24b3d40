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

Speed (``engine``, measured on the benchmark's 120 pairs, 2,500 × 1,200
points, one core): the dense engine took 0.9–1.8 s a pair, 25–90 EM
iterations at 15 ms on all the points and about half of it in the check
runs. On the CPU the EM now runs in :mod:`fusion.cpd.sparse` (coarse on
stratified subsets while σ is large, then the truncated E-step on all the
points, SQUAREM once σ has settled): 0.04–0.07 s for the main run and
0.13–0.19 s with the checks, the same success counts and mean errors to
0.001°, and closer to the converged EM than the dense run at the same
tolerance (median 0.0001° from it, against 0.004°). A check run stops once it
is at σ's floor within :data:`AGREE_DEG` / :data:`AGREE_MM` of the result
(845 of 960 check runs, on this module's and plain CPD's results): such a
run can neither spread beyond :data:`SPREAD_DEG` / :data:`SPREAD_MM` nor fit
much better than a converged result (their gains were at most 0.0009 per
point, against :data:`LL_MARGIN`). Measured and not kept: float32 in the
dense engine (slower: ``exp`` of arguments clamped at −700 underflows into a
slow path; clamped at −87, 10–13 ms against 15 ms an E-step), random
instead of stratified coarse subsets (two pairs in 120 moved 20–30° into
another basin), a looser tolerance (1e-7: 6 % fewer iterations), other
coarse subset sizes (400 × 200 to 800 × 400: no faster).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from calib import transforms as tf
from calib.registration import check_point_configuration
from fusion.choices import PARTIAL_ENGINES
from fusion.cpd.engine import select_device
from fusion.cpd.registration import CPDResult, _spacing, _subset, cpd_log_likelihood, rigid_cpd
from fusion.cpd.sparse import SparseEM, sparse_rigid_cpd

__all__ = ["Confidence", "assess", "register_partial", "check_engine", "resolve_engine",
           "START_SIGMA_MM", "SIGMA_FRACTION", "CENTROID_NOTE"]

START_SIGMA_MM = 10.0    # σ at the start when a start transform is given
SIGMA_FRACTION = 0.85    # σ floor / median nearest-neighbour spacing of the fixed points
CHECK_DEG, CHECK_MM = 10.0, 10.0   # perturbation of the start for the agreement check
PRIOR_DEG, PRIOR_MM = 30.0, 30.0   # the start's stated uncertainty
SPREAD_DEG, SPREAD_MM = 5.0, 3.0   # a check run this far from the result disagrees with it
LL_MARGIN = 0.003        # log-likelihood per fixed point within which two fits compete
MIN_INLIERS = 0.8        # smallest fraction of moving points within 3 σ of a fixed point
AGREE_DEG, AGREE_MM = 2.0, 2.0     # a check run this close to the result at σ's floor stops
CHECK_COARSE = (400, 200)          # the coarse stage's subsets in a check run (sparse engine)
ENGINES = PARTIAL_ENGINES  # auto, sparse, dense (the parsers read them from fusion.choices)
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


def check_engine(engine: str) -> str:
    """``engine`` if it names one of :data:`ENGINES`, else a ValueError saying which they are."""
    if engine not in ENGINES:
        raise ValueError(f"engine: expected one of {', '.join(ENGINES)}, got {engine!r}")
    return engine


def resolve_engine(engine: str, device) -> str:
    """The engine that runs: ``"auto"`` is the sparse EM on the CPU, the dense one on a GPU."""
    if check_engine(engine) == "auto":
        return "sparse" if select_device(device).type == "cpu" else "dense"
    return engine


def _check_run(xs, ys, init, result, y, *, w, floor, start_sigma, max_iterations, threads,
               device, rng, engine) -> tuple[np.ndarray, int, bool]:
    """One check run on the subsets: its transform, iterations, whether it stopped early.

    The sparse run stops once it is at σ's floor within :data:`AGREE_DEG` /
    :data:`AGREE_MM` of the result: converging to it, the rest of the run
    changes neither its spread nor (the result being the optimum on all the
    points) its log-likelihood gain.
    """
    if engine == "dense":
        r = rigid_cpd(xs, ys, w=w, init=init, sigma2=start_sigma**2, min_sigma=floor,
                      max_iterations=max_iterations, tolerance=1e-6, threads=threads,
                      device=device, seed=rng)
        return r.fixed_from_moving, r.iterations, False

    def agrees(m, sigma2):
        if sigma2 > floor**2 * (1.0 + 1e-9):
            return False
        rot, mm = _difference(m, result, y)
        return rot <= AGREE_DEG and mm <= AGREE_MM

    run = sparse_rigid_cpd(xs, ys, init, w=w, sigma2=start_sigma**2, min_sigma=floor,
                           max_iterations=max_iterations, tolerance=1e-6,
                           coarse_points=CHECK_COARSE, threads=threads, stop=agrees)
    return run.fixed_from_moving, run.iterations, run.stopped


def _scorer(x, y, sigma2: float, w: float, engine: str):
    """Log-likelihood per fixed point of a transform, on all the points at ``sigma2``."""
    if engine == "dense":
        return lambda m: cpd_log_likelihood(x, y, m, sigma2, w) / len(x)
    em = SparseEM(x, y, w)
    return lambda m: em.log_likelihood(m, sigma2) / len(x)


def assess(fixed, moving, fixed_from_moving, start, *, sigma2: float, w: float = 0.1,
           min_sigma: float | None = None, start_sigma: float = START_SIGMA_MM,
           checks: int = 4, check_deg: float = CHECK_DEG, check_mm: float = CHECK_MM,
           check_points: tuple[int, int] = (1000, 500), prior_deg: float = PRIOR_DEG,
           prior_mm: float = PRIOR_MM, max_iterations: int = 150, threads: int | None = None,
           device="auto", engine: str = "auto",
           seed: int | np.random.Generator = 0) -> Confidence:
    """How far to trust ``fixed_from_moving`` (a registration of ``moving`` onto ``fixed``).

    ``start`` is the transform the registration started from; ``sigma2`` its
    final variance (sets the inlier distance, 3 σ). The check runs use the
    settings of :func:`register_partial` on ``check_points`` random
    (fixed, moving) subsets, with its ``engine``.
    """
    t0 = time.perf_counter()
    x = check_point_configuration(fixed, "fixed points")
    y = check_point_configuration(moving, "moving points")
    result = tf.as_transform(fixed_from_moving, "fixed_from_moving")
    start = tf.as_transform(start, "start")
    if not (isinstance(checks, int) and checks >= 0):
        raise ValueError(f"checks: expected a non-negative integer, got {checks!r}")
    engine = resolve_engine(engine, device)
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
    score = _scorer(x, y, s2, w, engine)
    own = score(result) if checks else 0.0
    for i in range(checks):
        init = _perturbed(start, y, i, check_deg, check_mm)
        m, its, stopped = _check_run(xs, ys, init, result, y, w=w, floor=floor,
                                     start_sigma=start_sigma, max_iterations=max_iterations,
                                     threads=threads, device=device, rng=rng, engine=engine)
        rot, mm = _difference(m, result, y)
        # Scored on all the points at the result's σ²: a check run stuck in a worse fit (the
        # subsets hold less to go by) does not count against the result.
        gain = score(m) - own
        runs.append({"rotation_deg": rot, "rms_mm": mm, "iterations": its,
                     "stopped_agreeing": stopped, "log_likelihood_gain": gain})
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


def _sparse_result(x, y, start, *, w, start_sigma, floor, sigma_fraction, max_iterations,
                   tolerance, threads, callback) -> CPDResult:
    """The EM of :func:`register_partial` by :func:`fusion.cpd.sparse.sparse_rigid_cpd`."""
    t0 = time.perf_counter()
    run = sparse_rigid_cpd(x, y, start, w=w, sigma2=start_sigma**2, min_sigma=floor,
                           max_iterations=max_iterations, tolerance=tolerance,
                           sigma_fraction=sigma_fraction, threads=threads, callback=callback)
    return CPDResult(
        fixed_from_moving=run.fixed_from_moving, scale=1.0, sigma2=run.sigma2,
        iterations=run.iterations, seconds=time.perf_counter() - t0, method="partial",
        converged=run.converged, log_likelihood=run.log_likelihood,
        objective=-run.log_likelihood, w=float(w), n_fixed=len(x), n_moving=len(y),
        device="cpu", dtype="float64", start="init", stages=run.stages)


def register_partial(fixed, moving, init=None, *, w: float = 0.1,
                     start_sigma: float = START_SIGMA_MM, min_sigma: float | None = None,
                     min_sigma_fraction: float = SIGMA_FRACTION, max_iterations: int = 300,
                     tolerance: float = 1e-8, checks: int = 4, engine: str = "auto",
                     device="auto", dtype=None, threads: int | None = None, callback=None,
                     starts="robust", seed: int | np.random.Generator = 0,
                     **cpd_options) -> CPDResult:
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

    ``engine``: ``"sparse"`` (:mod:`fusion.cpd.sparse`: coarse on stratified
    subsets, then the truncated E-step on all the points, accelerated),
    ``"dense"`` (:func:`fusion.cpd.rigid_cpd` on all the points, on
    ``device``, in ``dtype``) or ``"auto"`` (sparse on the CPU, dense on a
    GPU). ``cpd_options`` go to :func:`fusion.cpd.rigid_cpd` (the dense
    engine and the multi-start).
    """
    t0 = time.perf_counter()
    x = check_point_configuration(fixed, "fixed points")
    y = check_point_configuration(moving, "moving points")
    if not (isinstance(start_sigma, int | float) and start_sigma > 0
            and math.isfinite(start_sigma)):
        raise ValueError(f"start_sigma: expected a positive number (mm), got {start_sigma!r}")
    engine = resolve_engine(engine, device)
    if engine == "sparse" and init is not None and (cpd_options or dtype is not None):
        raise ValueError(f"{', '.join([*cpd_options, *(['dtype'] if dtype else [])])}: "
                         f"options of the dense engine; with engine='sparse' they do nothing")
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
    if engine == "sparse":
        result = _sparse_result(x, y, start, w=w, start_sigma=start_sigma, floor=floor,
                                sigma_fraction=min_sigma_fraction,
                                max_iterations=max_iterations, tolerance=tolerance,
                                threads=threads, callback=callback)
    else:
        result = rigid_cpd(x, y, w=w, init=start, sigma2=start_sigma**2, min_sigma=floor,
                           max_iterations=max_iterations, tolerance=tolerance, device=device,
                           dtype=dtype, threads=threads, callback=callback, seed=rng,
                           **cpd_options)
    conf = assess(x, y, result.fixed_from_moving, start, sigma2=result.sigma2, w=w,
                  min_sigma=floor, start_sigma=start_sigma, checks=checks, threads=threads,
                  device=device, engine=engine, seed=rng)
    conf.note = note
    result.method = "partial"
    result.start = start_name
    result.confidence = conf.to_dict()
    result.seconds = time.perf_counter() - t0
    return result
