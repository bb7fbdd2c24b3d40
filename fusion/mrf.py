"""2D US – 3D US registration by discrete MRF search (seed 003 §IV-C, Algorithm 1, eq. 5–6).

Lei et al. (seed 003) find the rigid ``us2d_from_us3d`` = ``para = (rx, ry,
rz, tx, ty, tz)`` that aligns the live 2D US image with a slice of the 3D US
volume, on a three-level pyramid (sampling rates 1/4, 1/2, 1). Each iteration
is a pairwise MRF with six nodes (one per parameter); node i has ``k`` labels
spread symmetrically over ``[−ρ_i, ρ_i]`` around its current value, and each
of the 15 edges (i, j) carries the table

    p(v_i, v_j) = SSD(I_2DUS, para_ij[I_3DUS])                       (eq. 5)

of the slice with only v_i and v_j changed. The labelling minimises the sum
over the edges (eq. 6); it is accepted if the true SSD at the new parameters
is lower; ``ρ_i ← ρ_i (1 − λ_i)``; a level stops after ``C`` iterations in a
row without improvement or ``N`` in total.

What differs from the paper, and why:

- **Exact minimisation.** The paper solves eq. 6 with Fast-PD (Komodakis et
  al., CVPR 2007), an approximate primal–dual solver. With six nodes the
  joint label space has only ``k⁶`` labellings (15,625 for k = 5), so
  :func:`minimise_pairwise` enumerates them all (vectorised, one 6-D sum of
  the 15 broadcast tables): it returns the global optimum of the MRF energy,
  not an approximation. Nothing needs hand-writing beyond that sum: no MRF
  library is required for six nodes.
- **Reused slices.** A table entry with a zero label (k odd) is a slice with
  one or no parameter changed, shared by several tables; for k = 5 an
  iteration has 1 + 6·4 + 15·4² = 265 distinct slices, not 15·25 = 375
  (:func:`distinct_slices`). The all-zero slice is the current parameters,
  whose SSD is already known, and the accepted labelling's SSD is looked up
  when it changes at most two parameters.
- **SSD as a mean.** Pixels that fall outside the volume or outside the fan
  are masked (:mod:`fusion.slicing`), so the SSD is divided by the number of
  pixels inside; otherwise a pose that leaves the volume would look better.
- **Prior.** The start is the transform at the reference breath-hold, and
  every parameter is kept within ``max_motion`` of it (seed 003: "the
  maximum amplitude of liver motion ... limit[s] the range of the discrete
  label space"); slices outside get an infinite cost and are not sampled.
- **Rotation centre.** The paper does not say about which point its Euler
  angles turn. Turning them about the us3d origin (the probe face, here)
  couples every rotation with a large translation of the deeper pixels, so
  the search runs in centred variables (ITK's centred transforms): the
  angles are the parameters' own, and the translation labels move the
  tissue point under the fan's centroid (:func:`params_from_search`).
  Results, starts and the prior are in the parameters themselves.

Presets (:data:`PRESETS`): ``paper`` is the paper's search exactly (k = 5;
radii 5/3/1 mm and 0.2/0.15/0.1 rad over the three levels; λ = 0.1; C = 30;
N = 200; SSD on every fan pixel). ``fast`` is built to be quick on a CPU
and to keep working from the far starts of seed 003 §V-B (up to 0.6 rad and
15 mm per parameter). There, on the digital abdomen, with speckle
independent between the two images, one search path — the paper's MRF, or
the screen's best pose refined — ends in a false minimum about half the time
(the earlier ``fast``: 24 of 45 successes), and the coarse levels'
similarity has minima as low as the truth's; at full resolution the truth
ranks first. So the fast preset keeps several hypotheses through
the pyramid and lets the finest level choose:

1. a 1/8 level screens 4,096 Sobol points of the prior box by NCC on 800
   fan pixels and polishes the 32 best (and the start) with ten
   Levenberg–Marquardt steps each (:func:`global_level`); NCC rather than a
   mean SSD because it does not reward poses whose overlap with the volume
   keeps only the darker part of the image; the 8 best go on;
2. at 1/4 and 1/2, each hypothesis gets ten Levenberg–Marquardt steps of the
   chosen similarity on 2,000 fan pixels (:func:`refine_level`); 3, then 2,
   go on;
3. at full resolution the 2 get ten steps on 8,000 fan pixels, and the one
   with the better similarity on every fan pixel is the result.

The MRF iterations of Algorithm 1 are left out of ``fast``: measured on the
45 registrations of ``usnav bench slice-registration`` (SSD), running them on
each hypothesis instead of the Levenberg–Marquardt steps (600 pixels, C = 10,
as an earlier ``fast`` did) gave 31 successes and 1.9 s a registration at
1/2, 33 and 3.0 s at 1/4, against 36 and 1.1 s without them (all three
measured before a fix of the screen that added one success): an MRF
iteration samples 265 slices where a Levenberg–Marquardt step samples 17.
Any level can still run them (``max_iterations`` > 0), with one hypothesis
or several.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import SimpleITK as sitk

from calib import transforms as tf
from fusion import slicing

__all__ = [
    "EDGES",
    "LevelSettings",
    "SearchSettings",
    "PRESETS",
    "SIMILARITIES",
    "DEFAULT_MAX_MOTION",
    "SliceRegistrationResult",
    "label_offsets",
    "search_from_params",
    "params_from_search",
    "search_frame",
    "global_level",
    "distinct_slices",
    "slice_plan",
    "minimise_pairwise",
    "brute_force_pairwise",
    "mrf_level",
    "refine_level",
    "prepare_volume",
    "register_slice",
    "with_levels",
]

EDGES: tuple[tuple[int, int], ...] = tuple(itertools.combinations(range(6), 2))
SIMILARITIES = ("ssd", "ncc")
MAX_LABELS = 11  # k⁶ labellings are enumerated: 11⁶ ≈ 1.8 million
# Prior (seed 003 §IV-C): labels stay within this of the start, per parameter.
# 20 mm covers the largest liver excursion of seed 003 eq. 7 (|a| = |(15, 7.5, 10)|
# = 19.5 mm); 0.6 rad is the largest rotation deviation of its §V-B protocol.
DEFAULT_MAX_MOTION = (0.6, 20.0)


@dataclass(frozen=True)
class LevelSettings:
    """Search settings of one pyramid level.

    ``factor``: reduction of image and volume (4 = sampling rate 1/4).
    ``rotation_radius`` (rad), ``translation_radius`` (mm): initial label
    radii ρ. ``max_iterations`` N and ``patience`` C of Algorithm 1 (0
    iterations: no MRF at this level). ``pixels``: fan pixels used (None =
    all). ``min_radius_voxels``: also stop once the translation radius is below
    this fraction of the level's voxel (0 = never, as the paper).
    ``refine_iterations``: Levenberg–Marquardt steps after the MRF (0 = none).
    ``global_candidates``: Sobol points screened over the prior box before the
    local search (0 = none); ``global_keep`` of them (and the start) are refined.
    ``keep``: hypotheses this level hands to the next, the best by its cost
    (1 = a single search path, as the paper); those the last level keeps are
    judged by the similarity on every fan pixel at full resolution.
    """

    factor: int
    rotation_radius: float
    translation_radius: float
    max_iterations: int = 200
    patience: int = 30
    pixels: int | None = None
    min_radius_voxels: float = 0.0
    refine_iterations: int = 0
    global_candidates: int = 0
    global_keep: int = 8
    keep: int = 1

    def radii(self) -> np.ndarray:
        return np.array([self.rotation_radius] * 3 + [self.translation_radius] * 3)


@dataclass(frozen=True)
class SearchSettings:
    """A whole search: labels per node ``k``, shrink factor λ, and the pyramid levels."""

    name: str
    labels: int
    shrink: float
    levels: tuple[LevelSettings, ...]
    min_overlap: float = slicing.MIN_OVERLAP
    pivot: str = "fan"
    volume_axes: tuple[int, ...] = (0, 1, 2)  # volume axes the coarse levels reduce

    def check(self) -> SearchSettings:
        k = self.labels
        if not isinstance(k, int | np.integer) or isinstance(k, bool):
            raise ValueError(f"labels: expected an integer number of labels per node, got {k!r}")
        if k < 2:
            raise ValueError(f"labels: a label space needs at least 2 labels per node, got {k}")
        if k > MAX_LABELS:
            raise ValueError(f"labels: at most {MAX_LABELS} per node (the exact minimiser "
                             f"enumerates k^6 labellings), got {k}")
        if not (0.0 <= self.shrink < 1.0):
            raise ValueError(f"shrink: λ must lie in [0, 1), got {self.shrink}")
        if not (0.0 < self.min_overlap <= 1.0):
            raise ValueError(f"min_overlap: expected a fraction in (0, 1], got {self.min_overlap}")
        if self.pivot not in ("fan", "origin"):
            raise ValueError(f"pivot: expected 'fan' or 'origin', got {self.pivot!r}")
        if not self.levels:
            raise ValueError("levels: a search needs at least one pyramid level")
        slicing._check_axes(self.volume_axes)
        for i, lv in enumerate(self.levels):
            where = f"level {i + 1}"
            if not isinstance(lv.factor, int | np.integer) or lv.factor < 1:
                raise ValueError(f"{where}: factor must be a positive integer, got {lv.factor!r}")
            for label, r in (("rotation_radius", lv.rotation_radius),
                             ("translation_radius", lv.translation_radius)):
                if not math.isfinite(r) or r < 0:
                    raise ValueError(f"{where}: {label} must be a non-negative number, got {r}")
            if lv.max_iterations < 0 or lv.patience < 1 or lv.refine_iterations < 0:
                raise ValueError(f"{where}: iterations must be ≥ 0 and patience ≥ 1")
            if lv.global_candidates > 0 and lv.max_iterations > 0:
                raise ValueError(f"{where}: a level screens the box (global_candidates) or "
                                 "runs the MRF search (max_iterations), not both")
            if lv.global_candidates < 0 or lv.global_keep < 1 or lv.keep < 1:
                raise ValueError(f"{where}: global_candidates must be ≥ 0, global_keep and "
                                 "keep ≥ 1")
            if lv.pixels is not None and lv.pixels < 16:
                raise ValueError(f"{where}: pixels must be None (all) or at least 16, "
                                 f"got {lv.pixels}")
        return self


_PAPER_RADII = ((4, 0.2, 5.0), (2, 0.15, 3.0), (1, 0.1, 1.0))

PRESETS: dict[str, SearchSettings] = {
    "paper": SearchSettings(
        "paper", labels=5, shrink=0.1,
        levels=tuple(LevelSettings(f, r, t, max_iterations=200, patience=30)
                     for f, r, t in _PAPER_RADII)),
    "fast": SearchSettings(
        "fast", labels=5, shrink=0.1,
        levels=(LevelSettings(8, 0.2, 5.0, max_iterations=0, pixels=800, refine_iterations=10,
                              global_candidates=4096, global_keep=32, keep=8),
                LevelSettings(4, 0.2, 5.0, max_iterations=0, pixels=2000,
                              refine_iterations=10, keep=3),
                LevelSettings(2, 0.15, 3.0, max_iterations=0, pixels=2000,
                              refine_iterations=10, keep=2),
                LevelSettings(1, 0.1, 1.0, max_iterations=0, pixels=8000,
                              refine_iterations=10, keep=2))),
}


def _settings(preset) -> SearchSettings:
    if isinstance(preset, SearchSettings):
        return preset.check()
    if preset not in PRESETS:
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {preset!r}")
    return PRESETS[preset].check()


def prepare_volume(volume: sitk.Image, preset="fast", device="auto") -> list:
    """The 3D US pyramid ``preset`` searches on (its factors and 1, its ``volume_axes``).

    Build it once per volume and pass it to :func:`register_slice` for every image.
    """
    settings = _settings(preset)
    factors = sorted({lv.factor for lv in settings.levels} | {1}, reverse=True)
    return slicing.volume_pyramid(slicing.check_volume(volume), tuple(factors), device,
                                  axes=settings.volume_axes)


def label_offsets(k: int, radii) -> np.ndarray:
    """(6, k) label offsets: ``k`` values spread evenly over ``[−ρ_i, ρ_i]`` for each node."""
    if not isinstance(k, int | np.integer) or isinstance(k, bool) or k < 1:
        raise ValueError(f"labels: expected a positive number of labels per node, got {k!r}")
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    if r.shape != (6,):
        raise ValueError(f"radii: expected 6 values (one per parameter), got {r.size}")
    if not np.all(np.isfinite(r)) or np.any(r < 0):
        raise ValueError(f"radii: label radii must be non-negative, got {r.tolist()}")
    if k == 1:
        return np.zeros((6, 1))
    return r[:, None] * np.linspace(-1.0, 1.0, k)[None, :]


@dataclass(frozen=True)
class SlicePlan:
    """Which distinct slices one MRF iteration needs, and where each table entry reads them.

    Slice ``s`` changes parameters ``nodes[s]`` (−1 = unused slot) to their
    labels ``labels[s]``; ``table_index[e, a, b]`` is the slice of table
    entry (a, b) of edge :data:`EDGES`\\ [e]. Slice 0 is the unchanged
    parameters when ``k`` is odd.
    """

    k: int
    nodes: np.ndarray  # (S, 2) int, −1 where unused
    labels: np.ndarray  # (S, 2) int
    table_index: np.ndarray  # (15, k, k) int
    zero: int | None  # label index of the zero offset (k odd) or None
    lookup: dict  # ((node, label), ...) of the changed parameters → slice

    @property
    def n_slices(self) -> int:
        return len(self.nodes)


def slice_plan(k: int) -> SlicePlan:
    """The distinct slices of one iteration with ``k`` labels (265 for k = 5)."""
    if not isinstance(k, int | np.integer) or k < 1:
        raise ValueError(f"labels: expected a positive number of labels per node, got {k!r}")
    zero = (k - 1) // 2 if k % 2 == 1 else None
    keys: dict[tuple, int] = {}
    table = np.empty((len(EDGES), k, k), dtype=np.int64)
    for e, (i, j) in enumerate(EDGES):
        for a in range(k):
            for b in range(k):
                changes = tuple((n, lab) for n, lab in ((i, a), (j, b)) if lab != zero)
                table[e, a, b] = keys.setdefault(changes, len(keys))
    nodes = np.full((len(keys), 2), -1, dtype=np.int64)
    labels = np.zeros((len(keys), 2), dtype=np.int64)
    for changes, s in keys.items():
        for slot, (n, lab) in enumerate(changes):
            nodes[s, slot], labels[s, slot] = n, lab
    return SlicePlan(int(k), nodes, labels, table, zero, keys)


def distinct_slices(k: int) -> int:
    """Number of distinct slices one iteration samples with ``k`` labels per node."""
    return slice_plan(k).n_slices


def minimise_pairwise(tables) -> tuple[np.ndarray, float]:
    """Exact minimiser of ``E(l) = Σ_(i,j)∈EDGES tables[e][l_i, l_j]`` over all k⁶ labellings.

    ``tables`` is (15, k, k) in :data:`EDGES` order; ``inf`` entries are
    forbidden. Enumerates every labelling (the 6-node graph is complete, so
    dynamic programming would eliminate no work): the result is the global
    optimum, ties going to the first labelling in C order. Returns the
    labels (6,) and the energy.
    """
    t = np.asarray(tables, dtype=np.float64)
    if t.ndim != 3 or t.shape[0] != len(EDGES) or t.shape[1] != t.shape[2]:
        raise ValueError(f"tables: expected shape (15, k, k), got {t.shape}")
    k = t.shape[1]
    if k < 1:
        raise ValueError("tables: a label space with no labels")
    if k > MAX_LABELS:
        raise ValueError(f"tables: at most {MAX_LABELS} labels per node, got {k}")
    if np.any(np.isnan(t)):
        raise ValueError("tables: contain NaN")
    energy = np.zeros((k,) * 6)
    for e, (i, j) in enumerate(EDGES):
        shape = [1] * 6
        shape[i] = shape[j] = k
        energy = energy + t[e].reshape(shape)
    flat = int(np.argmin(energy))
    labels = np.array(np.unravel_index(flat, energy.shape))
    return labels, float(energy.reshape(-1)[flat])


def brute_force_pairwise(tables) -> tuple[np.ndarray, float]:
    """The same minimum by a plain Python loop over every labelling (a reference for tests)."""
    t = np.asarray(tables, dtype=np.float64)
    k = t.shape[1]
    best, best_e = None, math.inf
    for lab in itertools.product(range(k), repeat=6):
        e = sum(t[n, lab[i], lab[j]] for n, (i, j) in enumerate(EDGES))
        if e < best_e:
            best, best_e = lab, e
    return np.array(best), float(best_e)


@dataclass
class _Problem:
    """One level's cost of the search variables ``z`` (see :func:`search_frame`)."""

    volume: slicing.VolumeLevel
    points: np.ndarray  # (P, 2) us2d mm
    target: np.ndarray  # (P,)
    similarity: str
    min_overlap: float
    lo: np.ndarray  # prior box on the parameters
    hi: np.ndarray
    centre: np.ndarray  # (3,) us2d pivot c
    anchor: np.ndarray  # (3,) us3d point m held at c + z_t
    slices: int = 0

    def params(self, z) -> np.ndarray:
        return params_from_search(z, self.centre, self.anchor)

    def costs(self, z) -> tuple[np.ndarray, np.ndarray]:
        p = self.params(z)
        inside_prior = np.all((p >= self.lo - 1e-9) & (p <= self.hi + 1e-9), axis=1)
        costs = np.full(len(p), math.inf)
        overlap = np.zeros(len(p))
        if inside_prior.any():
            self.slices += int(inside_prior.sum())
            costs[inside_prior], overlap[inside_prior] = slicing.slice_costs(
                self.volume, p[inside_prior], self.points, self.target, self.similarity,
                self.min_overlap)
        return costs, overlap

    def cost(self, z) -> float:
        return float(self.costs(z)[0][0])


