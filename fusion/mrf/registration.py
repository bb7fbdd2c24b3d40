"""Registration of a 2D US image to a 3D US volume (seed 003 §IV-C, Algorithm 1).

:func:`register_slice` finds the rigid ``us2d_from_us3d`` from a start (the
transform at the reference breath-hold), within the prior ``max_motion`` of
it: it runs the levels of a :class:`fusion.mrf.settings.SearchSettings` from
coarse to fine (:mod:`fusion.mrf.levels`), carries each level's best
hypotheses to the next, and picks among the last ones by the similarity on
every fan pixel at full resolution. :func:`prepare_volume` builds the 3D US
pyramid once per volume.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import SimpleITK as sitk

from calib import transforms as tf
from fusion import slicing
from fusion.mrf import local_ncc
from fusion.mrf.levels import _Problem, global_level, mrf_level, refine_many, search_frame
from fusion.mrf.pyramid import build_pyramid
from fusion.mrf.settings import DEFAULT_MAX_MOTION, SIMILARITIES, resolve_settings

__all__ = ["SliceRegistrationResult", "prepare_volume", "pyramid_factors", "register_slice",
           "image_reduction"]


def prepare_volume(volume: sitk.Image, preset="fast", device="auto") -> list:
    """The 3D US pyramid ``preset`` searches on (its factors and 1, its ``volume_axes``).

    Build it once per volume and pass it to :func:`register_slice` for every image.
    The levels are :func:`fusion.slicing.volume_pyramid`'s, computed in one
    strided pass per axis (:func:`fusion.mrf.pyramid.build_pyramid`).
    """
    settings = resolve_settings(preset)
    return build_pyramid(volume, pyramid_factors(settings), device, axes=settings.volume_axes)


def pyramid_factors(preset="fast") -> tuple[int, ...]:
    """The volume pyramid's reduction factors a preset searches on, coarse to fine, with 1."""
    settings = resolve_settings(preset)
    return tuple(sorted({lv.factor for lv in settings.levels} | {1}, reverse=True))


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


def image_reduction(shape, spacing, voxel, max_pixels: int | None) -> int:
    """The integer factor a search first reduces an image by (1: none; see ``max_image_pixels``).

    The smallest factor that brings ``rows × cols`` under ``max_pixels``, but
    no more than keeps the reduced pixel at most the volume's finest voxel.
    """
    if max_pixels is None:
        return 1
    rows, cols = shape
    need = math.ceil(math.sqrt(rows * cols / max_pixels))
    allowed = max(1, math.floor(min(voxel) / max(spacing) + 1e-9))
    return int(max(1, min(need, allowed)))


def _subsample(mask: np.ndarray, n: int | None, rng: np.random.Generator) -> np.ndarray:
    flat = np.flatnonzero(mask.reshape(-1))
    if n is None or n >= len(flat):
        return flat
    return np.sort(rng.choice(flat, size=int(n), replace=False))


