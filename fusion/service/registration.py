"""The registration the service calls for each frame: a small interface and its MRF implementation.

The service needs one thing from the 2D US – 3D US registration: given a
frame's pixels, its pixel spacing and a warm-start ``us2d_from_us3d``, the
registered ``us2d_from_us3d`` and its similarity. :data:`RegisterFn` is that
callable (it may add a third item, a dict of details); anything with the
same signature can stand in, e.g. a GPU build or a learned model.

:class:`SliceRegistration` is the real one: seed 003's MRF search
(§IV-C, Algorithm 1) as :func:`fusion.mrf.register_slice` implements it,
with the volume's pyramid built once (:func:`fusion.slicing.volume_pyramid`)
so that each frame only builds its own. Its settings are the session's
``registration`` section: ``preset`` (``fast`` or ``paper``), or a custom
search given by ``labels``, ``shrink`` and ``levels`` (a list of
:class:`fusion.mrf.LevelSettings` fields); ``similarity`` (``ssd``/``ncc``),
``max_motion`` (the prior: rotation rad, translation mm), ``seed``,
``device``; ``max_cost``, when set, refuses a result whose similarity cost is
higher (the frame gets an error and the warm start is kept); ``threads``, the
torch CPU threads of one registration (default 1: on a machine whose cores
are shared with 3D Slicer, PLUS or other jobs, torch's spinning intra-op
threads made the ``fast`` preset about three times slower with 2 threads than
with 1 in our measurements; 0 keeps torch's default).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import SimpleITK as sitk
import torch

from fusion import mrf

__all__ = ["RegisterFn", "REGISTRATION_KEYS", "search_settings", "SliceRegistration"]

RegisterFn = Callable[[np.ndarray, tuple[float, float], np.ndarray], tuple]
REGISTRATION_KEYS = ("preset", "labels", "shrink", "levels", "similarity", "max_motion", "seed",
                     "device", "max_cost", "threads")


def search_settings(settings: dict) -> mrf.SearchSettings:
    """The :class:`fusion.mrf.SearchSettings` a ``registration`` section describes."""
    unknown = sorted(set(settings) - set(REGISTRATION_KEYS))
    if unknown:
        raise ValueError(f"settings registration: unknown key(s) {', '.join(unknown)} (expected "
                         f"{', '.join(REGISTRATION_KEYS)})")
    threads = settings.get("threads", 1)
    if not isinstance(threads, int) or isinstance(threads, bool) or threads < 0:
        raise ValueError(f"settings registration.threads: expected an integer >= 0, got "
                         f"{threads!r}")
    levels = settings.get("levels")
    if levels is None:
        preset = settings.get("preset", "fast")
        if preset not in mrf.PRESETS:
            raise ValueError(f"settings registration.preset: expected one of "
                             f"{sorted(mrf.PRESETS)} or a custom 'levels' list, got {preset!r}")
        return mrf.PRESETS[preset].check()
    if not isinstance(levels, list) or not levels:
        raise ValueError("settings registration.levels: expected a non-empty list of levels")
    built = []
    for i, lv in enumerate(levels):
        try:
            built.append(mrf.LevelSettings(**lv))
        except TypeError as exc:
            raise ValueError(f"settings registration.levels[{i}]: {exc}") from None
    return mrf.SearchSettings(str(settings.get("preset", "custom")),
                              labels=int(settings.get("labels", 5)),
                              shrink=float(settings.get("shrink", 0.1)),
                              levels=tuple(built)).check()


class SliceRegistration:
    """``(pixels, spacing, us2d_from_us3d_init) → (us2d_from_us3d, cost, details)`` by MRF search.

    ``fan`` is the ultrasound fan mask of the live frames (rows, columns; True
    inside), or None for every pixel; ``ignore_zero`` also leaves out pixels
    that are exactly 0 (frames black outside their fan).
    """

    def __init__(self, volume: sitk.Image, settings: dict, fan=None, ignore_zero: bool = False):
        self.search = search_settings(settings)
        self.similarity = settings.get("similarity", "ssd")
        if self.similarity not in mrf.SIMILARITIES:
            raise ValueError(f"settings registration.similarity: expected one of "
                             f"{mrf.SIMILARITIES}, got {self.similarity!r}")
        self.max_motion = settings.get("max_motion", mrf.DEFAULT_MAX_MOTION)
        self.seed = int(settings.get("seed", 0))
        self.threads = int(settings.get("threads", 1))
        max_cost = settings.get("max_cost")
        self.max_cost = None if max_cost is None else float(max_cost)
        self.fan = None if fan is None else np.asarray(fan, dtype=bool)
        self.ignore_zero = bool(ignore_zero)
        self.pyramid = mrf.prepare_volume(volume, self.search, settings.get("device", "auto"))

    def _mask(self, pixels: np.ndarray):
        mask = self.fan
        if mask is not None and mask.shape != pixels.shape:
            raise ValueError(f"us2d: frame of {pixels.shape[1]}×{pixels.shape[0]} pixels, the "
                             f"fan mask is {mask.shape[1]}×{mask.shape[0]}")
        if self.ignore_zero:
            nonzero = pixels != 0
            mask = nonzero if mask is None else mask & nonzero
        return mask

    def __call__(self, pixels, spacing, us2d_from_us3d_init):
        pixels = np.asarray(pixels)
        before = torch.get_num_threads()
        if self.threads:  # per calling thread (OpenMP), restored after
            torch.set_num_threads(self.threads)
        try:
            result = mrf.register_slice(self.pyramid, pixels, spacing, us2d_from_us3d_init,
                                        preset=self.search, similarity=self.similarity,
                                        mask=self._mask(pixels), max_motion=self.max_motion,
                                        seed=self.seed)
        finally:
            torch.set_num_threads(before)
        cost = float(result.similarity_after)
        if not math.isfinite(cost):
            raise ValueError("registration: the registered slice leaves the 3D US volume "
                             f"(overlap {100 * result.overlap_after:.0f}%)")
        if self.max_cost is not None and cost > self.max_cost:
            raise ValueError(f"registration: {self.similarity} cost {cost:.4g} is above the "
                             f"session's max_cost {self.max_cost:.4g}; result refused")
        details = {"similarity": self.similarity, "cost_before": float(result.similarity_before),
                   "overlap": float(result.overlap_after), "iterations": result.iterations,
                   "refine_iterations": result.refine_iterations, "preset": result.preset,
                   "device": result.device}
        return result.us2d_from_us3d, cost, details
