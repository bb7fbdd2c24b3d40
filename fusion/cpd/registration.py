"""Rigid CPD registration: the driver of :func:`rigid_cpd` (seed 003 §IV-B).

Both point sets are centred for conditioning; several starts
(:mod:`fusion.cpd.starts`) are compared on small random subsets, and the
winner is refined on the full sets, large problems first on random subsets
(coarse to fine), by the torch EM engine (:mod:`fusion.cpd.engine`) or by
pycpd (:mod:`fusion.cpd.pycpd_adapter`). :func:`cpd_log_likelihood` scores a
transform under the mixture.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from calib import transforms as tf
from calib.registration import check_point_configuration
from fusion.cpd.engine import _SMALL_PAIRS, CPDProgress, _compute_settings, _Engine, select_device
from fusion.cpd.pycpd_adapter import _run_pycpd
from fusion.cpd.starts import initial_starts

__all__ = ["CPDResult", "rigid_cpd", "cpd_log_likelihood"]


@dataclass
class CPDResult:
    """A rigid (or similarity) CPD registration.

    ``fixed_from_moving`` maps the moving points onto the fixed ones, with
    ``scale`` folded into its 3×3 block (1 unless ``scale=True``).
    ``log_likelihood`` is that of the fixed points under the final mixture;
    ``objective`` is its negative. ``start`` names the start that won and
    ``starts`` lists every start tried with its log-likelihood on the
    subsets; ``stages`` the EM runs (subset sizes, iterations, seconds);
    ``confidence`` whether to trust it (:func:`fusion.cpd.partial.assess`).
    """

    fixed_from_moving: np.ndarray
    scale: float
    sigma2: float
    iterations: int
    seconds: float
    method: str
    converged: bool
    log_likelihood: float
    objective: float
    w: float
    n_fixed: int
    n_moving: int
    device: str
    dtype: str
    start: str
    starts: list[dict] = field(default_factory=list)
    stages: list[dict] = field(default_factory=list)
    confidence: dict | None = None  # from fusion.cpd.partial.assess (method "partial")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["fixed_from_moving"] = self.fixed_from_moving.tolist()
        return d


def _check_inputs(fixed, moving, w, max_iterations, tolerance, sigma2, memory_budget_mb):
    x = check_point_configuration(fixed, "fixed points")
    y = check_point_configuration(moving, "moving points")
    if not (isinstance(w, int | float) and 0.0 <= w < 1.0):
        raise ValueError(f"w: outlier weight must be in [0, 1), got {w!r}")
    if not (isinstance(max_iterations, int | np.integer) and max_iterations >= 1):
        raise ValueError(f"max_iterations: expected a positive integer, got {max_iterations!r}")
    if not (isinstance(tolerance, int | float) and tolerance >= 0 and math.isfinite(tolerance)):
        raise ValueError(f"tolerance: expected a non-negative number, got {tolerance!r}")
    if sigma2 is not None and not (sigma2 > 0 and math.isfinite(sigma2)):
        raise ValueError(f"sigma2: expected a positive number (mm²), got {sigma2!r}")
    if not (isinstance(memory_budget_mb, int | float) and memory_budget_mb > 0
            and math.isfinite(memory_budget_mb)):
        raise ValueError(f"memory_budget_mb: expected a positive number, got {memory_budget_mb!r}")
    return x, y


def _spacing(points: np.ndarray) -> float:
    """Median distance from a point to its nearest neighbour in the same set."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(points).query(points, k=2)
    return float(np.median(d[:, 1]))


