"""The EM engine of rigid Coherent Point Drift in torch: chunked, exact, on the CPU or a GPU.

Seed 003 (§IV-B, Fig. 6) aligns the vessel-surface points of the 3D US and
the CT with rigid CPD: A. Myronenko, X. Song, "Point set registration:
coherent point drift", IEEE TPAMI 32(12), 2010, doi:10.1109/TPAMI.2010.46.
The moving points ``Y`` (M) are the centroids of a Gaussian mixture with a
common variance σ² plus a uniform outlier term of weight ``w``; the fixed
points ``X`` (N) are its data. EM alternates (Fig. 2 of the paper, rigid case)

- E-step: ``P_mn = k_mn / (Σ_j k_jn + c)``, ``k_mn = exp(−|x_n − T y_m|² / 2σ²)``,
  ``c = (2πσ²)^{D/2} · w/(1−w) · M/N``;
- M-step: ``A = X̂ᵀ Pᵀ Ŷ = U S Vᵀ``, ``R = U diag(1, 1, det UVᵀ) Vᵀ``,
  ``s = tr(AᵀR) / tr(Ŷᵀ d(P1) Ŷ)`` (or 1), ``t = μx − s R μy`` and
  ``σ² = (tr(X̂ᵀ d(Pᵀ1) X̂) − 2 s tr(AᵀR) + s² tr(Ŷᵀ d(P1) Ŷ)) / (N_P D)``.

The σ² update above is the exact maximiser for any fixed ``s``; the paper's
(and pycpd's, probreg's) ``(tr(X̂ᵀd(Pᵀ1)X̂) − s tr(AᵀR)) / (N_P D)`` equals
it only when ``s`` is the optimal scale, so with the scale held at 1 they
no longer maximise the likelihood. With the exact update every iteration
increases the log-likelihood ``L = Σ_n log p(x_n)``, and the loop stops when
its relative change falls below ``tolerance`` (relative to ``max(|L|, N)``).

Why hand-written: pycpd builds the full M×N matrix (and an M×N×3 one),
which at 50 000 points is 60 GB; probreg approximates with a Gauss
transform. Here the E-step runs over row chunks sized to
``memory_budget_mb``, so nothing larger than the budget is ever allocated,
and — when ``w > 0`` and σ has shrunk — over spatial blocks (Morton-ordered,
bounding spheres) skipping block pairs whose every kernel value is below
``δ·c/M`` with ``δ = 1e-12``: each skipped column sum changes its
denominator by at most a relative ``δ``, so the result equals the dense one
to that precision. ``device="auto"`` takes CUDA when torch has it.
"""

from __future__ import annotations

import contextlib
import math
import os
from dataclasses import dataclass

import numpy as np
import torch

from calib import transforms as tf

__all__ = ["CPDProgress", "select_device", "default_threads"]

_DELTA = 1e-12        # bound on the relative change of any E-step denominator from truncation
_SMALL_PAIRS = 2_000_000   # below this many pairs one CPU thread is faster
# Exponents are clamped here first: exp of a large negative argument takes a slow path
# in the vector math library (ten times slower), and exp(-700) ≈ 1e-304 is still zero
# next to any denominator that matters.
_EXP_FLOOR = -700.0
_CPU_CHUNK_BYTES = 2 << 20  # kernel chunk per CPU thread (about one core's L2 cache)
_SPARSE_FRACTION = 0.5      # block-pair density below which the truncated E-step pays
W_RANGE = (0.01, 0.95)      # bounds of an estimated outlier weight


@dataclass
class CPDProgress:
    """What the progress callback receives after each EM iteration."""

    stage: str
    iteration: int
    sigma2: float
    objective: float          # negative log-likelihood before this iteration's M-step
    relative_change: float
    fixed_from_moving: np.ndarray


def default_threads() -> int:
    """Torch's thread count, cut to one when the CPUs are already busy.

    On a machine whose load average is at least its number of cores, a thread
    pool spends its time waiting for descheduled threads at every operation
    (measured here: ten times slower than one thread).
    """
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    try:
        busy = os.getloadavg()[0] >= (cores or 1)
    except OSError:
        busy = False
    return 1 if busy else max(min(torch.get_num_threads(), cores or 1), 1)