def search_frame(params0, centre) -> np.ndarray:
    """The us3d point ``m`` that ``params0`` puts at the us2d pivot ``centre``."""
    m0 = slicing.matrices_from_params(np.asarray(params0, dtype=np.float64)[None])[0]
    return m0[:3, :3].T @ (np.asarray(centre, dtype=np.float64) - m0[:3, 3])


def search_from_params(params, centre, anchor) -> np.ndarray:
    """Inverse of :func:`params_from_search`: ``τ = t − c + R m``."""
    p = np.atleast_2d(np.asarray(params, dtype=np.float64))
    r = slicing.matrices_from_params(np.column_stack([p[:, :3], np.zeros((len(p), 3))]))
    tau = p[:, 3:] - np.asarray(centre)[None] + np.einsum("bij,j->bi", r[:, :3, :3],
                                                            np.asarray(anchor))
    return np.column_stack([p[:, :3], tau])


def params_from_search(z, centre, anchor) -> np.ndarray:
    """(B, 6) parameters of search variables ``z = (rx, ry, rz, τ)``, rotating about ``centre``.

    ``us2d_from_us3d(p) = R (p − m) + c + τ``: the angles are the parameters'
    own; ``τ`` moves the tissue point ``m`` away from the pivot ``c``, so
    turning the angles rotates the image about ``c`` instead of about the
    us3d origin (ITK's centred transforms). ``t = c + τ − R m``.
    """
    z = np.atleast_2d(np.asarray(z, dtype=np.float64))
    r = slicing.matrices_from_params(np.column_stack([z[:, :3], np.zeros((len(z), 3))]))
    t = np.asarray(centre)[None] + z[:, 3:] - np.einsum("bij,j->bi", r[:, :3, :3],
                                                          np.asarray(anchor))
    return np.column_stack([z[:, :3], t])


