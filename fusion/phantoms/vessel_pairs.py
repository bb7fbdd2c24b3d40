"""Vessel point-set pairs that look like real 3D US – CT data, with their ground truth (issue 16).

Real vessel point sets do not describe the same tree: the 3D US sees part of
the liver, the CT also holds the cava and the portal trunk outside it, the
US segmentation misses branches and adds clutter. :func:`make_vessel_pair`
builds such a pair from one of two independent vessel-tree generators (so
that nothing is tuned to one):

- ``"abdomen"``: the digital abdomen's CT vessel tree
  (:func:`fusion.phantoms.abdomen.make_abdomen_case`, its CT vessel mask's
  surface points, :func:`fusion.pointsets.surface_points`), each point given
  the branch of its nearest tree segment; portal and hepatic trees, radii
  1–8 mm, segments of at most 30 mm, points as dense as the CT voxels allow.
- ``"coral"``: a random-walk tree of tubes written here, sampled analytically
  on its surface: one root of 5–6 mm, longer and straighter branches (17–50
  mm), wider branching angles, a larger span (up to 150 mm), denser points
  (0.6 against about 0.36 per mm²).

The fixed ("CT") set is the whole tree plus CT-only structures outside the
US field (a cava-like tube of 10–12 mm radius and a portal-trunk-like
extension of the root); the moving ("US") set is the part of the tree inside
a box-shaped field of view (the US frame: x lateral, y depth along the beam,
z elevation, origin at the probe face) holding the asked ``overlap``
fraction of the tree's surface points, with whole branches removed
(``missing``, as a fraction of the in-field tree points), clutter drawn
uniformly in the field (``clutter``, as a fraction of the moving points)
and anisotropic Gaussian noise in the US frame (largest along the beam).
The two sets are drawn from disjoint halves of the tree's points. The truth
``fixed_from_moving`` is the field's pose in the CT; the start is the truth
composed with a random rotation of at most ``max_start_deg`` about the
moving centroid and a shift of that centroid of at most ``max_start_mm``.
Landmarks (bifurcations inside the field and tumour-like targets in the
field's core) give the TRE. Everything is drawn from ``seed``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calib import transforms as tf

__all__ = ["GENERATORS", "VesselTree", "VesselPair", "abdomen_tree", "coral_tree",
           "draw_start", "make_vessel_pair"]

GENERATORS = ("abdomen", "coral")
_ASPECT = np.array([1.0, 0.9, 0.7])  # field box: lateral, depth, elevation (relative)


@dataclass
class VesselTree:
    """Surface points of a vessel tree (mm) and, for each, the branch it lies on."""

    points: np.ndarray          # (P, 3)
    branch: np.ndarray          # (P,) int, branch index of each point
    bifurcations: np.ndarray    # (B, 3) branch points
    roots: np.ndarray           # (R, 3) where the trees enter
    root_directions: np.ndarray  # (R, 3) unit, into the tree
    root_radii: np.ndarray      # (R,) mm
    density: float              # points per mm² of vessel wall
    name: str


@dataclass
class VesselPair:
    """One fixed (CT) / moving (US) vessel point-set pair and its ground truth."""

    generator: str
    seed: int
    fixed: np.ndarray             # (N, 3) CT frame, mm
    fixed_is_ct_only: np.ndarray  # (N,) bool: cava / portal trunk, outside the field
    moving: np.ndarray            # (M, 3) US frame, mm
    moving_is_clutter: np.ndarray  # (M,) bool
    moving_branch: np.ndarray     # (M,) branch of each tree point, -1 for clutter
    moving_noise: np.ndarray      # (M, 3) noise added in the US frame (0 for clutter)
    fixed_from_moving: np.ndarray  # the truth (ct_from_us)
    start: np.ndarray             # start fixed_from_moving
    landmarks_fixed: np.ndarray   # (L, 3) CT frame
    landmarks_moving: np.ndarray  # (L, 3) US frame, exact
    field_size_mm: np.ndarray     # (3,) box lateral, depth, elevation
    overlap: float                # tree points in the field / all tree points
    missing: float                # in-field tree points removed with their branches
    missing_branches: float       # in-field branches removed / in-field branches
    clutter: float                # clutter points / moving points
    noise_mm: np.ndarray          # (3,) std lateral, axial (beam), elevation
    start_rotation_deg: float
    start_translation_mm: float   # shift of the moving centroid at the start

    def in_field(self, points_fixed) -> np.ndarray:
        """Which CT-frame points lie inside the US field (box)."""
        p = tf.apply(tf.invert(self.fixed_from_moving), tf.as_points(points_fixed))
        return _inside_box(p, self.field_size_mm)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _perpendicular(d: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    p = rng.normal(size=3)
    p -= p.dot(d) * d
    return _unit(p)


def _inside_box(p_us: np.ndarray, size: np.ndarray) -> np.ndarray:
    return ((np.abs(p_us[:, 0]) <= size[0] / 2) & (p_us[:, 1] >= 0) & (p_us[:, 1] <= size[1])
            & (np.abs(p_us[:, 2]) <= size[2] / 2))


def _segment_distance(p: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """|distance to the axis| minus the local radius, points (P, 3) × segments (K, 8)."""
    a, ab = segs[:, 0:3], segs[:, 3:6] - segs[:, 0:3]
    l2 = np.maximum(np.sum(ab * ab, axis=1), 1e-12)
    ap = p[:, None, :] - a[None]
    u = np.clip(np.sum(ap * ab[None], axis=2) / l2, 0.0, 1.0)
    d = np.linalg.norm(ap - u[..., None] * ab[None], axis=2)
    return np.abs(d - (segs[:, 6] + u * (segs[:, 7] - segs[:, 6])))


def _branches(segs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Branch index per segment (chains between bifurcations), bifurcations, root segments.

    A segment continues its parent's branch (the segment ending where it
    starts) unless two or more segments start there.
    """
    key = [tuple(np.round(s[0:3], 5)) for s in segs]
    end_of = {tuple(np.round(s[3:6], 5)): i for i, s in enumerate(segs)}
    starts: dict[tuple, int] = {}
    for k in key:
        starts[k] = starts.get(k, 0) + 1
    branch = np.zeros(len(segs), int)
    roots, forks, n = [], set(), 0
    for i, k in enumerate(key):
        parent = end_of.get(k)
        if parent is None or parent >= i or starts[k] >= 2:
            branch[i] = n
            n += 1
            if parent is None or parent >= i:
                roots.append(i)
            else:
                forks.add(k)
        else:
            branch[i] = branch[parent]
    bif = np.array(sorted(forks), float).reshape(-1, 3)
    return branch, bif, np.array(roots, int)


