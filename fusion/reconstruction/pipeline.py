"""The femur reconstruction job of seed 002: denoise → align → segment → compound → mesh.

One robot-swept (or tracked) sequence in, one bone surface mesh out:

1. *prepare*: frames with a valid pose, cut to the imaging field (the
   scanner's black margins left out), reduced by averaging power over
   f×f pixels to about ``target_pixel_mm`` (seed 002 works on 720 × 576
   frames; the reduction keeps the Rayleigh scale, see
   :func:`~fusion.reconstruction.denoising.multilook`);
2. *denoise*: MAP–TV for Rayleigh speckle, warm-started slice to slice
   (:mod:`~fusion.reconstruction.denoising`);
3. *align*: NCC of consecutive slices (eq. 3), drift bounded
   (:mod:`~fusion.reconstruction.alignment`);
4. *segment*: the geometric active contour of eq. 4–5 carried slice to
   slice, then the echo ridge in each column and a partial-volume bone mask
   below it (:mod:`~fusion.reconstruction.segmentation`); or, on real B-mode
   whose shadow is not dark to the bottom of the frame (the contour's
   automatic start then finds nothing), the bone echo found by its shadow
   and its continuity across columns and frames, with a confidence per
   frame and the frames without visible bone skipped
   (:mod:`~fusion.reconstruction.bone_echo`);
5. *compound*: every pixel placed by the calibration chain (eq. 1–2:
   ``reference_from_image = reference_from_probe · probe_from_image``, with
   the alignment's in-plane correction) into a grid aligned with the sweep
   (:mod:`~fusion.reconstruction.compounding`);
6. *mesh*: marching cubes, smoothing, decimation, and the upper surface the
   probe saw (:mod:`~fusion.reconstruction.surface`).

Each stage is timed; ``progress(stage, done, total)`` is called as it goes.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from calib.io.atomic import atomic_path, atomic_write
from fusion.reconstruction.alignment import align_sweep, offset_transforms
from fusion.reconstruction.bone_echo import EchoSettings, detect_bone, imaging_field
from fusion.reconstruction.compounding import (
    VolumeGrid,
    compound,
    fill_holes,
)
from fusion.reconstruction.denoising import RayleighTVDenoiser, multilook
from fusion.reconstruction.segmentation import (
    ContourSettings,
    bone_mask_from_ridge,
    echo_ridge,
    initial_region,
    segment_stack,
)
from fusion.reconstruction.surface import (
    decimate_mesh,
    facing_surface,
    marching_cubes_mesh,
    mesh_picture,
    smooth_mesh,
    surface_distances,
    write_mesh,
)
from fusion.reconstruction.volume import image_to_reference

__all__ = [
    "STAGES",
    "FemurSettings",
    "FemurResult",
    "image_to_reference",
    "reconstruct_femur",
    "write_volume",
    "write_femur_outputs",
    "surface_errors",
    "settings_with",
]

STAGES = ("prepare", "denoise", "align", "segment", "compound", "mesh")
SEGMENTATIONS = ("auto", "contour", "echo")
Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class FemurSettings:
    """Settings of the job (defaults: the ones the benchmark measures)."""

    target_pixel_mm: float = 0.28
    reduce: int | None = None          # pixel reduction factor; None: from target_pixel_mm
    alpha: float = 0.7                 # TV weight of the MAP denoiser
    denoise_tol: float = 1e-2
    warm_start: bool = True
    align: bool = True                 # NCC alignment (off: trust the poses)
    max_shift_mm: float = 2.5          # largest slice-to-slice shift searched
    trend_slices: int = 20             # alignment: anatomy trend half-window (slices)
    contour: ContourSettings = field(default_factory=ContourSettings)
    init_box: tuple[float, float, float, float] | None = None   # first frame, original pixels
    segmentation: str = "auto"         # contour (eq. 4-5), echo (bone_echo), auto: see docstring
    echo: EchoSettings = field(default_factory=EchoSettings)
    crop_field: bool = True            # leave out the black margins beside the imaging field
    thickness_mm: float = 3.0          # bone mask below the surface
    voxel_mm: float = 0.3
    interpolation: str = "linear"
    smooth_iterations: int = 20
    decimate: float = 0.0
    upper_min_cos: float = 0.3
    intensity_volume: bool = False     # also compound the denoised slices
    device: str = "auto"

    def __post_init__(self):
        if self.target_pixel_mm <= 0 or self.voxel_mm <= 0 or self.thickness_mm <= 0:
            raise ValueError("settings: target_pixel_mm, voxel_mm and thickness_mm must be > 0")
        if self.reduce is not None and (int(self.reduce) != self.reduce or self.reduce < 1):
            raise ValueError(f"settings: reduce must be a positive integer, got {self.reduce}")
        if self.segmentation not in SEGMENTATIONS:
            raise ValueError(f"settings: segmentation must be one of {', '.join(SEGMENTATIONS)}, "
                             f"got {self.segmentation!r}")
        if self.max_shift_mm <= 0:
            raise ValueError(f"settings: max_shift_mm must be > 0, got {self.max_shift_mm}")


@dataclass
class FemurResult:
    """What a job produced; ``mesh`` is the whole isosurface, ``upper`` the visible part."""

    mesh: object
    upper: object
    fraction: sitk.Image
    intensity: sitk.Image | None
    offsets_mm: np.ndarray
    timings: dict[str, float]
    denoise_iterations: list[int]
    contour_iterations: list[int]
    frames_total: int
    frames_used: int
    slices_without_bone: int
    reduce: int
    beam_direction: np.ndarray
    preview: dict
    settings: FemurSettings
    segmentation: str = "contour"      # the method that ran
    frame_index: np.ndarray | None = None      # (n,) sequence index of each frame used
    found: np.ndarray | None = None            # (n,) bone seen in that frame
    confidence: np.ndarray | None = None       # (n,) echo confidence (echo method)
    surface_rows: np.ndarray | None = None     # (n, c) bone row (original pixels), NaN: none,
    surface_columns: np.ndarray | None = None  # (c,) at these original pixel columns
    reference_from_image: np.ndarray | None = None  # (n, 4, 4) with the alignment's correction

    @property
    def skipped_frames(self) -> list[int]:
        """Sequence indices of the frames in which no bone was seen (left out of the mesh)."""
        if self.found is None or self.frame_index is None:
            return []
        return [int(i) for i in self.frame_index[~self.found]]

    def summary(self) -> dict:
        return {
            "frames": self.frames_total,
            "frames_used": self.frames_used,
            "slices_without_bone": self.slices_without_bone,
            "segmentation": self.segmentation,
            "skipped_frames": self.skipped_frames,
            "confidence": None if self.confidence is None else
            [round(float(c), 4) for c in self.confidence],
            "reduce": self.reduce,
            "vertices": int(self.mesh.n_points),
            "triangles": int(self.mesh.n_cells),
            "upper_triangles": int(self.upper.n_cells),
            "seconds": {k: round(v, 3) for k, v in self.timings.items()},
            "seconds_per_slice": {k: round(v / max(self.frames_used, 1), 4)
                                  for k, v in self.timings.items()},
            "mean_denoise_iterations": float(np.mean(self.denoise_iterations)),
            "mean_contour_iterations": float(np.mean(self.contour_iterations)),
            "alignment_offset_mm_rms": np.sqrt(np.mean(self.offsets_mm ** 2, axis=0)).tolist(),
            "settings": _jsonable_settings(self.settings),
        }


def _jsonable_settings(settings: FemurSettings) -> dict:
    d = asdict(settings)
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def _notify(progress: Progress | None, stage: str, done: int, total: int) -> None:
    if progress is not None:
        progress(stage, done, total)


def _sweep_grid(m: np.ndarray, corners_px: list[np.ndarray], voxel: float,
                margin_vox: int = 2) -> VolumeGrid:
    """Grid aligned with the mean image axes, covering the given pixel corners of every frame."""
    eu = m[:, :3, 0].mean(axis=0)
    eu /= np.linalg.norm(eu)
    ev = m[:, :3, 1].mean(axis=0)
    ev -= eu * (ev @ eu)
    ev /= np.linalg.norm(ev)
    en = np.cross(eu, ev)
    d = np.stack([eu, ev, en], axis=1)
    # slice spacing along the normal: no gaps for a parallel sweep when dz ≥ it
    origins = m[:, :3, 3] @ en
    steps = np.abs(np.diff(np.sort(origins)))
    steps = steps[steps > 1e-6]
    dz = float(np.clip(np.median(steps), voxel, 4 * voxel)) if steps.size else voxel
    spacing = np.array([voxel, voxel, dz])
    pts = np.concatenate([(c @ mk[:3, :3].T + mk[:3, 3]) for c, mk in zip(corners_px, m,
                                                                         strict=True)])
    local = pts @ d
    lo = local.min(axis=0) - margin_vox * spacing
    hi = local.max(axis=0) + margin_vox * spacing
    size = np.floor((hi - lo) / spacing).astype(int) + 1
    return VolumeGrid(tuple(d @ lo), tuple(spacing), tuple(int(s) for s in size),
                      tuple(d.ravel()))


def _frame_corners(cols: int, rows: int, box=None) -> np.ndarray:
    u0, v0, u1, v1 = (0, 0, cols - 1, rows - 1) if box is None else box
    return np.array([[u0, v0, 0.0], [u1, v0, 0.0], [u0, v1, 0.0], [u1, v1, 0.0]])


def reconstruct_femur(seq, probe_from_image=None, reference: str = "Tracker",
                      settings: FemurSettings | None = None,
                      progress: Progress | None = None) -> FemurResult:
    """Run the whole job on a tracked sequence (see the module docstring)."""
    settings = settings or FemurSettings()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    # 1. prepare ------------------------------------------------------------------------------
    _notify(progress, "prepare", 0, 1)
    if seq.frames.ndim != 3:
        raise ValueError(f"sequence: expected greyscale frames (N, rows, cols), got shape "
                         f"{seq.frames.shape}")
    m_all, valid = image_to_reference(seq, probe_from_image, reference)
    idx = np.flatnonzero(valid)
    if idx.size < 2:
        raise ValueError(f"sequence: only {idx.size} frame(s) with a valid pose; need at least 2")
    m = m_all[idx]
    su = float(np.linalg.norm(m[0, :3, 0]))
    sv = float(np.linalg.norm(m[0, :3, 1]))
    if not (su > 0 and sv > 0):
        raise ValueError("image-to-probe: the pixel spacing (column norms) is zero")
    f = int(settings.reduce) if settings.reduce else max(
        1, int(round(settings.target_pixel_mm / min(su, sv))))
    u0, v0 = 0, 0
    raw = seq.frames[idx]
    if settings.crop_field:
        u0, v0, u1, v1 = imaging_field(raw)
        raw = raw[:, v0:v1 + 1, u0:u1 + 1]
    frames = multilook(raw, f)
    n, rows, cols = frames.shape
    reduced_to_full = np.eye(4)
    reduced_to_full[0, 0] = reduced_to_full[1, 1] = f
    reduced_to_full[0, 3] = (f - 1) / 2.0 + u0
    reduced_to_full[1, 3] = (f - 1) / 2.0 + v0
    timings["prepare"] = time.perf_counter() - t0
    _notify(progress, "prepare", 1, 1)

    # 2. denoise ------------------------------------------------------------------------------
    t = time.perf_counter()
    den = RayleighTVDenoiser(alpha=settings.alpha, tol=settings.denoise_tol,
                             warm_start=settings.warm_start)
    denoised = den.denoise_stack(frames, lambda k: _notify(progress, "denoise", k + 1, n))
    timings["denoise"] = time.perf_counter() - t

    # 3. align --------------------------------------------------------------------------------
    t = time.perf_counter()
    _notify(progress, "align", 0, 1)
    pix_mm = min(su, sv) * f
    max_shift = max(2, int(np.ceil(settings.max_shift_mm / pix_mm)))
    max_shift = min(max_shift, (min(rows, cols) - 5) // 2)
    alignment = align_sweep(denoised, max_shift, settings.trend_slices)
    if not settings.align:
        alignment.offsets_px[:] = 0.0
    offsets_full = alignment.offsets_px * f
    timings["align"] = time.perf_counter() - t
    _notify(progress, "align", 1, 1)

    # 4. segment ------------------------------------------------------------------------------
    t = time.perf_counter()
    init = None
    if settings.init_box is not None:
        b = np.asarray(settings.init_box, dtype=np.float64)
        init = (b - (f - 1) / 2.0) / f - np.array([u0, v0, u0, v0]) / f
    method = _segmentation_method(settings, denoised[0], pix_mm)
    confidence = None
    if method == "contour":
        masks, contour_its = segment_stack(denoised, init, alignment.consecutive_px,
                                           settings.contour,
                                           lambda k: _notify(progress, "segment", k + 1, n))
        ridges = np.stack([echo_ridge(denoised[k], masks[k]) for k in range(n)])
    else:
        det = detect_bone(denoised, pix_mm, settings.echo)
        ridges, confidence, contour_its = det.rows, det.confidence, [0] * n
        v = np.arange(rows)[:, None]
        masks = np.isfinite(ridges)[:, None, :] & (v[None] >= np.nan_to_num(ridges)[:, None, :])
        _notify(progress, "segment", n, n)
    thickness_px = settings.thickness_mm / (sv * f)
    bone = np.zeros((n, rows, cols), dtype=np.float32)
    boxes = []
    no_bone = 0
    for k in range(n):
        ridge = ridges[k]
        bone[k] = bone_mask_from_ridge(ridge, (rows, cols), thickness_px)
        ok = np.isfinite(ridge)
        if not ok.any():
            no_bone += 1
            boxes.append(None)
            continue
        us = np.flatnonzero(ok)
        boxes.append((us.min() - 1, np.nanmin(ridge) - 1, us.max() + 1,
                      min(rows - 1, np.nanmax(ridge) + thickness_px + 1)))
    if no_bone == n:
        raise ValueError(f"segmentation: no bone surface found in any of the {n} frames tried "
                         f"({method}); is there bone with an acoustic shadow in the sweep?")
    timings["segment"] = time.perf_counter() - t

    # 5. compound -----------------------------------------------------------------------------
    t = time.perf_counter()
    _notify(progress, "compound", 0, 1)
    ref_from_reduced = m @ offset_transforms(offsets_full) @ reduced_to_full
    have = [k for k in range(n) if boxes[k] is not None]
    grid = _sweep_grid(ref_from_reduced[have], [_frame_corners(cols, rows, boxes[k])
                                                for k in have], settings.voxel_mm)
    # frames where no bone was seen are left out, not compounded as "no bone here"
    frac, weight = compound(bone[have], ref_from_reduced[have], grid, settings.interpolation,
                            device=settings.device)
    frac = fill_holes(frac, weight, max_radius=2)
    fraction = grid.image(frac.astype(np.float32))
    intensity = None
    if settings.intensity_volume:
        igrid = _sweep_grid(ref_from_reduced, [_frame_corners(cols, rows)] * n,
                            settings.voxel_mm)
        vol, w = compound(denoised, ref_from_reduced, igrid, settings.interpolation,
                          device=settings.device)
        intensity = igrid.image(np.clip(np.rint(vol), 0, 255).astype(np.uint8))
    timings["compound"] = time.perf_counter() - t
    _notify(progress, "compound", 1, 1)

    # 6. mesh ---------------------------------------------------------------------------------
    t = time.perf_counter()
    _notify(progress, "mesh", 0, 1)
    mesh = marching_cubes_mesh(frac, grid, 0.5)
    mesh = smooth_mesh(mesh, settings.smooth_iterations)
    mesh = decimate_mesh(mesh, settings.decimate)
    beam = m[:, :3, 1].mean(axis=0)
    beam /= np.linalg.norm(beam)
    upper = facing_surface(mesh, -beam, settings.upper_min_cos)
    timings["mesh"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    _notify(progress, "mesh", 1, 1)

    mid = n // 2
    preview = {"index": int(idx[mid]), "raw": frames[mid], "denoised": denoised[mid],
               "mask": masks[mid], "ridge": ridges[mid],
               "consecutive_px": alignment.consecutive_px, "pixel_mm": pix_mm}
    found = np.isfinite(ridges).any(axis=1)
    return FemurResult(mesh=mesh, upper=upper, fraction=fraction, intensity=intensity,
                       offsets_mm=offsets_full * np.array([su, sv]), timings=timings,
                       denoise_iterations=den.iterations, contour_iterations=contour_its,
                       frames_total=len(seq), frames_used=int(n), slices_without_bone=no_bone,
                       reduce=f, beam_direction=beam, preview=preview, settings=settings,
                       segmentation=method, frame_index=idx, found=found, confidence=confidence,
                       surface_rows=ridges * f + (f - 1) / 2.0 + v0,
                       surface_columns=np.arange(cols) * f + (f - 1) / 2.0 + u0,
                       reference_from_image=m @ offset_transforms(offsets_full))


def _segmentation_method(settings: FemurSettings, first, pixel_mm: float) -> str:
    """``auto``: seed 002's contour where it has a start: an init box, or its automatic start
    (an echo over a shadow dark to the bottom of the frame) covering at least 70 % of the
    columns where the echo detection sees bone in the first frame; else the echo detection."""
    if settings.segmentation != "auto":
        return settings.segmentation
    if settings.init_box is not None:
        return "contour"
    try:
        start = initial_region(first).any(axis=0)
    except ValueError:
        return "echo"
    try:
        seen = np.isfinite(detect_bone(first[None], pixel_mm, settings.echo).rows[0])
    except ValueError:
        return "contour"          # no echo in the first frame either: the contour's start
    return "contour" if np.count_nonzero(start & seen) >= 0.7 * np.count_nonzero(seen) \
        else "echo"


VOLUME_SUFFIXES = (".nrrd", ".nhdr", ".mha", ".mhd", ".nii", ".nii.gz")


def write_volume(path, image: sitk.Image) -> Path:
    """Write a volume through SimpleITK (format from the name), atomically."""
    path = Path(path)
    if not any(path.name.lower().endswith(s) for s in VOLUME_SUFFIXES):
        raise ValueError(f"{path}: volume file must end in {', '.join(VOLUME_SUFFIXES)}")
    with atomic_path(path) as tmp:
        sitk.WriteImage(image, str(tmp), True)
    return path


def _report_figure(result: FemurResult, path: Path) -> None:
    # A Figure of its own, not pyplot: no backend switch, no global state for callers
    # (a notebook keeps showing its figures).
    from matplotlib.figure import Figure

    p = result.preview
    fig = Figure(figsize=(14, 8))
    ax = fig.add_subplot(2, 3, 1)
    ax.imshow(p["raw"], cmap="gray")
    ax.set_title(f"slice {p['index']} (reduced ×{result.reduce})")
    ax = fig.add_subplot(2, 3, 2)
    ax.imshow(p["denoised"], cmap="gray")
    ax.set_title(f"MAP–TV denoised ({np.mean(result.denoise_iterations):.0f} it/slice)")
    ax = fig.add_subplot(2, 3, 3)
    ax.imshow(p["denoised"], cmap="gray")
    ax.contour(p["mask"], [0.5], colors="r", linewidths=0.8)
    ax.plot(np.arange(len(p["ridge"])), p["ridge"], "c-", lw=1.0)
    ax.set_title("active contour (red), bone surface (cyan)" if result.segmentation == "contour"
                 else f"bone echo (cyan), found on {int(result.found.sum())} of "
                 f"{result.frames_used} frames")
    ax = fig.add_subplot(2, 3, 4)
    ax.plot(result.offsets_mm[:, 0], label="lateral")
    ax.plot(result.offsets_mm[:, 1], label="depth")
    ax.set_xlabel("slice")
    ax.set_ylabel("removed offset (mm)")
    ax.legend()
    ax.set_title("alignment (NCC, detrended)")
    ax = fig.add_subplot(2, 3, 5, projection="3d")
    mesh_picture(ax, result.mesh, title=f"surface ({result.mesh.n_cells} triangles)",
                 towards=-result.beam_direction)
    ax = fig.add_subplot(2, 3, 6)
    names = [k for k in STAGES if k in result.timings]
    ax.barh(names, [result.timings[k] for k in names])
    ax.set_xlabel("seconds")
    ax.set_title(f"stages: {result.timings['total']:.1f} s for {result.frames_used} slices")
    fig.subplots_adjust(left=0.05, right=0.98, top=0.95, bottom=0.07, wspace=0.25, hspace=0.3)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=72, format="png")


def write_femur_outputs(result: FemurResult, mesh_path=None, volume_path=None, report_path=None,
                        json_path=None, extra: dict | None = None) -> dict[str, Path]:
    """Write whichever outputs are named; each atomically. Returns what was written."""
    out = {}
    if mesh_path is not None:
        out["mesh"] = write_mesh(mesh_path, result.mesh)
    if volume_path is not None:
        image = result.intensity if result.intensity is not None else result.fraction
        out["volume"] = write_volume(volume_path, image)
    if report_path is not None:
        report_path = Path(report_path)
        if report_path.suffix.lower() != ".png":
            raise ValueError(f"{report_path}: the report is a PNG picture (.png)")
        _report_figure(result, report_path)
        out["report"] = report_path
    if json_path is not None:
        doc = result.summary()
        doc["files"] = {k: str(v) for k, v in out.items()}
        doc.update(extra or {})
        with atomic_write(json_path) as fh:
            json.dump(doc, fh, indent=2)
        out["json"] = Path(json_path)
    return out


def surface_errors(upper, truth, visible_points=None) -> dict:
    """Distances (mm) of the rebuilt upper surface to the true surface, and back.

    ``mean``/``p95``/``max``: every vertex of ``upper`` to the true mesh;
    with ``visible_points`` (true surface points the probe could see),
    ``coverage_1mm`` is the fraction of them within 1 mm of ``upper`` and
    ``truth_to_recon_mean`` their mean distance.
    """
    if upper.n_points == 0:
        raise ValueError("upper surface: empty, nothing to score")
    d = surface_distances(upper, truth)
    out = {"mean": float(d.mean()), "p95": float(np.percentile(d, 95)), "max": float(d.max()),
           "vertices": int(d.size)}
    if visible_points is not None and len(visible_points):
        back = surface_distances(visible_points, upper)
        out["coverage_1mm"] = float(np.mean(back <= 1.0))
        out["truth_to_recon_mean"] = float(back.mean())
    return out


def settings_with(settings: FemurSettings | None = None, **changes) -> FemurSettings:
    """A copy of ``settings`` (or the defaults) with some fields changed."""
    return replace(settings or FemurSettings(), **changes)