def mrf_level(problem: _Problem, para, cost, level: LevelSettings, labels: int,
              shrink: float) -> tuple[np.ndarray, float, int]:
    """Algorithm 1, lines 4–17, on one level; returns (para, cost, iterations)."""
    plan = slice_plan(labels)
    rho = level.radii()
    voxel = min(problem.volume.spacing)
    c = n = 0
    para = np.asarray(para, dtype=np.float64).copy()
    rows = np.arange(plan.n_slices)
    while c < level.patience and n < level.max_iterations:
        if level.min_radius_voxels > 0 and rho[3:].max() < level.min_radius_voxels * voxel:
            break
        offsets = label_offsets(labels, rho)
        values = para[:, None] + offsets  # (6, k) value of each label
        batch = np.repeat(para[None], plan.n_slices, axis=0)
        for slot in range(2):
            used = plan.nodes[:, slot] >= 0
            nd, lb = plan.nodes[used, slot], plan.labels[used, slot]
            batch[rows[used], nd] = values[nd, lb]
        slice_cost = np.full(plan.n_slices, math.inf)
        unchanged = plan.nodes[:, 0] < 0
        slice_cost[unchanged] = cost
        slice_cost[~unchanged] = problem.costs(batch[~unchanged])[0]
        tables = slice_cost[plan.table_index]
        lab, energy = minimise_pairwise(tables)
        if math.isfinite(energy):
            candidate = values[np.arange(6), lab]
            changes = tuple((i, int(lab[i])) for i in range(6) if lab[i] != plan.zero)
            if changes in plan.lookup:  # at most two parameters changed: already sampled
                new_cost = float(slice_cost[plan.lookup[changes]])
            else:
                new_cost = problem.cost(candidate)
            if new_cost < cost:
                para, cost, c = candidate, new_cost, 0
            else:
                c += 1
        else:
            c += 1
        rho = rho * (1.0 - shrink)
        n += 1
    return para, cost, n


