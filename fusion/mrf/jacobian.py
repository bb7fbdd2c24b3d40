"""The slice residual's Jacobian from the volume's gradient, for the Levenberg–Marquardt steps.

The fast preset's LM steps (:func:`fusion.mrf.levels.refine_many`) used to
take the Jacobian of the residual by central differences: 12 probe slices
per step besides the slice itself, three quarters of the samples of a
registration. Here it comes from the chain rule instead. Each level of the
volume gets a gradient (central differences per voxel axis, one-sided at the
faces, in grid_sample's normalised coordinates), stored with the intensity as
one 4-channel tensor so that one trilinear call returns a pixel's value and
gradient; the derivative of a pixel's normalised position with respect to
the six search variables is exact and cheap (each slice is a 3 × 3 map of
the pixel's homogeneous us2d coordinates; its derivative is taken by central
differences of that map, which is smooth, not of the image). A step then
samples 4 channels at P pixels instead of 1 channel at 13·P.

The gradient tensor is built on first use and kept as long as the level's
volume tensor lives (a weak reference), so a service that keeps its
prepared volume builds it once. A level too large for that (the full
resolution of seed 003's volume: 0.26 s and 350 MB) samples the volume at
the pixel and one voxel either side along each axis instead, which gives the
same gradient (7 samples a pixel, no tensor to build). No library samples an intensity and its
gradient on many oblique planes in one batch, hence written here.
"""

from __future__ import annotations

import weakref

import numpy as np
import torch

from fusion import slicing

__all__ = ["STENCIL_VOXELS", "gradient_volume", "sample_with_gradient", "map_derivatives",
           "residual_derivatives"]

_GRADIENTS: dict[int, torch.Tensor] = {}  # id of a level's data -> its gradient tensor
_EPS = 1e-4  # step of the central differences of the (smooth) slice maps
# larger levels take their gradient by a 7-point stencil instead of a 4-channel tensor (at
# seed 003's 460 × 375 × 128 the tensor costs 0.26 s and 350 MB to build)
STENCIL_VOXELS = 8_000_000


def _axis_gradient(d: torch.Tensor, axis: int, out: torch.Tensor, scale: float) -> None:
    """``out`` = ``scale`` × central differences of ``d`` along ``axis``, one-sided at the faces."""
    n = d.shape[axis]
    if n < 2:  # a single voxel across: no derivative along this axis
        out.zero_()
        return
    inner = torch.narrow(out, axis, 1, n - 2)
    torch.sub(torch.narrow(d, axis, 2, n - 2), torch.narrow(d, axis, 0, n - 2), out=inner)
    inner.mul_(0.5 * scale)
    for face, a, b in ((0, 1, 0), (n - 1, n - 1, n - 2)):
        end = torch.narrow(out, axis, face, 1)
        torch.sub(torch.narrow(d, axis, a, 1), torch.narrow(d, axis, b, 1), out=end)
        end.mul_(scale)


def gradient_volume(level: slicing.VolumeLevel) -> torch.Tensor:
    """(1, 4, nz, ny, nx): the level's intensity and its derivatives along normalised x, y, z.

    A voxel axis of n samples spans 2 normalised units over n − 1 voxels, so a
    derivative per voxel is multiplied by (n − 1) / 2.
    """
    cached = _GRADIENTS.get(id(level.data))
    if cached is not None:
        return cached
    d = level.data[0, 0]  # (nz, ny, nx): normalised x runs along the last axis
    out = torch.empty((1, 4) + tuple(d.shape), dtype=d.dtype, device=d.device)
    out[0, 0].copy_(d)
    for channel, axis in ((1, 2), (2, 1), (3, 0)):
        _axis_gradient(d, axis, out[0, channel], (d.shape[axis] - 1) / 2.0)
    _GRADIENTS[id(level.data)] = out
    # dropped with the level's tensor (a tensor compares elementwise: no WeakKeyDictionary)
    weakref.finalize(level.data, _GRADIENTS.pop, id(level.data), None)
    return out