@contextlib.contextmanager
def _compute_settings(pairs: int, device: torch.device, threads: int | None):
    """CPU threads for one EM run, restored afterwards.

    Small kernels get one thread: waking a thread pool for a few hundred
    thousand pairs costs more than the work.
    """
    before = torch.get_num_threads()
    want = threads if threads is not None else (1 if pairs < _SMALL_PAIRS
                                                else default_threads())
    if device.type == "cpu" and want != before:
        torch.set_num_threads(int(want))
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def select_device(device: str | torch.device = "auto") -> torch.device:
    """``"auto"`` → CUDA if torch has it, else the CPU; otherwise the named device, checked."""
    if isinstance(device, torch.device):
        return device
    name = str(device).lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device: {device!r} requested but torch has no CUDA device here")
    try:
        return torch.device(name)
    except RuntimeError:
        raise ValueError(f"device: unknown device {device!r} (expected auto, cpu or cuda)"
                         ) from None


# ------------------------------------------------------------------------------ E/M steps


def _morton_order(points: np.ndarray) -> np.ndarray:
    """Permutation sorting points along a Z-order curve (10 bits per axis)."""
    lo = points.min(axis=0)
    span = max(float(np.max(points.max(axis=0) - lo)), 1e-12)
    q = np.clip(((points - lo) / span * 1023.0).astype(np.uint64), 0, 1023)

    def spread(v):
        v = (v | (v << np.uint64(16))) & np.uint64(0x030000FF)
        v = (v | (v << np.uint64(8))) & np.uint64(0x0300F00F)
        v = (v | (v << np.uint64(4))) & np.uint64(0x030C30C3)
        v = (v | (v << np.uint64(2))) & np.uint64(0x09249249)
        return v

    code = spread(q[:, 0]) | (spread(q[:, 1]) << np.uint64(1)) | (spread(q[:, 2]) << np.uint64(2))
    return np.argsort(code, kind="stable")


class _Blocks:
    """Contiguous blocks of Morton-sorted points with bounding spheres (in the points' frame)."""

    def __init__(self, pts: torch.Tensor, size: int):
        n = pts.shape[0]
        self.starts = list(range(0, n, size))
        self.ends = [min(s + size, n) for s in self.starts]
        centres, radii = [], []
        for s, e in zip(self.starts, self.ends, strict=True):
            c = pts[s:e].mean(dim=0)
            centres.append(c)
            radii.append(torch.linalg.norm(pts[s:e] - c, dim=1).max())
        self.centres = torch.stack(centres)
        self.radii = torch.stack(radii)