def _subset(points: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    if len(points) <= count:
        return points
    return points[np.sort(rng.choice(len(points), count, replace=False))]


def _split(transform: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    m = tf.as_transform(transform, "init")
    det = float(np.linalg.det(m[:3, :3]))
    if det <= 0:
        raise ValueError("init: the 3x3 block must be a rotation (times a positive scale)")
    s = det ** (1.0 / 3.0)
    r = m[:3, :3] / s
    if np.max(np.abs(r.T @ r - np.eye(3))) > 1e-4:
        raise ValueError("init: not a rotation times an isotropic scale")
    return tf.orthonormalize(r), m[:3, 3].copy(), s


def cpd_log_likelihood(fixed, moving, fixed_from_moving, sigma2: float, w: float = 0.1,
                       memory_budget_mb: float = 256.0) -> float:
    """Log-likelihood ``Σ_n log p(x_n)`` of the fixed points under the CPD mixture (chunked)."""
    x, y = _check_inputs(fixed, moving, w, 1, 0.0, sigma2, memory_budget_mb)
    r, t, s = _split(fixed_from_moving)
    eng = _Engine(x, y, w, torch.device("cpu"), torch.float64,
                  int(memory_budget_mb * 2**20), truncate=False)
    return eng.log_likelihood(eng.e_step(r, t, s, sigma2), sigma2)


def rigid_cpd(fixed, moving, *, scale: bool = False, w: float = 0.1, method: str = "torch",
              init=None, starts: str | Sequence = "auto", max_iterations: int = 200,
              tolerance: float = 1e-8, sigma2: float | None = None, device="auto",
              dtype: torch.dtype | None = None, memory_budget_mb: float = 256.0,
              truncate: bool = True, min_sigma: float | None = None,
              min_sigma_fraction: float = 0.25, start_points: int = 400,
              level_points: int = 5000, threads: int | None = None,
              callback: Callable[[CPDProgress], None] | None = None,
              seed: int | np.random.Generator = 0, estimate_w: bool = False) -> CPDResult:
    """Register ``moving`` (M, 3) onto ``fixed`` (N, 3) by rigid CPD; returns ``fixed_from_moving``.

    Parameters
    ----------
    scale : also estimate an isotropic scale.
    w : outlier weight in [0, 1).
    method : ``"torch"`` (this module) or ``"pycpd"`` (the reference).
    init : a start transform ``fixed_from_moving``; with it, ``starts="auto"``
        runs that start only.
    starts : ``"auto"`` (``init`` if given, else ``"robust"``), ``"centroid"``,
        ``"axes"``, ``"robust"`` (see :func:`initial_starts`) or a list of 4×4.
    max_iterations, tolerance : EM stops after this many iterations or when
        the relative change of the log-likelihood is at most ``tolerance``.
    sigma2 : initial variance (mm²); default the mean squared pair distance.
    device, dtype : torch device (``"auto"``: CUDA if available) and dtype
        (default float64).
    memory_budget_mb : the largest kernel block the E-step allocates.
    truncate : skip block pairs too far apart to matter (needs ``w > 0``).
    min_sigma : lower bound on σ (mm); default ``min_sigma_fraction`` times the
        median nearest-neighbour spacing of the fixed points (of each subset).
        A Gaussian mixture with an outlier term has degenerate maxima where σ
        → 0 on a few coincident pairs; a σ below the sampling spacing carries
        no information, so the bound costs nothing and removes them.
        ``min_sigma=0`` lifts it (e.g. for noise-free copies).
    start_points : subset size on which the starts are compared.
    level_points : problems with more than ``level_points²`` pairs are first
        registered on subsets of this size (coarse to fine).
    threads : CPU threads for torch (default: one for small problems, else
        :func:`default_threads`); restored afterwards.
    callback : called with a :class:`CPDProgress` after every iteration.
    seed : for the random subsets.
    """
    t0 = time.perf_counter()
    x, y = _check_inputs(fixed, moving, w, max_iterations, tolerance, sigma2, memory_budget_mb)
    if method not in ("torch", "pycpd"):
        raise ValueError(f"method: expected 'torch' or 'pycpd', got {method!r}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    dev = select_device(device)
    dt = torch.float64 if dtype is None else dtype
    if dt not in (torch.float32, torch.float64):
        raise ValueError(f"dtype: expected torch.float32 or torch.float64, got {dt}")
    budget = int(memory_budget_mb * 2**20)

    # Everything runs on centred copies, for conditioning; transforms map back at the end.
    cx, cy = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - cx, y - cy
    to_c = tf.make_transform(translation=-cx)
    from_c = tf.make_transform(translation=cy)

    if isinstance(starts, str):
        kind = starts
        if kind == "auto":
            kind = "given" if init is not None else "robust"
        if kind == "given":
            if init is None:
                raise ValueError("starts: 'given' needs init")
            candidates = [("init", tf.as_transform(init, "init"))]
        else:
            candidates = initial_starts(x, y, kind)
            if init is not None:
                candidates.insert(0, ("init", tf.as_transform(init, "init")))
    else:
        candidates = [(f"start{i}", tf.as_transform(m, f"starts[{i}]"))
                      for i, m in enumerate(starts)]
        if not candidates:
            raise ValueError("starts: the list of start transforms is empty")
    # Starts in the centred frames.
    centred = [(name, to_c @ m @ from_c) for name, m in candidates]

    cache: dict = {}
    w_final = [float(w)]

    def prepared(a, b):
        """The engine and σ² floor of one pair of sets, built once (the starts share theirs)."""
        key = (id(a), id(b))
        if key not in cache:
            floor = (min_sigma_fraction * _spacing(a)) ** 2 if min_sigma is None \
                else min_sigma**2
            # Small problems: the dense pass is cheaper than the block bookkeeping.
            cut = truncate and len(a) * len(b) >= _SMALL_PAIRS
            cache.clear()
            cache[key] = (_Engine(a, b, w, dev, dt, budget, cut), floor)
        return cache[key]

    def run_one(a, b, m, s2, its, tol, stage):
        r, t, s = _split(m)
        eng, floor = prepared(a, b)
        if method == "pycpd":
            total, s_out, s2_out, n_it, conv = _run_pycpd(
                a, b, m, scale, w, s2, its, tol * max(len(a), 1), callback,
                sigma2_floor=floor)
            r2, t2, s_out = _split(total)
            ll = eng.log_likelihood(eng.e_step(r2, t2, s_out, s2_out), s2_out)
            return r2, t2, s_out, s2_out, n_it, ll, conv
        with _compute_settings(len(a) * len(b), dev, threads):
            s2 = eng.initial_sigma2(r, t, s) if s2 is None else s2
            eng.w = w  # an estimated weight restarts from the given one on every run
            out = eng.run(r, t, s, max(s2, floor), scale, its, tol, callback, stage, floor,
                          estimate_w=estimate_w)
            w_final[0] = eng.w
            return out

    stages: list[dict] = []
    start_rows: list[dict] = []
    if len(centred) > 1:
        xs, ys = _subset(xc, start_points, rng), _subset(yc, start_points, rng)
        best = None
        for name, m in centred:
            ts = time.perf_counter()
            r, t, s, s2, its, ll, _ = run_one(xs, ys, m, None, min(max_iterations, 60), 1e-6,
                                              f"start {name}")
            start_rows.append({"name": name, "log_likelihood": ll, "iterations": its,
                               "sigma2": s2, "seconds": time.perf_counter() - ts})
            if best is None or ll > best[0]:
                best = (ll, name, tf.make_transform(s * r, t), s2)
        stages.append({"stage": "starts", "n_fixed": len(xs), "n_moving": len(ys),
                       "starts": len(centred)})
        # The winner's variance, converged on the subsets, is a warm start for the full sets.
        _, winner, current, s2 = best
    else:
        winner, current = centred[0]
        s2 = sigma2

    # Coarse to fine for large problems.
    levels = []
    if method == "torch" and len(xc) * len(yc) > level_points**2:
        levels.append((_subset(xc, level_points, rng), _subset(yc, level_points, rng)))
    levels.append((xc, yc))
    total_its, converged, ll = 0, False, -math.inf
    s_final = 1.0
    for a, b in levels:
        ts = time.perf_counter()
        r, t, s, s2, its, ll, converged = run_one(a, b, current, s2, max_iterations, tolerance,
                                                  f"{len(a)}x{len(b)}")
        current = tf.make_transform(s * r, t)
        s_final = s
        stages.append({"stage": f"{len(a)}x{len(b)}", "n_fixed": len(a), "n_moving": len(b),
                       "iterations": its, "sigma2": s2, "converged": converged,
                       "seconds": time.perf_counter() - ts})
        total_its = its
    fixed_from_moving = tf.invert(to_c) @ current @ tf.invert(from_c)
    return CPDResult(
        fixed_from_moving=fixed_from_moving, scale=float(s_final), sigma2=float(s2),
        iterations=int(total_its), seconds=time.perf_counter() - t0, method=method,
        converged=bool(converged), log_likelihood=float(ll), objective=float(-ll),
        w=float(w_final[0]),
        n_fixed=len(x), n_moving=len(y), device=str(dev) if method == "torch" else "cpu",
        dtype=str(dt).replace("torch.", "") if method == "torch" else "float64",
        start=winner, starts=start_rows, stages=stages)