def global_level(problem: _Problem, z, cost, level: LevelSettings, half_width,
                 rng: np.random.Generator) -> tuple[list[tuple[np.ndarray, float]], int, int]:
    """Screen the prior box, then refine the best few; (hypotheses, candidates, LM steps).

    ``global_candidates`` scrambled Sobol points (I. M. Sobol', USSR Comput.
    Math. Math. Phys. 7(4), 1967; ``scipy.stats.qmc``) fill the box of
    ``half_width`` around the start parameters; the ``global_keep`` best and
    the start itself each get ``refine_iterations`` Levenberg–Marquardt steps
    (:func:`refine_level`). The hypotheses come back as ``(z, cost)``, lowest
    cost first; the start is among them where its own cost is finite, so the
    best is never worse than ``z``.
    """
    from scipy.stats import qmc

    m = max(1, int(round(math.log2(level.global_candidates))))
    u = qmc.Sobol(6, scramble=True, seed=rng).random_base2(m) * 2.0 - 1.0
    start = problem.params(np.asarray(z)[None])[0]
    cand = search_from_params(start[None] + u * np.asarray(half_width)[None], problem.centre,
                              problem.anchor)
    costs = problem.costs(cand)[0]
    order = [i for i in np.argsort(costs)[:level.global_keep] if math.isfinite(costs[i])]
    seeds = [(np.asarray(z, dtype=np.float64).copy(), cost)] if math.isfinite(cost) else []
    seeds += [(cand[i], float(costs[i])) for i in order]
    if not seeds:  # nothing in the box overlaps the volume enough: keep the start
        return [(np.asarray(z, dtype=np.float64).copy(), cost)], len(cand), 0
    refined = [refine_level(problem, z_i, c_i, level.refine_iterations) for z_i, c_i in seeds]
    hypotheses = sorted(((z_r, c_r) for z_r, c_r, _ in refined), key=lambda h: h[1])
    return hypotheses, len(cand), sum(n for _, _, n in refined)


