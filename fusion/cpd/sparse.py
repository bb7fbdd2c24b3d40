"""Rigid CPD for :func:`fusion.cpd.partial.register_partial`: coarse, then a truncated E-step.

The EM is that of :mod:`fusion.cpd.engine` (same mixture, same M-step with
the exact σ² update, scale held at 1), run in two stages measured on
``usnav bench cpd --protocol partial`` (2,500 × 1,200 points, one core):

- **Coarse**, while σ is large: the dense torch E-step on *stratified*
  subsets (every k-th point along the Morton curve, :func:`stratified`, 600
  × 300 by default), until σ falls to ``switch_sigmas`` × the σ floor or to
  the subset's own floor (0.85 × its spacing), whichever is larger. At such
  σ a subset spread evenly over the set describes the same mixture; random
  subsets of the same or twice the size did not (each moved one or two
  abdomen pairs at 30 % overlap into another basin, 20°–30° off).
- **Fine**, on all the points: once σ is small next to the extent of the
  sets nearly every kernel value ``exp(−|x_n − T y_m|² / 2σ²)`` is zero, and
  the dense E-step spends its time on them (15 ms an iteration, most of it
  ``exp``). :class:`SparseEM` keeps CPD's posterior over the pairs within
  ``cut_sigmas`` σ (5: a dropped kernel value is below 4·10⁻⁶, next to an
  outlier constant of order 1), found with
  :meth:`scipy.spatial.cKDTree.sparse_distance_matrix` a little further out
  and reused while the moving points stay within that margin (about 1 ms
  an iteration at σ's floor). The pairs are FilterReg's idea (Gao and
  Tedrake, CVPR 2019) without its approximations of the posterior: with
  this E-step alone, from the start on all the points, the EM ended within
  3·10⁻⁵° of the dense one (18 pairs). While σ still falls towards its floor
  the cut is ``anneal_cut_sigmas`` (3): only the path matters there, and it
  made the runs 30–40 % faster with the same results. On 12,000 × 3,968
  points the run took 0.6 s against the dense engine's 4.6 s (same answer
  to 0.003°), 70 MB more memory.
- **Acceleration** where EM crawls (σ settled at its floor and the rotation
  creeping, at rates up to 0.9 an iteration on the 30 % pairs): SQUAREM
  (Varadhan and Roland, Scand. J. Stat. 35(2), 2008) on the rotation vector
  and translation, a step from two EM steps kept only when the likelihood
  does not fall; the EM stops when the log-likelihood changes by at most
  ``tolerance`` (relatively) between two such cycles.

numpy and scipy, on the CPU; on a GPU ``register_partial`` keeps the dense engine.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from calib import transforms as tf
from fusion.cpd.engine import CPDProgress, _compute_settings, _Engine, _morton_order

__all__ = ["SparseEM", "SparseRun", "sparse_rigid_cpd", "stratified"]

ALPHA_MAX = 8.0  # longest SQUAREM step, in EM steps
SETTLED = 0.01   # σ² changing by less than this (relatively) in an EM step has settled


class SparseEM:
    """Rigid CPD EM of ``moving`` (M, 3) onto ``fixed`` (N, 3) over the pairs within the cut."""

    def __init__(self, fixed: np.ndarray, moving: np.ndarray, w: float, cut_sigmas: float = 5.0,
                 margin: float = 0.2):
        from scipy.spatial import cKDTree

        self.x = np.ascontiguousarray(fixed, float)
        self.xt = np.ascontiguousarray(self.x.T)
        self.y = np.ascontiguousarray(moving, float)
        self.n, self.m = len(self.x), len(self.y)
        self.w = float(w)
        self.cut_sigmas = float(cut_sigmas)
        self.margin = float(margin)
        self.tree = cKDTree(self.x)
        self.xx = np.einsum("ij,ij->i", self.x, self.x)
        self.yy = np.einsum("ij,ij->i", self.y, self.y)
        self.e_steps = 0
        self.rebuilds = 0
        self._pairs = None  # (i, j, mapped moving points, reach) of the candidate pairs

    def outlier_constant(self, sigma2: float) -> float:
        return (2.0 * math.pi * sigma2) ** 1.5 * self.w / (1.0 - self.w) * self.m / self.n

    def _candidates(self, ty: np.ndarray, cut: float) -> tuple:
        """Pairs within ``cut`` of each other, found among those of the last neighbour search.

        The search reaches ``margin`` times the cut further; while no mapped moving point
        has moved that far since, every pair now within the cut is among its pairs (searched
        again when the cut has shrunk to less than 1 / (1 + 2 ``margin``) of the reach).
        Returns the fixed and moving indices of the pairs and the fixed points' coordinates.
        """
        from scipy.spatial import cKDTree

        if self._pairs is not None:
            ref, reach = self._pairs[-2:]
            moved = float(np.sqrt(np.max(np.einsum("ij,ij->i", ty - ref, ty - ref))))
            if moved + cut <= reach <= cut * (1.0 + 2.0 * self.margin):
                return self._pairs[:3]
        reach = cut * (1.0 + self.margin)
        found = self.tree.sparse_distance_matrix(cKDTree(ty), reach, output_type="ndarray")
        self.rebuilds += 1
        i, j = found["i"].astype(np.intp), found["j"].astype(np.intp)
        # Coordinate by coordinate: gathers of 1-D arrays are several times faster than of rows.
        self._pairs = (i, j, [np.take(self.xt[a], i) for a in range(3)], ty, reach)
        return self._pairs[:3]

    def e_step(self, r: np.ndarray, t: np.ndarray, sigma2: float,
               cut_sigmas: float | None = None) -> dict:
        """Posterior sums over the pairs within the cut, and the log-likelihood."""
        self.e_steps += 1
        tyt = r @ self.y.T + t[:, None]  # (3, M)
        cut = (cut_sigmas or self.cut_sigmas) * math.sqrt(sigma2)
        i, j, xi = self._candidates(tyt.T, cut)
        d2 = np.zeros(len(i))
        for a in range(3):
            da = xi[a] - np.take(tyt[a], j)
            d2 += da * da
        k = np.exp(d2 * (-0.5 / sigma2))
        k[d2 >= cut * cut] = 0.0
        c = self.outlier_constant(sigma2)
        den = np.bincount(i, k, self.n) + c
        p = k / np.take(den, i)
        p1 = np.bincount(j, p, self.m)
        pt1 = np.bincount(i, p, self.n)
        px = np.stack([np.bincount(j, p * xi[a], self.m) for a in range(3)], axis=1)
        loglik = (float(np.log(den).sum()) + self.n * math.log((1.0 - self.w) / self.m)
                  - self.n * 1.5 * math.log(2.0 * math.pi * sigma2))
        return {"p1": p1, "pt1": pt1, "px": px, "loglik": loglik}

    def m_step(self, acc: dict) -> tuple[np.ndarray, np.ndarray, float]:
        """Rotation, translation and σ² maximising the expected log-likelihood (scale 1)."""
        p1, pt1, px = acc["p1"], acc["pt1"], acc["px"]
        n_p = float(p1.sum())
        if not n_p > 1e-12:
            raise ValueError("points: no correspondences left (every fixed point is an outlier "
                             "to the mixture); the sets do not overlap, try another start or a "
                             "smaller w")
        mu_x = pt1 @ self.x / n_p
        mu_y = p1 @ self.y / n_p
        a = px.T @ self.y - n_p * np.outer(mu_x, mu_y)
        u, sv, vt = np.linalg.svd(a)
        dfix = np.array([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
        r = u @ np.diag(dfix) @ vt
        tr_ar = float(np.sum(sv * dfix))
        ypy = float(p1 @ self.yy) - n_p * float(mu_y @ mu_y)
        xpx = float(pt1 @ self.xx) - n_p * float(mu_x @ mu_x)
        return r, mu_x - r @ mu_y, (xpx - 2.0 * tr_ar + ypy) / (3.0 * n_p)

    def log_likelihood(self, fixed_from_moving: np.ndarray, sigma2: float) -> float:
        """Σ_n log p(x_n) under the mixture at ``fixed_from_moving`` (pairs within the cut)."""
        return self.e_step(fixed_from_moving[:3, :3], fixed_from_moving[:3, 3], sigma2)["loglik"]


def stratified(points: np.ndarray, count: int) -> np.ndarray:
    """``count`` of ``points`` spread evenly over them: every k-th along the Morton curve."""
    if len(points) <= count:
        return points
    order = _morton_order(points)
    return points[np.sort(order[np.round(np.linspace(0, len(points) - 1, count)).astype(int)])]


@dataclass
class SparseRun:
    """One run of :func:`sparse_rigid_cpd` (``fixed_from_moving`` maps moving onto fixed)."""

    fixed_from_moving: np.ndarray
    sigma2: float
    iterations: int          # E-steps, coarse and fine
    converged: bool
    log_likelihood: float
    stopped: bool = False    # ended by ``stop``
    stages: list[dict] = field(default_factory=list)


def _coarse(x, y, r, t, sigma2, w, floor2, points, switch_sigmas, fraction, max_iterations,
            threads):
    """Dense EM on stratified subsets while σ is above the switch (see the module docstring)."""
    from fusion.cpd.registration import _spacing

    xs, ys = stratified(x, points[0]), stratified(y, points[1])
    switch2 = max(switch_sigmas**2 * floor2, (fraction * _spacing(xs)) ** 2)
    its = 0
    if sigma2 <= switch2 or len(xs) * len(ys) >= len(x) * len(y):
        return r, t, sigma2, its, len(xs), len(ys)
    eng = _Engine(xs, ys, w, torch.device("cpu"), torch.float64, 64 << 20, truncate=False)
    with _compute_settings(len(xs) * len(ys), torch.device("cpu"), threads):
        while sigma2 > switch2 and its < max_iterations:
            r, t, _, sigma2 = eng.m_step(eng.e_step(r, t, 1.0, sigma2), 1.0, False)
            sigma2 = max(sigma2, floor2)
            its += 1
    return r, t, sigma2, its, len(xs), len(ys)


def _squarem(em: SparseEM, r0, t0, acc0, floor2, radius: float):
    """One SQUAREM cycle from (r0, t0) whose E-step is ``acc0``: the next state, its E-steps."""
    from scipy.spatial.transform import Rotation

    def step(acc):
        r, t, s2 = em.m_step(acc)
        return r, t, max(s2, floor2)

    r1, t1, s1 = step(acc0)
    acc1 = em.e_step(r1, t1, s1)
    r2, t2, s2 = step(acc1)
    # The parameters relative to the start of the cycle, rotation in mm (times the radius).
    th1 = np.r_[Rotation.from_matrix(r1 @ r0.T).as_rotvec() * radius, t1 - t0]
    th2 = np.r_[Rotation.from_matrix(r2 @ r0.T).as_rotvec() * radius, t2 - t0]
    v = th2 - 2.0 * th1
    if not np.linalg.norm(v) > 1e-12 * max(np.linalg.norm(th1), 1e-12):
        return (r2, t2, s2), 2
    alpha = min(max(np.linalg.norm(th1) / np.linalg.norm(v), 1.0), ALPHA_MAX)
    th = 2.0 * alpha * th1 + alpha * alpha * v
    re = Rotation.from_rotvec(th[:3] / radius).as_matrix() @ r0
    acc_e = em.e_step(re, t0 + th[3:], s2)
    if acc_e["loglik"] >= acc1["loglik"]:
        return step(acc_e), 3
    return (r2, t2, s2), 3


def sparse_rigid_cpd(fixed: np.ndarray, moving: np.ndarray, init: np.ndarray, *, w: float,
                     sigma2: float, min_sigma: float, max_iterations: int = 300,
                     tolerance: float = 1e-8, coarse_points: tuple[int, int] = (600, 300),
                     switch_sigmas: float = 2.0, sigma_fraction: float = 0.85,
                     cut_sigmas: float = 5.0, anneal_cut_sigmas: float = 3.0,
                     accelerate: bool = True,
                     threads: int | None = None,
                     callback: Callable[[CPDProgress], None] | None = None,
                     stop: Callable[[np.ndarray, float], bool] | None = None) -> SparseRun:
    """Rigid CPD (scale 1) of ``moving`` (M, 3) onto ``fixed`` (N, 3) from ``init``.

    ``sigma2`` is the start variance, ``min_sigma`` the floor on σ (mm);
    ``max_iterations`` bounds the E-steps of both stages, ``tolerance`` the
    relative change of the log-likelihood at convergence. ``stop(transform,
    σ²)``, asked at the start of every fine cycle, ends the run early. The
    cut is ``anneal_cut_sigmas`` σ until σ has settled (at its floor, or
    changing by less than :data:`SETTLED` an iteration), then ``cut_sigmas``
    σ, with SQUAREM (``accelerate``).
    Transforms are ``fixed_from_moving``; the EM runs on centred copies.
    """
    cx, cy = fixed.mean(axis=0), moving.mean(axis=0)
    x, y = fixed - cx, moving - cy
    centred = tf.make_transform(translation=-cx) @ init @ tf.make_transform(translation=cy)

    def back(r, t):
        return tf.make_transform(translation=cx) @ tf.make_transform(r, t) \
            @ tf.make_transform(translation=-cy)

    r, t = centred[:3, :3].copy(), centred[:3, 3].copy()
    floor2 = float(min_sigma) ** 2
    r, t, s2, coarse_its, nx, ny = _coarse(x, y, r, t, max(sigma2, floor2), w, floor2,
                                           coarse_points, switch_sigmas, sigma_fraction,
                                           max_iterations, threads)
    stages = [{"stage": f"coarse {nx}x{ny}", "iterations": coarse_its, "sigma2": s2}]
    em = SparseEM(x, y, w, cut_sigmas)
    radius = max(float(np.sqrt(np.mean(np.einsum("ij,ij->i", y, y)))), 1e-9)
    its, prev, ll, converged, stopped = coarse_its, None, -math.inf, False, False
    # Settled: σ at its floor or hardly changing. From then on (not undone, or a σ² an M-step
    # puts just above the floor would switch the cut back and forth) the cut is the full one
    # and SQUAREM runs.
    settled = s2 <= floor2 * (1.0 + 1e-9)
    while True:
        acc = em.e_step(r, t, s2, None if settled else anneal_cut_sigmas)
        its += 1
        ll = acc["loglik"]
        change = math.inf if prev is None else abs(ll - prev) / max(abs(ll), em.n)
        if callback is not None:
            callback(CPDProgress("sparse", its, s2, -ll, change, back(r, t)))
        if change <= tolerance:
            converged = True
            break
        if stop is not None and stop(back(r, t), s2):
            stopped = True
            break
        if its >= max_iterations:
            break
        prev = ll
        if accelerate and settled:
            (r, t, s2), n = _squarem(em, r, t, acc, floor2, radius)
            its += n - 1
        else:
            before = s2
            r, t, s2 = em.m_step(acc)
            s2 = max(s2, floor2)
            settled = s2 <= floor2 * (1.0 + 1e-9) or abs(s2 - before) <= SETTLED * before
    stages.append({"stage": f"sparse {em.n}x{em.m}", "iterations": its - coarse_its,
                   "sigma2": s2, "converged": converged, "searches": em.rebuilds})
    return SparseRun(back(r, t), float(s2), its, converged, float(ll), stopped, stages)
