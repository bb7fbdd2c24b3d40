"""Search settings of the 2D US – 3D US registration (seed 003 §IV-C, Algorithm 1).

:class:`LevelSettings` holds one pyramid level's parameters of Algorithm 1
(label radii ρ, iterations N, patience C) and of the additions of the ``fast``
preset (pixel subsets, the screen of the prior box, Levenberg–Marquardt steps,
hypotheses kept); :class:`SearchSettings` a whole search (labels per node
``k``, shrink λ, the levels); :data:`PRESETS` the named searches ``paper``
and ``fast`` (see :mod:`fusion.mrf`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from fusion import slicing
from fusion.choices import DEFAULT_MAX_MOTION, SIMILARITIES, SLICE_PRESETS

__all__ = [
    "LevelSettings",
    "SearchSettings",
    "PRESETS",
    "SIMILARITIES",
    "MAX_LABELS",
    "DEFAULT_MAX_MOTION",
    "resolve_settings",
    "with_levels",
]

MAX_LABELS = 11  # k⁶ labellings are enumerated: 11⁶ ≈ 1.8 million
# SIMILARITIES and the prior's DEFAULT_MAX_MOTION are fusion.choices' (the command line shows
# them without loading torch)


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
    ``jacobian``: the Levenberg–Marquardt steps' Jacobian, ``"central"``
    differences (12 probe slices a step), ``"forward"`` (6) or ``"analytic"``
    (the volume's gradient, :mod:`fusion.mrf.jacobian`); ``step_tolerance``: a
    hypothesis stops once a step moves no parameter by more than this fraction
    of its difference step (half a voxel in translation, as much at the image's
    mean radius in rotation). ``screen_pixels``: the screen first scores every
    candidate on about this many of the level's pixels (every k-th) and only
    its ``screen_keep`` best on all of them (None: every candidate on all).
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
    jacobian: str = "central"
    step_tolerance: float = 0.05
    screen_pixels: int | None = None
    screen_keep: int = 512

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
    # Cost bound (issue 21): an image of more pixels than this is first reduced by the
    # smallest integer factor that brings it under (None: never, as the paper), but never to
    # pixels coarser than the volume's finest voxel; the last level's hypotheses are judged
    # on at most judge_pixels fan pixels (None: every one).
    max_image_pixels: int | None = None
    judge_pixels: int | None = None
    similarity: str = "ssd"  # used where register_slice is given none (paper: eq. 5's SSD)
    # the start's own line of descent goes on to the next level even where the level's best
    # ``keep`` outrank it (one hypothesis more; False: the best only)
    carry_start: bool = False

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
        if self.similarity not in SIMILARITIES:
            raise ValueError(f"similarity: expected one of {SIMILARITIES}, got "
                             f"{self.similarity!r}")
        for label, v in (("max_image_pixels", self.max_image_pixels),
                         ("judge_pixels", self.judge_pixels)):
            if v is not None and (not isinstance(v, int | np.integer) or v < 16):
                raise ValueError(f"{label}: expected None or an integer of at least 16, got {v!r}")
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
            if lv.jacobian not in ("central", "forward", "analytic"):
                raise ValueError(f"{where}: jacobian must be 'central', 'forward' or "
                                 f"'analytic', got {lv.jacobian!r}")
            if not (math.isfinite(lv.step_tolerance) and lv.step_tolerance >= 0):
                raise ValueError(f"{where}: step_tolerance must be a non-negative number, "
                                 f"got {lv.step_tolerance}")
            if lv.screen_pixels is not None and (not isinstance(lv.screen_pixels, int | np.integer)
                                                 or lv.screen_pixels < 16):
                raise ValueError(f"{where}: screen_pixels must be None (all) or an integer of "
                                 f"at least 16, got {lv.screen_pixels!r}")
            if lv.screen_keep < lv.global_keep:
                raise ValueError(f"{where}: screen_keep ({lv.screen_keep}) must be at least "
                                 f"global_keep ({lv.global_keep})")
            if lv.pixels is not None and lv.pixels < 16:
                raise ValueError(f"{where}: pixels must be None (all) or at least 16, "
                                 f"got {lv.pixels}")
        return self


_PAPER_RADII = ((4, 0.2, 5.0), (2, 0.15, 3.0), (1, 0.1, 1.0))

_SEARCHES = {  # labels k, shrink λ and the levels of each preset
    "paper": {"labels": 5, "shrink": 0.1,
              "levels": tuple(LevelSettings(f, r, t, max_iterations=200, patience=30)
                              for f, r, t in _PAPER_RADII)},
    "fast": {"labels": 5, "shrink": 0.1,
             # the coarse levels' LM steps take the Jacobian from the volume's gradient
             # (§V-B, NCC: 39 of 45 against 35 with central differences, 0.64 s against
             # 0.94 s in one sitting); at full resolution central differences stay: the
             # gradient there gave the same 39 of 45 and 0.05 s less, but 26 instead of
             # 28 of the real bone's registrations (usnav bench slice-registration --suite)
             # the screen scores its 4,096 poses on 200 of the 800 pixels first and only its
             # best 512 on all 800: on 90 §V-B registrations, the real bone and the coarse
             # linear case the same end poses as scoring all 4,096 on 800, 0.1 s sooner
             "levels": (LevelSettings(8, 0.2, 5.0, max_iterations=0, pixels=800,
                                      refine_iterations=10, global_candidates=4096,
                                      global_keep=32, keep=8, jacobian="analytic",
                                      screen_pixels=200, screen_keep=512),
                        LevelSettings(4, 0.2, 5.0, max_iterations=0, pixels=2000,
                                      refine_iterations=10, keep=3, jacobian="analytic"),
                        LevelSettings(2, 0.15, 3.0, max_iterations=0, pixels=2000,
                                      refine_iterations=10, keep=2, jacobian="analytic"),
                        LevelSettings(1, 0.1, 1.0, max_iterations=0, pixels=8000,
                                      refine_iterations=10, keep=2)),
             # judged on every fan pixel: on the 45 §V-B registrations a 40,000-pixel
             # subset lost 2 successes (76 % against 80 %) and saved no time
             "max_image_pixels": 80_000, "judge_pixels": None,
             # the best across usnav bench slice-registration --suite (README)
             "similarity": "ncc"},
}
# the presets are the names of fusion.choices.SLICE_PRESETS (the command line lists them
# without loading torch), in its order
PRESETS: dict[str, SearchSettings] = {name: SearchSettings(name, **_SEARCHES[name])
                                      for name in SLICE_PRESETS}


def resolve_settings(preset) -> SearchSettings:
    """The checked :class:`SearchSettings` of a preset name or of a given search."""
    if isinstance(preset, SearchSettings):
        return preset.check()
    if preset not in PRESETS:
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {preset!r}")
    return PRESETS[preset].check()


def with_levels(preset: str, **changes) -> SearchSettings:
    """A preset with every level's fields changed, e.g. ``with_levels("paper", pixels=2000)``."""
    base = resolve_settings(preset)
    return replace(base, levels=tuple(replace(lv, **changes) for lv in base.levels))