class _Engine:
    """Rigid CPD EM on one pair of (centred) point sets, as torch tensors."""

    def __init__(self, fixed: np.ndarray, moving: np.ndarray, w: float, device: torch.device,
                 dtype: torch.dtype, budget_bytes: int, truncate: bool,
                 block_size: int | None = None):
        self.device, self.dtype = device, dtype
        self.w = float(w)
        self.budget = int(budget_bytes)
        self.truncate = bool(truncate) and self.w > 0
        fo = _morton_order(fixed)
        mo = _morton_order(moving)
        self.x = torch.as_tensor(fixed[fo], dtype=dtype, device=device)
        self.y = torch.as_tensor(moving[mo], dtype=dtype, device=device)
        self.n, self.m = self.x.shape[0], self.y.shape[0]
        xx = (self.x * self.x).sum(dim=1, keepdim=True)
        self.x_aug = torch.cat([self.x, xx, torch.ones_like(xx)], dim=1)  # (N, 5)
        self.x_stats = torch.cat([self.x, xx], dim=1)  # (N, 4): x and |x|^2
        self.yy = (self.y * self.y).sum(dim=1)
        if self.truncate:
            # Small fixed blocks prune well (each keeps the moving points within reach of its
            # bounding sphere); too many cost Python overhead per block. Moving blocks only
            # serve the quick density estimate that picks the dense or the truncated pass.
            self.fixed_blocks = _Blocks(self.x, block_size or int(np.clip(self.n // 256, 32, 128)))
            self.moving_blocks = _Blocks(self.y, int(np.clip(self.m // 64, 32, 256)))
        self.dense_steps = 0
        self.block_steps = 0
        self._buf: torch.Tensor | None = None

    def _buffer(self, rows: int, columns: int) -> torch.Tensor:
        """A (rows, columns) view of the one kernel buffer, grown on demand."""
        need = rows * columns
        if self._buf is None or self._buf.numel() < need:
            self._buf = torch.empty(need, dtype=self.dtype, device=self.device)
        return self._buf[:need].view(rows, columns)

    def _rows_per_chunk(self, columns: int) -> int:
        # Chunks of a few MB stay in the cores' caches between the passes over the kernel
        # (exp, row sums, product), which is several times faster than one big block; the
        # memory budget caps them on the GPU and for very wide problems.
        item = torch.finfo(self.dtype).bits // 8
        target = self.budget if self.device.type != "cpu" else min(
            self.budget, _CPU_CHUNK_BYTES * max(torch.get_num_threads(), 1))
        return max(int(target // (item * max(columns, 1))), 1)

    def _kernel_pass(self, rows: slice, cols: torch.Tensor | None,
                     y_aug: torch.Tensor, c: float, acc: dict) -> None:
        """Accumulate E-step sums for fixed ``rows`` against moving ``cols`` (all if None)."""
        x_aug = self.x_aug[rows]
        x_stats = self.x_stats[rows]
        ya = y_aug if cols is None else y_aug.index_select(0, cols)
        step = self._rows_per_chunk(ya.shape[0])
        for r0 in range(0, x_aug.shape[0], step):
            xa = x_aug[r0:r0 + step]
            k = torch.mm(xa, ya.T, out=self._buffer(xa.shape[0], ya.shape[0]))  # −|x−Ty|²/2σ²
            k.clamp_(min=_EXP_FLOOR).exp_()
            ksum = k.sum(dim=1)
            den = ksum + c
            if c <= 0:
                den.clamp_(min=torch.finfo(self.dtype).tiny)
            a = 1.0 / den
            xs = x_stats[r0:r0 + step]
            weights = torch.cat([a[:, None], xs[:, :3] * a[:, None]], dim=1)  # (n, 4)
            contrib = torch.mm(k.T, weights)  # (m, 4): P1 and P·X
            if cols is None:
                acc["m4"] += contrib
            else:
                acc["m4"].index_add_(0, cols, contrib)
            pt1 = ksum * a
            acc["x4"] += pt1 @ xs
            acc["loglik"] += torch.log(den).sum()

    def e_step(self, r: np.ndarray, t: np.ndarray, s: float, sigma2: float) -> dict:
        rt = torch.as_tensor(r, dtype=self.dtype, device=self.device)
        tt = torch.as_tensor(t, dtype=self.dtype, device=self.device)
        ty = s * self.y @ rt.T + tt
        scale = -0.5 / sigma2
        y_aug = torch.cat([-2.0 * ty, torch.ones_like(ty[:, :1]),
                           (ty * ty).sum(dim=1, keepdim=True)], dim=1) * scale
        d = 3
        c = (2.0 * math.pi * sigma2) ** (d / 2) * self.w / (1.0 - self.w) * self.m / self.n
        acc = {"m4": torch.zeros((self.m, 4), dtype=self.dtype, device=self.device),
               "x4": torch.zeros(4, dtype=self.dtype, device=self.device),
               "loglik": torch.zeros((), dtype=self.dtype, device=self.device)}
        sparse = False
        if self.truncate and c > 0:
            tau = math.log(self.m / (_DELTA * c)) if self.m > _DELTA * c else 0.0
            cut = math.sqrt(2.0 * sigma2 * max(tau, 0.0))
            fb, mb = self.fixed_blocks, self.moving_blocks
            centres = s * mb.centres @ rt.T + tt
            gap = torch.cdist(fb.centres, centres) - fb.radii[:, None] - s * mb.radii[None, :]
            sparse = float((gap < cut).float().mean()) < _SPARSE_FRACTION
        if not sparse:
            self.dense_steps += 1
            self._kernel_pass(slice(None), None, y_aug, c, acc)
        else:
            self.block_steps += 1
            far = 0
            item = torch.finfo(self.dtype).bits // 8
            group = int(np.clip(self.budget // (item * self.m), 1, 64))  # blocks per distance pass
            for b0 in range(0, len(fb.starts), group):
                b1 = min(b0 + group, len(fb.starts))
                reach = (fb.radii[b0:b1] + cut) ** 2
                d2 = torch.cdist(fb.centres[b0:b1], ty).square_()  # (blocks, M)
                within = d2 < reach[:, None]
                for j, b in enumerate(range(b0, b1)):
                    cols = within[j].nonzero().flatten()
                    if cols.numel() == 0:  # every kernel value negligible: P = 0, den = c
                        far += fb.ends[b] - fb.starts[b]
                        continue
                    self._kernel_pass(slice(fb.starts[b], fb.ends[b]), cols, y_aug, c, acc)
            acc["loglik"] += far * math.log(c)
        acc["c"] = c
        return acc

    def m_step(self, acc: dict, s: float, scale: bool):
        m4 = acc["m4"]
        p1, px = m4[:, 0], m4[:, 1:]
        n_p = float(p1.sum())
        if not n_p > 1e-12:
            raise ValueError("points: no correspondences left (every fixed point is an outlier "
                             "to the mixture); the sets do not overlap, try another start or a "
                             "smaller w")
        mu_x = (acc["x4"][:3] / n_p)
        mu_y = (p1 @ self.y) / n_p
        a = px.T @ self.y - n_p * torch.outer(mu_x, mu_y)
        ypy = float(p1 @ self.yy) - n_p * float(mu_y @ mu_y)
        xpx = float(acc["x4"][3]) - n_p * float(mu_x @ mu_x)
        a_np = a.detach().cpu().numpy().astype(np.float64)
        u, sv, vt = np.linalg.svd(a_np)
        dfix = np.array([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
        r = u @ np.diag(dfix) @ vt
        tr_ar = float(np.sum(sv * dfix))
        if scale:
            s = tr_ar / ypy if ypy > 0 else s
        mu_x_np = mu_x.detach().cpu().numpy().astype(np.float64)
        mu_y_np = mu_y.detach().cpu().numpy().astype(np.float64)
        t = mu_x_np - s * r @ mu_y_np
        sigma2 = (xpx - 2.0 * s * tr_ar + s * s * ypy) / (n_p * 3.0)
        return r, t, float(s), float(sigma2)

    def log_likelihood(self, acc: dict, sigma2: float) -> float:
        """Σ_n log p(x_n), p = w/N + (1−w)/M Σ_m N(x_n; T y_m, σ²I)."""
        return (float(acc["loglik"]) + self.n * math.log((1.0 - self.w) / self.m)
                - self.n * 1.5 * math.log(2.0 * math.pi * sigma2))

    def initial_sigma2(self, r, t, s) -> float:
        """Mean squared distance over all pairs, in closed form (no N×M matrix)."""
        rt = torch.as_tensor(r, dtype=self.dtype, device=self.device)
        tt = torch.as_tensor(t, dtype=self.dtype, device=self.device)
        ty = s * self.y @ rt.T + tt
        sx, sy = self.x.sum(dim=0), ty.sum(dim=0)
        total = (self.m * float((self.x * self.x).sum()) + self.n * float((ty * ty).sum())
                 - 2.0 * float(sx @ sy))
        return total / (3.0 * self.m * self.n)

    def run(self, r, t, s, sigma2, scale, max_iterations, tolerance, callback, stage,
            sigma2_floor: float = 0.0, estimate_w: bool = False):
        """EM from (r, t, s, σ²); with ``estimate_w`` the outlier weight is an EM parameter too.

        Its M-step is ``w = 1 − N_P / N`` (the posterior mass of the outlier
        class), kept in [:data:`W_RANGE`]; like the other updates it cannot
        lower the likelihood.
        """
        prev = None
        converged = False
        tiny = 1e-12 * max(float((self.x - self.x.mean(0)).pow(2).sum(1).max()), 1e-12)
        floor = max(tiny, sigma2_floor)
        its = 0
        ll = -math.inf
        for its in range(max_iterations + 1):
            acc = self.e_step(r, t, s, sigma2)
            ll = self.log_likelihood(acc, sigma2)
            change = math.inf if prev is None else abs(ll - prev) / max(abs(ll), self.n)
            if callback is not None and its > 0:
                callback(CPDProgress(stage, its, sigma2, -ll, change,
                                     tf.make_transform(s * r, t)))
            if change <= tolerance or sigma2 <= tiny:
                converged = True
                break
            if its == max_iterations:
                break
            prev = ll
            r, t, s, sigma2 = self.m_step(acc, s, scale)
            sigma2 = max(sigma2, floor)
            if estimate_w:
                n_p = float(acc["m4"][:, 0].sum())
                self.w = min(max(1.0 - n_p / self.n, W_RANGE[0]), W_RANGE[1])
        return r, t, s, sigma2, its, ll, converged