def register_slice(volume, image, spacing=None, init=None, preset="fast",
                   similarity: str | None = None, mask=None, max_motion=DEFAULT_MAX_MOTION,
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
    bound). ``similarity``: ``"ssd"``, ``"ncc"`` or ``"lncc"``; None = the
    preset's own (paper: SSD, eq. 5; fast: NCC). ``seed`` draws the pixel
    subsets of presets that subsample.
    """
    start = time.perf_counter()
    settings = resolve_settings(preset)
    if similarity is None:
        similarity = settings.similarity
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
    # Cost bound: a large image is first reduced (its pixel (0, 0) then sits at ``offset``).
    base = image_reduction(pixels.shape, sp, by_factor[1].spacing, settings.max_image_pixels)
    offset = np.zeros(2)
    if base > 1:
        reduced = slicing.image_pyramid(pixels, sp, fan, (base,))[0]
        pixels, sp, fan = reduced.pixels, reduced.spacing, reduced.mask
        offset = np.asarray(reduced.origin)
    image_factor = {f: max(1, round(f / base)) for f in factors + (1,)}
    levels_2d = {lv.factor: lv for lv in slicing.image_pyramid(
        pixels, sp, fan, sorted(set(image_factor.values()), reverse=True))}
    lo, hi = para0 - bound, para0 + bound
    if settings.pivot == "fan":
        centre = np.append(levels_2d[1].points(np.flatnonzero(fan.reshape(-1))).mean(axis=0)
                           + offset, 0.0)
        anchor = search_frame(para0, centre)
    else:  # the parameters themselves: rotate about the us3d origin
        centre, anchor = para0[3:].copy(), np.zeros(3)
    z0 = np.concatenate([para0[:3], np.zeros(3)])

    def problem_at(factor: int, n_pixels: int | None) -> _Problem:
        img = levels_2d[image_factor[factor]]
        if similarity == "lncc":  # patches of 9 samples, as many samples in all
            idx = local_ncc.patch_indices(
                img.mask, None if n_pixels is None else max(2, n_pixels // local_ncc.PATCH),
                rng).reshape(-1)
        else:
            idx = _subsample(img.mask, n_pixels, rng)
        return _Problem(by_factor[factor], img.points(idx) + offset,
                        img.pixels.reshape(-1)[idx], similarity, settings.min_overlap, lo, hi,
                        centre, anchor)

    full = problem_at(1, settings.judge_pixels)
    before, overlap_before = (float(v[0]) for v in full.costs(z0[None]))
    if not math.isfinite(before):
        raise ValueError(
            f"us2d: at the initial pose only {100 * overlap_before:.0f}% of the fan's pixels "
            f"fall inside the volume (at least {100 * settings.min_overlap:.0f}% needed): the "
            "image misses the volume; check the initial transform")

    hypotheses = [z0.copy()]
    # with carry_start: where the start's own line of descent sits in hypotheses (else None)
    lineage: int | None = 0 if settings.carry_start else None
    iterations, refines, generations, slices, carried = [], [], [], [], []
    half_width = np.where(np.isfinite(bound), bound, np.repeat(DEFAULT_MAX_MOTION, 3))
    for lv in settings.levels:
        prob = problem_at(lv.factor, lv.pixels)
        n_mrf = n_ref = n_glob = 0
        found: list[tuple[np.ndarray, float]] = []
        descendant = None  # the start's line of descent after this level (its z)
        if lv.global_candidates > 0:
            # Candidates are scored by NCC: unlike a mean SSD it does not favour poses
            # whose overlap with the volume covers only the darker part of the image.
            scout = replace(prob, similarity="ncc")
            for i, z in enumerate(hypotheses):
                # Screened even where the start itself falls short of the overlap on this
                # level's pixels (a coarse volume is a little smaller than the full one).
                screened, n, steps, own = global_level(scout, z, scout.cost(z), lv,
                                                       half_width, rng)
                found += screened
                n_glob += n
                n_ref += steps
                if i == lineage and own is not None:
                    descendant = own[0]
            prob.slices += scout.slices
        else:
            found = list(zip(hypotheses, prob.costs(np.array(hypotheses))[0].tolist(),
                             strict=True))
            # A pixel subset can fall short of the overlap where all did not.
            live = [i for i, (_, cost) in enumerate(found) if math.isfinite(cost)]
            if lv.max_iterations > 0:
                for i in live:
                    z, cost, n = mrf_level(prob, *found[i], lv, settings.labels,
                                           settings.shrink)
                    found[i] = (z, cost)
                    n_mrf += n
            if lv.refine_iterations > 0 and live:
                refined = refine_many(prob, [found[i] for i in live], lv.refine_iterations,
                                      lv.jacobian, lv.step_tolerance)
                for i, (z, cost, n) in zip(live, refined, strict=True):
                    found[i] = (z, cost)
                    n_ref += n
            if lineage is not None and math.isfinite(found[lineage][1]):
                descendant = found[lineage][0]
        found.sort(key=lambda h: h[1])
        hypotheses = [z for z, _ in found[:lv.keep]]
        lineage = None
        if descendant is not None:
            lineage = next((i for i, z in enumerate(hypotheses) if z is descendant), None)
            if lineage is None:
                # the start's descendant goes on beside the level's best (issue 21: near
                # starts, a wider screen turns up false minima that outrank it at 1/8)
                hypotheses.append(descendant)
                lineage = len(hypotheses) - 1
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
                  "image_reduction": base, "judge_pixels": settings.judge_pixels,
                  "levels": [asdict(lv) for lv in settings.levels]})