def refine_level(problem: _Problem, para, cost, iterations: int) -> tuple[np.ndarray, float, int]:
    """Levenberg–Marquardt on the level's similarity, central-difference Jacobian; (para, cost, n).

    The residual is the slice minus the image over the pixels inside the
    volume at the current pose (``ncc``: both standardised, so the squared
    residual is ``2P(1 − NCC)``). Every step is checked against the true cost
    and only kept when it lowers it, as Algorithm 1 accepts labellings.
    """
    para = np.asarray(para, dtype=np.float64).copy()
    voxel = min(problem.volume.spacing)
    h_t = 0.5 * voxel
    mu = 1e-3
    n = 0
    for step_count in range(1, iterations + 1):
        n = step_count
        # Rotation steps that move the pixels by about h_t around the pivot.
        arm = math.sqrt(float(np.mean(np.sum((problem.points - problem.centre[:2]) ** 2,
                                             axis=1)))) + voxel
        h = np.array([h_t / arm] * 3 + [h_t] * 3)
        probe = np.repeat(para[None], 13, axis=0)
        for i in range(6):
            probe[1 + 2 * i, i] += h[i]
            probe[2 + 2 * i, i] -= h[i]
        values, inside = slicing.sample_slices(problem.volume, problem.params(probe),
                                               problem.points)
        mask = inside.all(axis=0)
        if mask.sum() < max(16, problem.min_overlap * len(problem.points)):
            break
        s = values[:, mask].astype(np.float64)
        target = problem.target[mask].astype(np.float64)
        if problem.similarity == "ncc":
            s = (s - s.mean(axis=1, keepdims=True)) / np.maximum(s.std(axis=1, keepdims=True),
                                                                 1e-12)
            target = (target - target.mean()) / max(float(target.std()), 1e-12)
        r = s[0] - target
        jac = np.stack([(s[1 + 2 * i] - s[2 + 2 * i]) / (2 * h[i]) for i in range(6)], axis=1)
        jtj = jac.T @ jac
        g = jac.T @ r
        scale = np.sqrt(np.maximum(np.diag(jtj), 1e-30))
        a = jtj / np.outer(scale, scale)
        b = g / scale
        trials = []
        for m in (mu * 0.1, mu, mu * 10.0, mu * 100.0):
            step = -np.linalg.solve(a + m * np.eye(6), b) / scale
            trials.append((m, para + step))
        cand = np.array([p for _, p in trials])
        costs = problem.costs(cand)[0]
        best = int(np.argmin(costs))
        if costs[best] < cost:
            step_norm = np.abs(cand[best] - para) / h
            para, cost, mu = cand[best], float(costs[best]), trials[best][0]
            if step_norm.max() < 0.05:
                break
        else:
            mu *= 1000.0
            if mu > 1e6:
                break
    return para, cost, n


