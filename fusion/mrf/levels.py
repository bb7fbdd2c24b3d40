"""One pyramid level's search of the 2D US – 3D US registration (seed 003 §IV-C).

- :func:`mrf_level`: Algorithm 1, lines 4–17 — the pairwise MRF on the six
  parameters with ``k`` labels each, tables of eq. 5, the labelling of eq. 6
  found exactly by :func:`minimise_pairwise` (all k⁶ labellings instead of
  Fast-PD), the slices the tables share sampled once (:func:`slice_plan`);
- :func:`refine_level`: Levenberg–Marquardt steps on the level's similarity
  (:func:`refine_many`: several hypotheses in lockstep, their slices sampled together);
- :func:`global_level`: the ``fast`` preset's screen of the prior box by
  Sobol points, the best few refined into hypotheses;
- :class:`_Problem`: a level's cost of the search variables, which rotate
  about the fan's centroid (:func:`params_from_search`), with the prior box
  and the masked, mean similarity of :mod:`fusion.slicing`.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace

import numpy as np

from fusion import slicing
from fusion.mrf import lm_steps, local_ncc
from fusion.mrf.settings import MAX_LABELS, LevelSettings

__all__ = [
    "EDGES",
    "SlicePlan",
    "label_offsets",
    "slice_plan",
    "distinct_slices",
    "minimise_pairwise",
    "brute_force_pairwise",
    "search_frame",
    "search_from_params",
    "params_from_search",
    "mrf_level",
    "global_level",
    "refine_level",
    "refine_many",
]

EDGES: tuple[tuple[int, int], ...] = tuple(itertools.combinations(range(6), 2))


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
            if self.similarity == "lncc":
                costs[inside_prior], overlap[inside_prior] = local_ncc.lncc_costs(
                    self.volume, p[inside_prior], self.points, self.target, self.min_overlap)
            else:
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
                 rng: np.random.Generator) -> tuple[list[tuple[np.ndarray, float]], int, int,
                                                    tuple[np.ndarray, float] | None]:
    """Screen the prior box, then refine the best few; (hypotheses, candidates, LM steps, own).

    ``global_candidates`` scrambled Sobol points (I. M. Sobol', USSR Comput.
    Math. Math. Phys. 7(4), 1967; :mod:`fusion.mrf.sobol`) fill the box of
    ``half_width`` around the start parameters; the ``global_keep`` best and
    the start itself each get ``refine_iterations`` Levenberg–Marquardt steps
    (:func:`refine_level`). With ``screen_pixels`` the candidates are first
    scored on every k-th pixel (about that many) and only the ``screen_keep``
    best of them on all. The hypotheses come back as ``(z, cost)``, lowest
    cost first; the start is among them where its own cost is finite, so the
    best is never worse than ``z``; ``own`` is the start's own refinement (the
    same object as its entry in the hypotheses; None where its cost is not finite).
    """
    from fusion.mrf.sobol import scrambled_sobol

    m = max(1, int(round(math.log2(level.global_candidates))))
    u = scrambled_sobol(6, m, rng) * 2.0 - 1.0
    start = problem.params(np.asarray(z)[None])[0]
    cand = search_from_params(start[None] + u * np.asarray(half_width)[None], problem.centre,
                              problem.anchor)
    if level.screen_pixels is not None and level.screen_pixels < len(problem.points):
        # a first pass on every k-th of the level's pixels, the best screen_keep scored on all
        k = max(1, len(problem.points) // level.screen_pixels)
        rough = replace(problem, points=problem.points[::k], target=problem.target[::k],
                        slices=0)
        first = rough.costs(cand)[0]
        problem.slices += rough.slices
        costs = np.full(len(cand), math.inf)
        best = [i for i in np.argsort(first, kind="stable")[:level.screen_keep]
                if math.isfinite(first[i])]
        if best:
            costs[best] = problem.costs(cand[best])[0]
    else:
        costs = problem.costs(cand)[0]
    order = [i for i in np.argsort(costs)[:level.global_keep] if math.isfinite(costs[i])]
    seeds = [(np.asarray(z, dtype=np.float64).copy(), cost)] if math.isfinite(cost) else []
    seeds += [(cand[i], float(costs[i])) for i in order]
    if not seeds:  # nothing in the box overlaps the volume enough: keep the start
        return [(np.asarray(z, dtype=np.float64).copy(), cost)], len(cand), 0, None
    refined = refine_many(problem, seeds, level.refine_iterations, level.jacobian,
                          level.step_tolerance)
    hypotheses = sorted(((z_r, c_r) for z_r, c_r, _ in refined), key=lambda h: h[1])
    own = (refined[0][0], refined[0][1]) if math.isfinite(cost) else None
    return hypotheses, len(cand), sum(n for _, _, n in refined), own


def refine_level(problem: _Problem, para, cost, iterations: int) -> tuple[np.ndarray, float, int]:
    """Levenberg–Marquardt on the level's similarity, central-difference Jacobian; (para, cost, n).

    The residual is the slice minus the image over the pixels inside the
    volume at the current pose (``ncc``: both standardised, so the squared
    residual is ``2P(1 − NCC)``). Every step is checked against the true cost
    and only kept when it lowers it, as Algorithm 1 accepts labellings.
    """
    return refine_many(problem, [(para, cost)], iterations)[0]


def refine_many(problem: _Problem, seeds, iterations: int, jacobian: str = "central",
                tolerance: float = 0.05) -> list[tuple[np.ndarray, float, int]]:
    """:func:`refine_level` on each ``(para, cost)`` of ``seeds``, the hypotheses in lockstep.

    Each hypothesis takes the same steps as alone; the slices of all of them
    are sampled together, one batch for the probes and one for the trial
    steps per iteration, instead of two small batches per hypothesis.
    ``jacobian``: ``"central"`` differences (12 probe slices a step),
    ``"forward"`` (6) or ``"analytic"`` (the volume's gradient and the chain
    rule, :mod:`fusion.mrf.jacobian`: one 4-channel sample a pixel; local NCC
    keeps central differences). A hypothesis stops once its accepted step
    moves no parameter by more than ``tolerance`` of its difference step ``h``.
    """
    if jacobian not in ("central", "forward", "analytic"):
        raise ValueError(f"jacobian: expected 'central', 'forward' or 'analytic', got "
                         f"{jacobian!r}")
    analytic = jacobian == "analytic" and problem.similarity != "lncc"
    if jacobian == "analytic" and not analytic:
        jacobian = "central"
    paras = [np.asarray(p, dtype=np.float64).copy() for p, _ in seeds]
    costs = [float(c) for _, c in seeds]
    mus = [1e-3] * len(seeds)
    steps = [0] * len(seeds)
    active = list(range(len(seeds)))
    voxel = min(problem.volume.spacing)
    h_t = 0.5 * voxel
    # Rotation steps that move the pixels by about h_t around the pivot.
    arm = math.sqrt(float(np.mean(np.sum((problem.points - problem.centre[:2]) ** 2,
                                         axis=1)))) + voxel
    h = np.array([h_t / arm] * 3 + [h_t] * 3)
    signs = (1.0, -1.0) if jacobian == "central" else (1.0,)
    rows = 1 + len(signs) * 6
    offsets = np.zeros((rows, 6))
    for i in range(6):
        for k, sign in enumerate(signs):
            offsets[1 + len(signs) * i + k, i] = sign * h[i]
    # each hypothesis' normal equations at its pose, kept while a rejected step leaves it there
    systems: list = [None] * len(seeds)
    for step_count in range(1, iterations + 1):
        if not active:
            break
        for j in active:
            steps[j] = step_count
        moved = [j for j in active if systems[j] is None]
        if moved:
            for j, system in zip(moved, lm_steps.normal_equations(
                    problem, [paras[j] for j in moved], analytic, offsets, h), strict=True):
                systems[j] = system if system is not None else False  # False: too few pixels
        active = [j for j in active if systems[j] is not False]
        if not active:
            break
        found = lm_steps.damped_steps([paras[j] for j in active], [systems[j] for j in active],
                                      [mus[j] for j in active])
        trial_costs = problem.costs(np.array([p for trials in found for _, p in trials]))[0]
        still = []
        for j, trials, tc in zip(active, found, trial_costs.reshape(len(active), -1),
                                 strict=True):
            best = int(np.argmin(tc))
            if tc[best] < costs[j]:
                step_norm = np.abs(trials[best][1] - paras[j]) / h
                paras[j], costs[j], mus[j] = trials[best][1], float(tc[best]), trials[best][0]
                systems[j] = None  # moved: its system is sampled afresh
                if step_norm.max() < tolerance:
                    continue
            else:
                mus[j] *= 1000.0
                if mus[j] > 1e6:
                    continue
            still.append(j)
        active = still
    return [(paras[j], costs[j], steps[j]) for j in range(len(seeds))]