def sample_with_gradient(level: slicing.VolumeLevel, params, points
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Values (B, P), normalised-coordinate gradients (B, P, 3) and inside mask (B, P).

    A level of up to ``STENCIL_VOXELS`` voxels samples its gradient tensor
    (:func:`gradient_volume`); a larger one samples the volume itself at the
    point and one voxel either side along each axis, which is the same
    gradient (trilinear interpolation commutes with a shift by whole voxels)
    except within a voxel of the faces (where the stencil reads the face's
    voxels), without building a tensor four times the volume. Points outside
    the volume read 0 (the stencil: the nearest face voxel); the mask says which.
    """
    stencil = level.data[0, 0].numel() > STENCIL_VOXELS
    data = level.data if stencil else gradient_volume(level)
    if stencil:
        steps = torch.zeros((7, 3), dtype=torch.float32, device=level.device)
        for axis, n in enumerate(level.size):  # normalised x, y, z = the size's order
            steps[1 + 2 * axis, axis], steps[2 + 2 * axis, axis] = 2.0 / (n - 1), -2.0 / (n - 1)
    values, grads, inside = [], [], []
    for _, grid, ins in slicing._grid_chunks(level, params, points):
        point_major = grid.transpose(0, 1)  # (P, b, 3)
        if stencil:  # (7P, b, 3): the point, then ±1 voxel along x, y, z
            point_major = (point_major[None] + steps[:, None, None, :]).reshape(
                -1, *point_major.shape[1:])
        elif not point_major.is_contiguous():
            point_major = point_major.contiguous()
        s = torch.nn.functional.grid_sample(
            data, point_major[None, :, :, None, :], mode="bilinear",
            padding_mode="border" if stencil else "zeros",  # the stencil's ends stay inside
            align_corners=True)[0, :, :, :, 0]  # (channels, P or 7P, b)
        if stencil:
            s = s[0].reshape(7, -1, s.shape[-1])  # (7, P, b)
            # half the difference across two voxels, per normalised unit: × (n − 1) / 2
            s = torch.stack([s[0]] + [(s[1 + 2 * a] - s[2 + 2 * a]) * ((n - 1) / 4.0)
                                      for a, n in enumerate(level.size)])
        s = s.permute(2, 1, 0).cpu().numpy()  # (b, P, 4)
        values.append(s[..., 0])
        grads.append(s[..., 1:])
        inside.append(ins.cpu().numpy())
    return np.concatenate(values), np.concatenate(grads), np.concatenate(inside)


def map_derivatives(level: slicing.VolumeLevel, z, params_of) -> np.ndarray:
    """(A, 6, 3, 3): derivative of each slice's normalised map with respect to the six ``z``.

    ``params_of`` turns search variables (N, 6) into the transform's parameters
    (``_Problem.params``); the map sends a pixel's (x, y, 1) to normalised
    volume coordinates.
    """
    z = np.atleast_2d(np.asarray(z, dtype=np.float64))
    steps = np.concatenate([np.eye(6) * _EPS, -np.eye(6) * _EPS])  # (12, 6)
    probe = (z[:, None, :] + steps[None]).reshape(-1, 6)
    maps = slicing._norm_maps(level, params_of(probe)).reshape(len(z), 2, 6, 3, 3)
    return (maps[:, 0] - maps[:, 1]) / (2.0 * _EPS)


def residual_derivatives(grads: np.ndarray, dmaps: np.ndarray, points) -> np.ndarray:
    """(A, 6, P): derivative of each sampled value with respect to the six search variables.

    ``grads`` (A, P, 3) from :func:`sample_with_gradient`, ``dmaps`` (A, 6, 3, 3)
    from :func:`map_derivatives`; the chain rule ``∂v/∂z_k = ∇v · (∂M/∂z_k) q``.
    """
    pts = np.asarray(points, dtype=np.float64)
    q = np.column_stack([pts, np.ones(len(pts))])  # (P, 3)
    gq = (grads.astype(np.float64)[..., :, None] * q[None, :, None, :]).reshape(
        len(grads), len(q), 9)  # (A, P, 9): ∇v_c · q_d
    return dmaps.reshape(len(dmaps), 6, 9) @ gq.transpose(0, 2, 1)