@dataclass
class SliceRegistrationResult:
    """What :func:`register_slice` found, with the numbers to judge it by."""

    us2d_from_us3d: np.ndarray
    params: np.ndarray
    params_init: np.ndarray
    preset: str
    similarity: str
    similarity_before: float
    similarity_after: float
    overlap_before: float
    overlap_after: float
    iterations: list[int]
    refine_iterations: list[int]
    global_candidates: list[int]
    slices: list[int]
    seconds: float
    device: str
    settings: dict = field(default_factory=dict)
    hypotheses: list[int] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "us2d_from_us3d": self.us2d_from_us3d.tolist(),
            "params": self.params.tolist(),
            "params_init": self.params_init.tolist(),
            "preset": self.preset,
            "similarity": self.similarity,
            "similarity_before": self.similarity_before,
            "similarity_after": self.similarity_after,
            "overlap_before": self.overlap_before,
            "overlap_after": self.overlap_after,
            "iterations": list(self.iterations),
            "refine_iterations": list(self.refine_iterations),
            "global_candidates": list(self.global_candidates),
            "slices": list(self.slices),
            "hypotheses": list(self.hypotheses),
            "seconds": self.seconds,
            "device": self.device,
            "settings": self.settings,
        }


def _init_params(init) -> np.ndarray:
    if init is None:
        return np.zeros(6)
    arr = np.asarray(init, dtype=np.float64)
    if arr.shape == (4, 4):
        return tf.euler_from_transform(tf.as_transform(arr, "init"))
    arr = arr.reshape(-1)
    if arr.shape != (6,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"init: expected 6 finite values (rx, ry, rz, tx, ty, tz) or a 4x4 "
                         f"us2d_from_us3d, got {np.asarray(init).tolist()}")
    return arr