def _surface_area(segs: np.ndarray) -> np.ndarray:
    return 2 * np.pi * 0.5 * (segs[:, 6] + segs[:, 7]) * np.linalg.norm(
        segs[:, 3:6] - segs[:, 0:3], axis=1)


def _sample_tubes(segs: np.ndarray, density: float, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Points on the walls of tapered tubes (K, 8), about ``density`` per mm²; segment of each."""
    counts = rng.poisson(density * _surface_area(segs))
    idx = np.repeat(np.arange(len(segs)), counts)
    s = segs[idx]
    u = rng.uniform(size=len(idx))
    th = rng.uniform(0, 2 * np.pi, len(idx))
    ab = s[:, 3:6] - s[:, 0:3]
    d = ab / np.linalg.norm(ab, axis=1, keepdims=True)
    e1 = np.cross(d, np.where(np.abs(d[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(d, e1)
    r = s[:, 6] + u * (s[:, 7] - s[:, 6])
    pts = (s[:, 0:3] + u[:, None] * ab
           + r[:, None] * (np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2))
    return pts, idx


def abdomen_tree(seed: int = 3) -> VesselTree:
    """The digital abdomen's CT vessel tree (small size): mask surface points and branches."""
    from fusion.phantoms.abdomen import make_abdomen_case
    from fusion.pointsets import surface_points

    case = make_abdomen_case(int(seed), 0.0, "small")
    pts = surface_points(case.ct_vessel_mask(), name="CT vessel mask")
    segs = np.asarray(case.vessel_segments_ct, float)
    seg_branch, bif, roots = _branches(segs)
    nearest = np.concatenate([np.argmin(_segment_distance(pts[i:i + 1000], segs), axis=1)
                              for i in range(0, len(pts), 1000)])
    density = len(pts) / float(_surface_area(segs).sum())
    return VesselTree(pts, seg_branch[nearest], bif, segs[roots, 0:3],
                      np.array([_unit(s[3:6] - s[0:3]) for s in segs[roots]]),
                      segs[roots, 6].copy(), density, "abdomen")


def coral_tree(seed: int = 0, density: float = 0.6) -> VesselTree:
    """A random-walk branching tree of tubes, independent of the abdomen's (see the module doc)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 16]))
    semi = np.array([75.0, 60.0, 50.0])
    root = np.array([0.0, 0.0, -0.8 * semi[2]])
    rows = []
    stack = [(root, _unit([0.2, 0.1, 1.0] + rng.normal(0, 0.1, 3)), rng.uniform(5.0, 6.0), 0)]
    while stack and len(rows) < 3000:
        p, d, r, depth = stack.pop()
        length = rng.uniform(15.0, 30.0) * (1.0 + r / 4.0) * 0.6 + 6.0
        n_steps = max(int(math.ceil(length / 6.0)), 1)
        r_end = 0.95 * r
        r_prev = r
        for k in range(n_steps):
            d = _unit(d + 0.08 * _perpendicular(d, rng))
            q = p + (length / n_steps) * d
            if np.sum((q / semi) ** 2) > 1.0:  # turn back towards the centre
                d = _unit(d - 0.8 * _unit(q / semi**2))
                q = p + (length / n_steps) * d
            r_next = r + (r_end - r) * (k + 1) / n_steps
            rows.append([*p, *q, r_prev, r_next])
            p, r_prev = q, r_next
        if depth >= 9 or np.sum((p / semi) ** 2) > 1.2:
            continue
        asym = rng.uniform(0.6, 1.0)
        r1 = r_end / (1.0 + asym**3) ** (1.0 / 3.0)
        n = _perpendicular(d, rng)
        t1, t2 = np.radians(rng.uniform(25, 45)), np.radians(rng.uniform(40, 75))
        for rc, dc in ((r1, math.cos(t1) * d + math.sin(t1) * n),
                       (asym * r1, math.cos(t2) * d - math.sin(t2) * n)):
            if rc >= 0.9:
                stack.append((p.copy(), _unit(dc), rc, depth + 1))
    segs = np.array(rows)
    seg_branch, bif, roots = _branches(segs)
    pts, idx = _sample_tubes(segs, density, rng)
    return VesselTree(pts, seg_branch[idx], bif, segs[roots, 0:3],
                      np.array([_unit(s[3:6] - s[0:3]) for s in segs[roots]]),
                      segs[roots, 6].copy(), density, "coral")


def _random_rotation(angle: float, rng: np.random.Generator) -> np.ndarray:
    axis = _unit(rng.normal(size=3))
    return tf.transform_from_rotvec([0.0, 0.0, 0.0, *(angle * axis)])[:3, :3]


def draw_start(rng: np.random.Generator, max_deg: float, max_mm: float
               ) -> tuple[float, np.ndarray, np.ndarray]:
    """A start's error: angle (rad) uniform up to ``max_deg``, a shift (mm) of uniform length up
    to ``max_mm`` in a random direction, and the rotation by that angle about a random axis."""
    angle = rng.uniform(0.0, np.radians(max_deg))
    shift = rng.uniform(0.0, max_mm) * _unit(rng.normal(size=3))
    return angle, shift, _random_rotation(angle, rng)


def _place_field(pts: np.ndarray, overlap: float, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
    """A box (``ct_from_us``, size) holding ``overlap`` of ``pts``, by bisection on its scale."""
    centroid = pts.mean(axis=0)
    near = np.argsort(np.linalg.norm(pts - centroid, axis=1))[: max(len(pts) // 3, 1)]
    centre = pts[rng.choice(near)]
    beam = _unit(rng.normal(size=3))
    lateral = _perpendicular(beam, rng)
    rot = np.column_stack([lateral, beam, np.cross(lateral, beam)])
    lo, hi = 0.0, 4.0 * float(np.ptp(pts, axis=0).max())
    for _ in range(60):
        s = 0.5 * (lo + hi)
        size = s * _ASPECT
        ct_from_us = tf.make_transform(rot, centre - rot @ np.array([0.0, size[1] / 2, 0.0]))
        frac = _inside_box(tf.apply(tf.invert(ct_from_us), pts), size).mean()
        if abs(frac - overlap) <= 0.005:
            break
        lo, hi = (s, hi) if frac < overlap else (lo, s)
    return ct_from_us, size


def _tube(a, b, r, density, rng) -> np.ndarray:
    return _sample_tubes(np.array([[*a, *b, r, r]], float), density, rng)[0]


def _ct_only(tree: VesselTree, rng: np.random.Generator) -> np.ndarray:
    """A cava-like tube beside the largest root and a portal-trunk-like extension of it."""
    i = int(np.argmax(tree.root_radii))
    root, d, r = tree.roots[i], tree.root_directions[i], tree.root_radii[i]
    trunk = _tube(root - 60.0 * d, root, 1.05 * r, tree.density, rng)
    side = _perpendicular(d, rng)
    r_cava = rng.uniform(10.0, 12.0)
    centre = root - (r + r_cava + 25.0) * d
    axis = _unit(np.cross(d, side))
    cava = _tube(centre - 70.0 * axis, centre + 70.0 * axis, r_cava, tree.density, rng)
    return np.vstack([trunk, cava])


def _check_fraction(value, name: str, lo: float, hi: float) -> float:
    v = float(value)
    if not lo <= v <= hi:
        raise ValueError(f"{name}: expected a fraction in [{lo}, {hi}], got {value!r}")
    return v


def make_vessel_pair(generator: str = "abdomen", overlap: float = 0.5, missing: float = 0.3,
                     clutter: float = 0.1, noise_mm=(0.4, 0.8, 0.4), max_start_deg: float = 20.0,
                     max_start_mm: float = 20.0, fixed_points: int = 2500,
                     moving_points: int = 1200, seed: int = 0,
                     tree: VesselTree | None = None) -> VesselPair:
    """One CT/US vessel point-set pair with its truth (see the module docstring).

    ``tree`` reuses a tree already made (its generator's name wins over
    ``generator``); else it is made from ``seed``. ``noise_mm`` is the noise
    std in the US frame (lateral, axial, elevation); ``moving_points``
    counts the tree and clutter points together.
    """
    if tree is None:
        if generator not in GENERATORS:
            raise ValueError(f"generator: expected one of {GENERATORS}, got {generator!r}")
        tree = abdomen_tree(seed + 3) if generator == "abdomen" else coral_tree(seed)
    overlap = _check_fraction(overlap, "overlap", 0.05, 0.95)
    missing = _check_fraction(missing, "missing", 0.0, 0.8)
    clutter = _check_fraction(clutter, "clutter", 0.0, 0.5)
    noise = np.asarray(noise_mm, float)
    if noise.shape != (3,) or np.any(noise < 0) or not np.all(np.isfinite(noise)):
        raise ValueError(f"noise_mm: expected three non-negative stds, got {noise_mm!r}")
    if not (0 <= max_start_deg <= 90 and 0 <= max_start_mm):
        raise ValueError(f"max_start_deg / max_start_mm: expected 0-90 degrees and >= 0 mm, got "
                         f"{max_start_deg!r}, {max_start_mm!r}")
    for name, n in (("fixed_points", fixed_points), ("moving_points", moving_points)):
        if not isinstance(n, int | np.integer) or n < 10:
            raise ValueError(f"{name}: expected an integer of at least 10, got {n!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 16, 1]))
    ct_from_us, size = _place_field(tree.points, overlap, rng)
    us_from_ct = tf.invert(ct_from_us)
    inside = _inside_box(tf.apply(us_from_ct, tree.points), size)
    pool = rng.permutation(len(tree.points))
    ct_pool, us_pool = pool[: len(pool) // 2], pool[len(pool) // 2:]

    # CT: the whole tree and the CT-only structures outside the field.
    extra = _ct_only(tree, rng)
    extra = extra[~_inside_box(tf.apply(us_from_ct, extra), size)]
    n_extra = min(len(extra), int(round(fixed_points * len(extra)  # at the tree's density
                                        / (len(extra) + len(tree.points)))))
    ct_tree = tree.points[rng.choice(ct_pool, min(fixed_points - n_extra, len(ct_pool)),
                                     replace=False)]
    fixed = np.vstack([ct_tree, extra[rng.choice(len(extra), n_extra, replace=False)]])
    fixed_ct_only = np.r_[np.zeros(len(ct_tree), bool), np.ones(n_extra, bool)]

    # US: the tree in the field, whole branches removed.
    seen = us_pool[inside[us_pool]]
    labels, counts = np.unique(tree.branch[seen], return_counts=True)
    target, tol = missing * len(seen), 0.01 * len(seen)
    removed, gone = 0, []
    for j in rng.permutation(len(labels)):
        if removed >= target - tol:
            break
        if removed + counts[j] <= target + tol:
            removed += counts[j]
            gone.append(labels[j])
    kept = seen[~np.isin(tree.branch[seen], gone)]
    n_clutter = int(round(clutter * moving_points))
    kept = kept[rng.choice(len(kept), min(moving_points - n_clutter, len(kept)), replace=False)]
    n_clutter = int(round(clutter / (1.0 - clutter) * len(kept)))
    eps = rng.normal(size=(len(kept), 3)) * noise
    us_tree = tf.apply(us_from_ct, tree.points[kept]) + eps
    junk = (rng.uniform(size=(n_clutter, 3)) - [0.5, 0.0, 0.5]) * size
    moving = np.vstack([us_tree, junk])
    is_clutter = np.r_[np.zeros(len(kept), bool), np.ones(n_clutter, bool)]

    # Landmarks: bifurcations in the field (at most 10) and three targets in its core.
    bif = tree.bifurcations[_inside_box(tf.apply(us_from_ct, tree.bifurcations), size)]
    bif = bif[rng.permutation(len(bif))[:10]]
    core = (rng.uniform(size=(3, 3)) * 0.5 + [-0.25, 0.25, -0.25]) * size
    lm_fixed = np.vstack([bif, tf.apply(ct_from_us, core)])

    # Start: truth composed with a rotation about the moving centroid and a shift of it.
    angle, shift, rot = draw_start(rng, max_start_deg, max_start_mm)
    c = moving.mean(axis=0)
    start = ct_from_us @ tf.make_transform(rot, c + shift - rot @ c)
    return VesselPair(
        generator=tree.name, seed=int(seed), fixed=fixed, fixed_is_ct_only=fixed_ct_only,
        moving=moving, moving_is_clutter=is_clutter,
        moving_branch=np.r_[tree.branch[kept], -np.ones(n_clutter, int)],
        moving_noise=np.vstack([eps, np.zeros((n_clutter, 3))]), fixed_from_moving=ct_from_us,
        start=start, landmarks_fixed=lm_fixed, landmarks_moving=tf.apply(us_from_ct, lm_fixed),
        field_size_mm=size, overlap=float(inside.mean()),
        missing=float(1.0 - len(seen[~np.isin(tree.branch[seen], gone)]) / max(len(seen), 1)),
        missing_branches=len(gone) / max(len(labels), 1), clutter=float(is_clutter.mean()),
        noise_mm=noise, start_rotation_deg=float(np.degrees(angle)),
        start_translation_mm=float(np.linalg.norm(shift)))
