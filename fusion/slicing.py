"""Slices of a 3D volume on the plane of a 2D ultrasound image, batched, with masks and a pyramid.

Seed 003 §IV-C (Algorithm 1, eq. 5) compares the live 2D US image with the
slice ``para[I_3DUS]`` cut from the 3D US volume at the rigid transform
``us2d_from_us3d`` given by ``para = (rx, ry, rz, tx, ty, tz)`` (R = Rz·Rx·Ry,
then the translation; :func:`calib.transforms.transform_from_euler`). One MRF
iteration needs 265 such slices, so they are sampled in one batched call.

Frames:

- ``us3d`` is the volume's physical space as SimpleITK reads it: ``p =
  origin + direction · (spacing ⊙ index)``.
- ``us2d`` is the image plane in millimetres: origin at the centre of pixel
  (0, 0), x along columns, y along rows, z = x × y; a pixel (u, v) = (column,
  row) sits at ``(u·sx, v·sy, 0)``.

A pixel of the image maps to ``p = R⁻¹ (q − t)`` in the volume, which is an
affine function of (u, v), so each slice is one 3×3 matrix applied to the
homogeneous pixel coordinates, followed by trilinear interpolation with
``torch.nn.functional.grid_sample`` (it batches hundreds of planes in one
call, on CPU here and on a GPU where there is one; SimpleITK's ``Resample``
would need one call per plane). Only the batched Euler-to-matrix step is
written here, because :mod:`calib.transforms` builds one matrix at a time.
Pixels whose point lies outside the volume, or outside the ultrasound fan of
the 2D image, carry a ``False`` mask and are left out of the similarity
instead of counting as zeros. The minimum overlap (a quarter of the fan
pixels inside the volume) is ITK's long-standing rule for mean-squares
metrics ("too many samples map outside moving image buffer"), so a pose that
keeps only a sliver of the image inside the volume cannot win by averaging
over a few dark pixels.

The pyramid (seed 003 §V-B: sampling rates 1/4, 1/2, 1) smooths before it
subsamples: a Gaussian of σ = f/3 pixels per axis for a reduction by f (the
anti-alias filter of ``skimage.transform.pyramid_reduce``), by normalised
convolution inside the fan for the 2D image so the black outside the fan
does not bleed in, and SimpleITK's ``DiscreteGaussian`` + ``Resample`` for the
volume. Coarse pixel (0, 0) is centred on the fine pixels it averages, so a
level's pixels keep their exact place in ``us2d`` and the parameters mean the
same transform at every level.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk
import torch

from fusion import image_filters

__all__ = ["MIN_OVERLAP", "PYRAMID_FACTORS", "VolumeLevel", "ImageLevel", "resolve_device",
           "matrices_from_params", "check_volume", "check_image", "volume_level",
           "downsample_volume", "volume_pyramid", "image_pyramid", "fan_mask", "sample_slices",
           "slice_costs", "cut_slice"]

MIN_OVERLAP = 0.25
PYRAMID_FACTORS = (4, 2, 1)
_MAX_POINTS_PER_CALL = 1 << 21  # points sampled per grid_sample call (memory and cache)


def resolve_device(device="auto") -> torch.device:
    """``"auto"`` → CUDA when available, else CPU; anything else goes to :class:`torch.device`."""
    if isinstance(device, torch.device):
        return device
    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device: expected 'auto', 'cpu' or 'cuda[:N]', got {device!r}") from None


def matrices_from_params(params) -> np.ndarray:
    """(B, 4, 4) ``us2d_from_us3d`` for (B, 6) ``(rx, ry, rz, tx, ty, tz)``; R = Rz·Rx·Ry.

    The batched twin of :func:`calib.transforms.transform_from_euler` (a test
    checks they agree), so 265 parameter sets cost one numpy call.
    """
    p = np.asarray(params, dtype=np.float64)
    if p.ndim == 1:
        p = p[None]
    if p.ndim != 2 or p.shape[1] != 6:
        raise ValueError(f"params: expected (B, 6) values (rx, ry, rz, tx, ty, tz), "
                         f"got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("params: contains NaN or infinite values")
    cx, cy, cz = np.cos(p[:, 0]), np.cos(p[:, 1]), np.cos(p[:, 2])
    sx, sy, sz = np.sin(p[:, 0]), np.sin(p[:, 1]), np.sin(p[:, 2])
    out = np.zeros((p.shape[0], 4, 4))
    # Rz @ Rx @ Ry written out.
    out[:, 0, 0] = cz * cy - sz * sx * sy
    out[:, 0, 1] = -sz * cx
    out[:, 0, 2] = cz * sy + sz * sx * cy
    out[:, 1, 0] = sz * cy + cz * sx * sy
    out[:, 1, 1] = cz * cx
    out[:, 1, 2] = sz * sy - cz * sx * cy
    out[:, 2, 0] = -cx * sy
    out[:, 2, 1] = sx
    out[:, 2, 2] = cx * cy
    out[:, :3, 3] = p[:, 3:]
    out[:, 3, 3] = 1.0
    return out


@dataclass(frozen=True)
class VolumeLevel:
    """One pyramid level of the volume, ready for :func:`sample_slices`.

    ``data`` is (1, 1, nz, ny, nx) float32 on ``device``; ``norm_from_us3d``
    maps physical points to grid_sample's normalised coordinates (−1 and 1 at
    the centres of the first and last voxels), so a point is inside the
    volume exactly when all three lie in [−1, 1].
    """

    data: torch.Tensor
    norm_from_us3d: np.ndarray
    size: tuple[int, int, int]
    spacing: tuple[float, float, float]
    factor: int
    smoothing_mm: float = 0.0

    @property
    def key(self) -> tuple[int, float]:
        return (self.factor, self.smoothing_mm)

    @property
    def device(self) -> torch.device:
        return self.data.device


@dataclass(frozen=True)
class ImageLevel:
    """One pyramid level of the 2D image: pixels, fan mask and where pixel (0, 0) sits in us2d."""

    pixels: np.ndarray  # (rows, cols) float32
    mask: np.ndarray  # (rows, cols) bool: inside the fan
    spacing: tuple[float, float]  # (sx, sy) mm at this level
    origin: tuple[float, float]  # us2d position of this level's pixel (0, 0) centre, mm
    factor: int

    @property
    def shape(self) -> tuple[int, int]:
        return self.pixels.shape

    def points(self, flat_indices=None) -> np.ndarray:
        """(P, 2) us2d coordinates (mm) of the pixels at ``flat_indices`` (row-major), or all."""
        rows, cols = self.pixels.shape
        if flat_indices is None:
            flat_indices = np.arange(rows * cols)
        v, u = np.divmod(np.asarray(flat_indices), cols)
        return np.column_stack([self.origin[0] + u * self.spacing[0],
                                self.origin[1] + v * self.spacing[1]])


def check_volume(volume, name: str = "us3d") -> sitk.Image:
    """A 3D scalar SimpleITK image with finite voxels and at least two voxels per axis."""
    if not isinstance(volume, sitk.Image):
        raise ValueError(f"{name}: expected a SimpleITK image, got {type(volume).__name__}")
    if volume.GetDimension() != 3:
        raise ValueError(f"{name}: expected a 3D volume, got {volume.GetDimension()}D")
    if volume.GetNumberOfComponentsPerPixel() != 1:
        raise ValueError(f"{name}: expected scalar voxels, got "
                         f"{volume.GetNumberOfComponentsPerPixel()} components")
    if min(volume.GetSize()) < 2:
        raise ValueError(f"{name}: needs at least 2 voxels along each axis, got size "
                         f"{volume.GetSize()}")
    spacing = np.asarray(volume.GetSpacing())
    if not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
        raise ValueError(f"{name}: voxel spacing must be positive, got {tuple(spacing)}")
    if volume.GetPixelID() in (sitk.sitkFloat32, sitk.sitkFloat64):
        arr = sitk.GetArrayViewFromImage(volume)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: contains NaN or infinite voxels")
    return volume


def check_image(pixels, spacing, mask=None, name: str = "us2d"):
    """Validate a 2D image, its pixel spacing (sx, sy) in mm and optional fan mask.

    Returns ``(pixels float32, (sx, sy), mask bool)``; the mask defaults to
    every pixel. NaN pixels are an error, not something to mask silently.
    """
    arr = np.asarray(pixels)
    if arr.ndim == 3 and 1 in (arr.shape[0], arr.shape[-1]):
        arr = arr.reshape(arr.shape[1:] if arr.shape[0] == 1 else arr.shape[:-1])
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected a 2D image (rows, cols), got shape {arr.shape}")
    if min(arr.shape) < 8:
        raise ValueError(f"{name}: image of {arr.shape[1]}×{arr.shape[0]} pixels is too small "
                         "(at least 8 per axis)")
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        raise ValueError(f"{name}: expected real pixel values, got dtype {arr.dtype}")
    arr = arr.astype(np.float32)
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise ValueError(f"{name}: {bad} pixel(s) are NaN or infinite")
    sp = np.asarray(spacing, dtype=np.float64).reshape(-1)
    if sp.size == 1:
        sp = np.repeat(sp, 2)
    if sp.size != 2 or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise ValueError(f"{name} spacing: expected one or two positive numbers (mm), "
                         f"got {np.asarray(spacing).tolist()}")
    if mask is None:
        m = np.ones(arr.shape, dtype=bool)
    else:
        m = np.asarray(mask)
        if m.shape != arr.shape:
            raise ValueError(f"{name} mask: shape {m.shape} does not match the image {arr.shape}")
        m = m.astype(bool)
        if not m.any():
            raise ValueError(f"{name} mask: no pixel is inside the fan")
    return arr, (float(sp[0]), float(sp[1])), m


def _norm_from_physical(image: sitk.Image) -> np.ndarray:
    size = np.asarray(image.GetSize(), dtype=np.float64)
    spacing = np.asarray(image.GetSpacing(), dtype=np.float64)
    direction = np.asarray(image.GetDirection(), dtype=np.float64).reshape(3, 3)
    physical_from_index = np.eye(4)
    physical_from_index[:3, :3] = direction * spacing[None, :]
    physical_from_index[:3, 3] = image.GetOrigin()
    norm_from_index = np.eye(4)
    norm_from_index[:3, :3] = np.diag(2.0 / (size - 1.0))
    norm_from_index[:3, 3] = -1.0
    return norm_from_index @ np.linalg.inv(physical_from_index)


def volume_level(volume: sitk.Image, device="auto", factor: int = 1,
                 smoothing_mm: float = 0.0) -> VolumeLevel:
    """Move a (possibly downsampled) volume to ``device`` as float32 for sampling."""
    check_volume(volume)
    dev = resolve_device(device)
    arr = sitk.GetArrayFromImage(volume).astype(np.float32, copy=False)
    data = torch.from_numpy(np.ascontiguousarray(arr))[None, None].to(dev)
    return VolumeLevel(data=data, norm_from_us3d=_norm_from_physical(volume),
                       size=tuple(int(s) for s in volume.GetSize()),
                       spacing=tuple(float(s) for s in volume.GetSpacing()), factor=int(factor),
                       smoothing_mm=float(smoothing_mm))


def _sigmas(spacing, factor: int, smoothing_mm: float, axes=(0, 1, 2)) -> list[float]:
    """Gaussian σ (mm) per axis: the anti-alias σ = f/3 voxels, or ``smoothing_mm`` if larger.

    Axes not in ``axes`` are neither smoothed nor subsampled (σ = 0).
    """
    return [max(factor / 3.0 * s if factor > 1 else 0.0, float(smoothing_mm)) if k in axes
            else 0.0 for k, s in enumerate(spacing)]


def _check_axes(axes) -> tuple[int, ...]:
    out = tuple(sorted({int(a) for a in axes}))
    if not out or any(a not in (0, 1, 2) for a in out) or len(out) != len(tuple(axes)):
        raise ValueError(f"axes: expected distinct volume axes among 0, 1, 2, got {axes!r}")
    return out


def _check_level(factor, smoothing_mm) -> tuple[int, float]:
    f = int(factor)
    if f < 1 or f != factor:
        raise ValueError(f"factor: expected a positive integer, got {factor!r}")
    sm = float(smoothing_mm)
    if not (math.isfinite(sm) and sm >= 0):
        raise ValueError(f"smoothing_mm: expected a non-negative number, got {smoothing_mm!r}")
    return f, sm


def downsample_volume(volume: sitk.Image, factor: int, smoothing_mm: float = 0.0,
                      axes=(0, 1, 2)) -> sitk.Image:
    """Smooth (anti-alias σ = f/3 voxels, at least ``smoothing_mm``) and subsample by ``factor``.

    The physical frame is kept: coarse voxel 0 is centred on the fine voxels it averages.
    Only the volume axes in ``axes`` are smoothed and subsampled; ``(0, 1)`` keeps
    the elevation axis of a probe's volume (z) at full resolution, so a coarse
    slice near the z = 0 plane is not a thick slab.
    """
    check_volume(volume)
    f, sm = _check_level(factor, smoothing_mm)
    axes = _check_axes(axes)
    spacing = np.asarray(volume.GetSpacing())
    sigmas = _sigmas(spacing, f, sm, axes)
    if f == 1 and max(sigmas) == 0:
        return volume
    smooth = sitk.DiscreteGaussian(sitk.Cast(volume, sitk.sitkFloat32),
                                   [float(sg * sg) for sg in sigmas], 64, 0.01, True)
    if f == 1:
        return smooth
    size = np.asarray(volume.GetSize())
    steps = np.array([f if k in axes else 1 for k in range(3)])
    new_size = np.where(steps > 1, np.maximum(size // steps, 2), size)
    direction = np.asarray(volume.GetDirection()).reshape(3, 3)
    new_origin = np.asarray(volume.GetOrigin()) + direction @ ((steps - 1) / 2.0 * spacing)
    return sitk.Resample(smooth, [int(n) for n in new_size], sitk.Transform(),
                         sitk.sitkLinear, new_origin.tolist(), (steps * spacing).tolist(),
                         volume.GetDirection(), 0.0, sitk.sitkFloat32)


def volume_pyramid(volume: sitk.Image, factors=PYRAMID_FACTORS, device="auto",
                   smoothing_mm=None, axes=(0, 1, 2)) -> list[VolumeLevel]:
    """One :class:`VolumeLevel` per reduction factor (seed 003: 4, 2, 1).

    ``smoothing_mm``: None (anti-alias only) or one σ (mm) per factor;
    ``axes``: the volume axes reduced (:func:`downsample_volume`).
    """
    check_volume(volume)
    sms = [0.0] * len(factors) if smoothing_mm is None else list(smoothing_mm)
    if len(sms) != len(factors):
        raise ValueError(f"smoothing_mm: expected {len(factors)} values, got {len(sms)}")
    return [volume_level(downsample_volume(volume, f, sm, axes), device, f, sm)
            for f, sm in zip(factors, sms, strict=True)]


def image_pyramid(pixels, spacing, mask=None, factors=PYRAMID_FACTORS,
                  smoothing_mm=None) -> list[ImageLevel]:
    """One :class:`ImageLevel` per reduction factor, smoothed inside the fan before subsampling.

    ``smoothing_mm`` as for :func:`volume_pyramid`, so both images of a level
    carry the same physical blur.
    """
    arr, sp, m = check_image(pixels, spacing, mask)
    sms = [0.0] * len(factors) if smoothing_mm is None else list(smoothing_mm)
    if len(sms) != len(factors):
        raise ValueError(f"smoothing_mm: expected {len(factors)} values, got {len(sms)}")
    levels = []
    for factor, sm in zip(factors, sms, strict=True):
        f, sm = _check_level(factor, sm)
        sig_mm = _sigmas(sp, f, sm)
        if f == 1 and max(sig_mm) == 0:
            levels.append(ImageLevel(arr, m, sp, (0.0, 0.0), 1))
            continue
        sigma = (sig_mm[1] / sp[1], sig_mm[0] / sp[0])  # (rows, cols) in pixels
        rows, cols = max(arr.shape[0] // f, 2), max(arr.shape[1] // f, 2)
        rr = f * np.arange(rows) + (f - 1) / 2.0
        cc = f * np.arange(cols) + (f - 1) / 2.0
        # the fan's weight and the masked pixels, smoothed (zeros outside) and read at the centres
        w_c, n_c = image_filters.smooth_and_sample(
            np.stack([m, np.where(m, arr, 0.0)]).astype(np.float32), sigma, rr, cc)
        inside = w_c >= 0.5
        coarse = np.where(inside, n_c / np.maximum(w_c, 1e-6), 0.0).astype(np.float32)
        if not inside.any():
            raise ValueError(f"us2d mask: the fan is too small for a 1/{f} pyramid level")
        levels.append(ImageLevel(coarse, inside, (f * sp[0], f * sp[1]),
                                 ((f - 1) / 2.0 * sp[0], (f - 1) / 2.0 * sp[1]), f))
    return levels


def fan_mask(shape, apex, radii, half_angle) -> np.ndarray:
    """Bool (rows, cols) mask of a curvilinear fan: ``r_min ≤ |p − apex| ≤ r_max``, |angle| ≤ half.

    ``apex`` is (u, v) in pixels (may lie above the image for a convex
    probe), ``radii`` = (r_min, r_max) in pixels, ``half_angle`` in radians
    from the +v (depth) axis.
    """
    rows, cols = (int(s) for s in shape)
    r_min, r_max = (float(r) for r in radii)
    if rows < 1 or cols < 1 or not (0 <= r_min < r_max) or not (0 < half_angle <= math.pi):
        raise ValueError(f"fan: bad geometry (shape {shape}, radii {radii}, "
                         f"half_angle {half_angle})")
    v, u = np.mgrid[0:rows, 0:cols].astype(np.float64)
    du, dv = u - apex[0], v - apex[1]
    r = np.hypot(du, dv)
    ang = np.arctan2(du, dv)
    return (r >= r_min) & (r <= r_max) & (np.abs(ang) <= half_angle)


def _norm_maps(level: VolumeLevel, params) -> np.ndarray:
    """(B, 3, 3): normalised volume coordinates of us2d point (x, y, 1) for each parameter set."""
    us2d_from_us3d = matrices_from_params(params)
    r_t = np.transpose(us2d_from_us3d[:, :3, :3], (0, 2, 1))
    us3d_from_us2d = np.zeros_like(us2d_from_us3d)
    us3d_from_us2d[:, :3, :3] = r_t
    us3d_from_us2d[:, :3, 3] = -np.einsum("bij,bj->bi", r_t, us2d_from_us3d[:, :3, 3])
    us3d_from_us2d[:, 3, 3] = 1.0
    m = level.norm_from_us3d[None] @ us3d_from_us2d
    return m[:, :3][:, :, [0, 1, 3]]


def _grid_chunks(level: VolumeLevel, params, points):
    """Yield ``(rows slice, grid (b, P, 3), inside (b, P))`` chunk by chunk (torch, on device)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
        raise ValueError(f"points: expected a non-empty (P, 2) array of us2d x, y, got "
                         f"{pts.shape}")
    maps = _norm_maps(level, params)
    dev = level.device
    q = torch.from_numpy(np.column_stack([pts, np.ones(len(pts))]).astype(np.float32)).to(dev)
    per_call = max(1, _MAX_POINTS_PER_CALL // len(pts))
    for start in range(0, len(maps), per_call):
        stop = min(start + per_call, len(maps))
        # one (P, 3) × (3, 3b) product (a batched einsum costs 3×), stored point-major
        m = torch.from_numpy(maps[start:stop].transpose(2, 0, 1).reshape(3, -1)).to(dev)
        grid = (q @ m.to(torch.float32)).reshape(len(q), stop - start, 3)  # (x, y, z) norm.
        inside = grid.abs().amax(dim=2) <= 1.0 + 1e-6  # all three within [-1, 1]
        yield slice(start, stop), grid.transpose(0, 1), inside.transpose(0, 1)


def _grid_rows(grid: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """Slices ``rows`` of a :func:`_grid_chunks` grid, copied point-major (6× faster)."""
    return grid.transpose(0, 1).index_select(1, rows).transpose(0, 1)


def _trilinear(level: VolumeLevel, grid: torch.Tensor, padding: str = "border") -> torch.Tensor:
    """Values at ``grid`` (b, P, 3); ``padding="zeros"``: the same inside, a third cheaper."""
    point_major = grid.transpose(0, 1)  # _grid_chunks' layout: sampled as it lies, no copy
    if point_major.is_contiguous():
        return torch.nn.functional.grid_sample(
            level.data, point_major[None, :, :, None, :], mode="bilinear",
            padding_mode=padding, align_corners=True)[0, 0, :, :, 0].transpose(0, 1)
    return torch.nn.functional.grid_sample(
        level.data, grid[None, :, :, None, :], mode="bilinear", padding_mode=padding,
        align_corners=True)[0, 0, :, :, 0]


def sample_slices(level: VolumeLevel, params, points, outside: str = "border"
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Trilinear values (B, P) and inside-volume mask (B, P) at us2d ``points``, per params row.

    Points outside read the nearest edge voxel (``outside="border"``) or 0 (``"zeros"``: cheaper).
    """
    if outside not in ("border", "zeros"):
        raise ValueError(f"outside: expected 'border' or 'zeros', got {outside!r}")
    values, inside = [], []
    for _, grid, ins in _grid_chunks(level, params, points):
        values.append(_trilinear(level, grid, outside).cpu().numpy())
        inside.append(ins.cpu().numpy())
    return np.concatenate(values), np.concatenate(inside)


def slice_costs(level: VolumeLevel, params, points, target, similarity: str = "ssd",
                min_overlap: float = MIN_OVERLAP) -> tuple[np.ndarray, np.ndarray]:
    """Dissimilarity of ``target`` (P,) with each slice, over the pixels inside the volume.

    ``"ssd"``: mean squared difference over the pixels inside (seed 003's SSD
    divided by the pixel count, so poses that keep fewer pixels inside are not
    favoured); ``"ncc"``: ``1 − NCC``, for images whose gain differs. A slice
    with fewer than ``min_overlap`` of the points inside costs ``inf`` and is
    not scored (nor sampled, where many are). Returns ``(costs (B,), overlap
    fraction (B,))``; the sums run in float64.
    """
    if similarity not in ("ssd", "ncc"):
        raise ValueError(f"similarity: expected 'ssd' or 'ncc', got {similarity!r}")
    tgt_np = np.asarray(target, dtype=np.float64).reshape(-1)
    n_pts = len(tgt_np)
    if len(np.asarray(points)) != n_pts:
        raise ValueError(f"target: {n_pts} values for {len(np.asarray(points))} points")
    n_rows = len(np.atleast_2d(np.asarray(params)))
    costs = np.full(n_rows, math.inf)
    overlap = np.zeros(n_rows)
    # one-pass sums as matrix products with 1, t, t² (t centred for NCC: accurate in float64)
    tgt = torch.from_numpy(tgt_np - (tgt_np.mean() if similarity == "ncc" else 0.0)).to(
        level.device)
    powers = torch.stack([torch.ones_like(tgt), tgt, tgt * tgt], dim=1)  # (P, 3)
    for rows, grid, inside in _grid_chunks(level, params, points):
        n = inside.sum(dim=1).to(torch.float64)
        frac = n / n_pts
        overlap[rows] = frac.cpu().numpy()
        keep = torch.nonzero(frac >= min_overlap).reshape(-1)
        if keep.numel() == 0:
            continue
        subset = keep.numel() < 0.75 * len(inside)  # else sampling the few extra is cheaper
        if subset:  # than copying the grid's rows
            grid, inside = _grid_rows(grid, keep), inside[keep]
        s = _trilinear(level, grid, "zeros").masked_fill_(~inside, 0.0).to(torch.float64)
        n, st, stt = (inside.to(torch.float64) @ powers).unbind(dim=1)
        ss, sst = (s @ powers[:, :2]).unbind(dim=1)
        sss = torch.linalg.vecdot(s, s)
        if similarity == "ssd":
            c = (sss - 2.0 * sst + stt).clamp_min(0.0) / n
        else:
            cov, var_s, var_t = sst - ss * st / n, sss - ss * ss / n, stt - st * st / n
            flat = (var_s <= 1e-12 * sss) | (var_t <= 1e-12 * stt)  # flat to rounding: NCC 0
            den = torch.sqrt(var_s.clamp_min(0.0) * var_t.clamp_min(0.0))
            ncc = torch.where(flat, torch.zeros_like(cov), cov / den.clamp_min(1e-300))
            c = 1.0 - ncc
        idx = np.arange(rows.start, rows.stop)[keep.cpu().numpy()]
        costs[idx] = (c if subset else c[keep]).cpu().numpy()
    return costs, overlap


def cut_slice(volume: sitk.Image | VolumeLevel, params, shape, spacing, device="auto",
              origin=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """The full slice (rows, cols) float32 at one parameter set, and its inside-volume mask."""
    level = volume if isinstance(volume, VolumeLevel) else volume_level(volume, device)
    rows, cols = (int(s) for s in shape)
    sp = np.asarray(spacing, dtype=np.float64).reshape(-1)
    if sp.size == 1:
        sp = np.repeat(sp, 2)
    image = ImageLevel(np.zeros((rows, cols), np.float32), np.ones((rows, cols), bool),
                       (float(sp[0]), float(sp[1])), tuple(origin), 1)
    values, inside = sample_slices(level, np.asarray(params, dtype=np.float64).reshape(1, 6),
                                   image.points())
    return values[0].reshape(rows, cols), inside[0].reshape(rows, cols)