def _max_motion(max_motion) -> np.ndarray:
    if max_motion is None:
        return np.full(6, math.inf)
    m = np.asarray(max_motion, dtype=np.float64).reshape(-1)
    if m.size == 2:
        m = np.repeat(m, 3)
    if m.shape != (6,) or np.any(np.isnan(m)) or np.any(m <= 0):
        raise ValueError(f"max_motion: expected (rotation rad, translation mm) or 6 positive "
                         f"values, got {np.asarray(max_motion).tolist()}")
    return m


def _image_input(image, spacing, mask):
    """Pixels, spacing and mask from an array + spacing or a 2D SimpleITK image."""
    if isinstance(image, sitk.Image):
        if image.GetDimension() == 3 and image.GetSize()[2] == 1:
            image = image[:, :, 0]
        if image.GetDimension() != 2:
            raise ValueError(f"us2d: expected a 2D image, got size {image.GetSize()}")
        own = np.asarray(image.GetSpacing(), dtype=np.float64)
        if spacing is not None:
            sp = np.asarray(spacing, dtype=np.float64).reshape(-1)
            sp = np.repeat(sp, 2) if sp.size == 1 else sp
            if sp.shape != (2,) or not np.allclose(sp, own, rtol=1e-6, atol=1e-9):
                raise ValueError(f"us2d spacing: {np.asarray(spacing).tolist()} given but the "
                                 f"image's own spacing is {own.tolist()} (mismatched spacing)")
        spacing = own
        image = sitk.GetArrayFromImage(image)
    if isinstance(mask, sitk.Image):
        mask = sitk.GetArrayFromImage(mask)
    if spacing is None:
        raise ValueError("us2d spacing: required for a plain array (mm per pixel, sx, sy)")
    return slicing.check_image(image, spacing, mask)


def _subsample(mask: np.ndarray, n: int | None, rng: np.random.Generator) -> np.ndarray:
    flat = np.flatnonzero(mask.reshape(-1))
    if n is None or n >= len(flat):
        return flat
    return np.sort(rng.choice(flat, size=int(n), replace=False))


def register_slice(volume, image, spacing=None, init=None, preset="fast",
                   similarity: str = "ssd", mask=None, max_motion=DEFAULT_MAX_MOTION,
                   seed=0, device="auto") -> SliceRegistrationResult:
    """Rigid ``us2d_from_us3d`` aligning a 2D US image with a 3D US volume (Algorithm 1).

    ``volume``: a 3D SimpleITK image (its physical space is ``us3d``), or the
    list of :class:`fusion.slicing.VolumeLevel` that
    :func:`fusion.slicing.volume_pyramid` made from it (prepare once, register
    many images). ``image``: (rows, cols) pixels with ``spacing`` (sx, sy) in
    mm, or a 2D SimpleITK image carrying its spacing. ``init``: the start, 6
    parameters or a 4×4, typically the transform at the reference breath-hold
    (default identity). ``mask``: the ultrasound fan (True inside; default
    every pixel). ``max_motion``: the prior, (rotation rad, translation mm)
    or 6 values, the farthest any parameter may move from ``init`` (None: no
    bound). ``seed`` draws the pixel subsets of presets that subsample.
    """
    start = time.perf_counter()
    settings = _settings(preset)
    if similarity not in SIMILARITIES:
        raise ValueError(f"similarity: expected one of {SIMILARITIES}, got {similarity!r}")
    pixels, sp, fan = _image_input(image, spacing, mask)
    para0 = _init_params(init)
    bound = _max_motion(max_motion)
    rng = np.random.default_rng(seed)
    factors = tuple(lv.factor for lv in settings.levels)
    if isinstance(volume, list | tuple):
        levels_3d = list(volume)
        have = tuple(lv.factor for lv in levels_3d)
        if not all(isinstance(lv, slicing.VolumeLevel) for lv in levels_3d):
            raise ValueError("us3d: expected a SimpleITK image or a list of VolumeLevel")
        by_factor = {lv.factor: lv for lv in levels_3d}
        missing = [f for f in factors + (1,) if f not in by_factor]
        if missing:
            raise ValueError(f"us3d: the prepared pyramid has factors {have}, the search needs "
                             f"{sorted(set(factors + (1,)))}")
    else:
        by_factor = {lv.factor: lv for lv in prepare_volume(volume, settings, device)}
    dev = next(iter(by_factor.values())).device
    levels_2d = {lv.factor: lv for lv in slicing.image_pyramid(pixels, sp, fan,
                                                               sorted(set(factors + (1,)),
                                                                      reverse=True))}
    lo, hi = para0 - bound, para0 + bound
    if settings.pivot == "fan":
        centre = np.append(levels_2d[1].points(np.flatnonzero(fan.reshape(-1))).mean(axis=0),
                           0.0)
        anchor = search_frame(para0, centre)
    else:  # the parameters themselves: rotate about the us3d origin
        centre, anchor = para0[3:].copy(), np.zeros(3)
    z0 = np.concatenate([para0[:3], np.zeros(3)])

    def problem_at(factor: int, n_pixels: int | None) -> _Problem:
        img = levels_2d[factor]
        idx = _subsample(img.mask, n_pixels, rng)
        return _Problem(by_factor[factor], img.points(idx), img.pixels.reshape(-1)[idx],
                        similarity, settings.min_overlap, lo, hi, centre, anchor)

    full = problem_at(1, None)
    before, overlap_before = (float(v[0]) for v in full.costs(z0[None]))
    if not math.isfinite(before):
        raise ValueError(
            f"us2d: at the initial pose only {100 * overlap_before:.0f}% of the fan's pixels "
            f"fall inside the volume (at least {100 * settings.min_overlap:.0f}% needed): the "
            "image misses the volume; check the initial transform")

    hypotheses = [z0.copy()]
    iterations, refines, generations, slices, carried = [], [], [], [], []
    half_width = np.where(np.isfinite(bound), bound, np.repeat(DEFAULT_MAX_MOTION, 3))
    for lv in settings.levels:
        prob = problem_at(lv.factor, lv.pixels)
        n_mrf = n_ref = n_glob = 0
        found: list[tuple[np.ndarray, float]] = []
        if lv.global_candidates > 0:
            # Candidates are scored by NCC: unlike a mean SSD it does not favour poses
            # whose overlap with the volume covers only the darker part of the image.
            scout = replace(prob, similarity="ncc")
            for z in hypotheses:
                # Screened even where the start itself falls short of the overlap on this
                # level's pixels (a coarse volume is a little smaller than the full one).
                screened, n, steps = global_level(scout, z, scout.cost(z), lv, half_width,
                                                  rng)
                found += screened
                n_glob += n
                n_ref += steps
            prob.slices += scout.slices
        else:
            for z in hypotheses:
                cost = prob.cost(z)
                # A pixel subset can fall short of the overlap where all did not.
                if math.isfinite(cost):
                    if lv.max_iterations > 0:
                        z, cost, n = mrf_level(prob, z, cost, lv, settings.labels,
                                               settings.shrink)
                        n_mrf += n
                    if lv.refine_iterations > 0:
                        z, cost, n = refine_level(prob, z, cost, lv.refine_iterations)
                        n_ref += n
                found.append((z, cost))
        found.sort(key=lambda h: h[1])
        hypotheses = [z for z, _ in found[:lv.keep]]
        iterations.append(n_mrf)
        refines.append(n_ref)
        generations.append(n_glob)
        slices.append(prob.slices)
        carried.append(len(hypotheses))
    # The survivors of the last level are judged on every fan pixel at full resolution.
    finals = full.costs(np.array(hypotheses))
    best = int(np.argmin(finals[0]))
    z = hypotheses[best]
    para = full.params(z)[0]
    after, overlap_after = float(finals[0][best]), float(finals[1][best])
    return SliceRegistrationResult(
        us2d_from_us3d=tf.transform_from_euler(para), params=para, params_init=para0,
        preset=settings.name, similarity=similarity, similarity_before=before,
        similarity_after=after, overlap_before=overlap_before, overlap_after=overlap_after,
        iterations=iterations, refine_iterations=refines, global_candidates=generations,
        slices=slices, hypotheses=carried,
        seconds=time.perf_counter() - start, device=str(dev),
        settings={"labels": settings.labels, "shrink": settings.shrink,
                  "min_overlap": settings.min_overlap, "pivot": settings.pivot,
                  "pivot_us2d": centre.tolist(),
                  "max_motion": [None if not math.isfinite(b) else float(b) for b in bound],
                  "levels": [asdict(lv) for lv in settings.levels]})


def with_levels(preset: str, **changes) -> SearchSettings:
    """A preset with every level's fields changed, e.g. ``with_levels("paper", pixels=2000)``."""
    base = _settings(preset)
    return replace(base, levels=tuple(replace(lv, **changes) for lv in base.levels))
