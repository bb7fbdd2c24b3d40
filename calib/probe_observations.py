"""Wire observations and the pixel→probe transform: what probe calibration works on.

:class:`WireObservations` holds the segmented wire points of tracked frames
with each frame's ``probe_from_phantom`` pose, and gives the middle-wire
points of the N-wires (seed 003 eq. 4, similar triangles) and the points on
every wire; both the solvers (:mod:`calib.probe_calibration`) and the error
measures (:mod:`calib.probe_errors`) read it.

``probe_from_image`` is a 4×4 mapping pixel coordinates ``(u, v, 0, 1)``
(u = column, v = row) to millimetres in the tracked probe's frame, with the
pixel spacing in its first two columns, as PLUS's Image→Probe does. Its third
column is the unit image normal times the mean pixel size (PLUS's convention,
vtkPlusProbeCalibrationAlgo), so the matrix can be inverted.
:func:`complete_probe_from_image` and :func:`compose_probe_from_image` build
it, :func:`decompose_probe_from_image` splits it into the nearest rotation,
the translation and the two pixel sizes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.nwire import middle_wire_points
from calib.phantom import PhantomDefinition
from calib.transforms import as_transform

__all__ = [
    "WireObservations",
    "wire_lines",
    "complete_probe_from_image",
    "compose_probe_from_image",
    "decompose_probe_from_image",
]


# ---- observations ---------------------------------------------------------------------------


@dataclass(eq=False)
class WireObservations:
    """Segmented wire points of tracked frames, ready for calibration.

    Attributes:
        phantom: the phantom; wire ``w`` is ``phantom.wires[w]``.
        points_px: (F, W, 2) image points (u, v) per frame and wire; NaN where
            the wire was not found.
        probe_from_phantom: (F, 4, 4) rigid, per frame (from tracking and the
            phantom registration: ``probe_from_tracker @ tracker_from_reference
            @ reference_from_phantom``).
        frames: (F,) index of each frame in its recording.
    """

    phantom: PhantomDefinition
    points_px: np.ndarray
    probe_from_phantom: np.ndarray
    frames: np.ndarray | None = None

    def __post_init__(self):
        pts = np.asarray(self.points_px, dtype=np.float64)
        n_wires = len(self.phantom.wires)
        if pts.ndim != 3 or pts.shape[1:] != (n_wires, 2):
            raise ValueError(f"points_px: expected shape (frames, {n_wires}, 2), got {pts.shape}")
        poses = np.asarray(self.probe_from_phantom, dtype=np.float64)
        if poses.shape != (len(pts), 4, 4):
            raise ValueError(f"probe_from_phantom: expected shape ({len(pts)}, 4, 4), "
                             f"got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise ValueError("probe_from_phantom: contains NaN or infinite values")
        self.points_px = pts
        self.probe_from_phantom = poses
        self.frames = (np.arange(len(pts)) if self.frames is None
                       else np.asarray(self.frames, dtype=int).reshape(-1))
        if self.frames.shape != (len(pts),):
            raise ValueError(f"frames: expected {len(pts)} indices, got {self.frames.shape[0]}")

    def __len__(self) -> int:
        return len(self.points_px)

    def subset(self, index) -> WireObservations:
        """The frames selected by ``index`` (a slice, mask or index array)."""
        return WireObservations(self.phantom, self.points_px[index],
                                self.probe_from_phantom[index], self.frames[index])

    @property
    def phantom_from_probe(self) -> np.ndarray:
        """(F, 4, 4) inverses of :attr:`probe_from_phantom`."""
        r = self.probe_from_phantom[:, :3, :3]
        t = self.probe_from_phantom[:, :3, 3]
        out = np.zeros_like(self.probe_from_phantom)
        out[:, :3, :3] = np.transpose(r, (0, 2, 1))
        out[:, :3, 3] = -np.einsum("fji,fj->fi", r, t)
        out[:, 3, 3] = 1.0
        return out

    def middle_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Finite middle-wire pairs: ``(uv (N, 2), probe (N, 3), frame (N,), triple (N,))``.

        ``probe`` is the similar-triangles point (seed 003 eq. 4) mapped into
        the probe frame of its frame; ``frame`` indexes this object's frames.
        """
        image, phantom_pts = middle_wire_points(self.phantom, self.points_px)
        probe = (np.einsum("fij,ftj->fti", self.probe_from_phantom[:, :3, :3], phantom_pts)
                 + self.probe_from_phantom[:, None, :3, 3])
        ok = np.all(np.isfinite(image), axis=2) & np.all(np.isfinite(probe), axis=2)
        f, t = np.nonzero(ok)
        return image[f, t], probe[f, t], f, t

    def wire_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Finite wire points: ``(uv (N, 2), wire (N,), frame (N,))``."""
        ok = np.all(np.isfinite(self.points_px), axis=2)
        f, w = np.nonzero(ok)
        return self.points_px[f, w], w, f

    def frames_with_points(self) -> np.ndarray:
        """Mask (F,) of frames where every wire was found."""
        return np.all(np.isfinite(self.points_px), axis=(1, 2))


def wire_lines(phantom: PhantomDefinition) -> tuple[np.ndarray, np.ndarray]:
    """``(points (W, 3), unit directions (W, 3))`` of the phantom's wires, front to back."""
    a = np.array([w.front for w in phantom.wires], dtype=np.float64)
    d = np.array([w.back for w in phantom.wires], dtype=np.float64) - a
    return a, d / np.linalg.norm(d, axis=1, keepdims=True)


# ---- the transform --------------------------------------------------------------------------


def complete_probe_from_image(x_axis, y_axis, origin) -> np.ndarray:
    """4×4 from the images of the pixel axes and of pixel (0, 0), PLUS's way.

    The third column is ``x × y`` normalised, times the mean length of ``x``
    and ``y`` (so the z pixel is about as big as the in-plane ones).
    """
    x = np.asarray(x_axis, dtype=np.float64)
    y = np.asarray(y_axis, dtype=np.float64)
    z = np.cross(x, y)
    nz = np.linalg.norm(z)
    if not np.isfinite(nz) or nz <= 0:
        raise ValueError("probe_from_image: the image axes are parallel or zero")
    out = np.eye(4)
    out[:3, 0], out[:3, 1] = x, y
    out[:3, 2] = z / nz * 0.5 * (np.linalg.norm(x) + np.linalg.norm(y))
    out[:3, 3] = origin
    return out


def decompose_probe_from_image(probe_from_image) -> tuple[np.ndarray, np.ndarray, float, float]:
    """``(rotation, translation, sx, sy)``: the nearest rigid part and the axis lengths."""
    m = as_transform(probe_from_image, "probe_from_image")
    sx, sy = float(np.linalg.norm(m[:3, 0])), float(np.linalg.norm(m[:3, 1]))
    x, y = m[:3, 0] / sx, m[:3, 1] / sy
    # polar decomposition of [x y]: the closest orthonormal pair
    u, _, vt = np.linalg.svd(np.column_stack([x, y]), full_matrices=False)
    xy = u @ vt
    r = np.column_stack([xy[:, 0], xy[:, 1], np.cross(xy[:, 0], xy[:, 1])])
    return r, m[:3, 3].copy(), sx, sy


def compose_probe_from_image(rotation, translation, sx, sy) -> np.ndarray:
    """4×4 from a rotation, the image of pixel (0, 0) and the pixel sizes ``sx, sy``."""
    return complete_probe_from_image(rotation[:, 0] * sx, rotation[:, 1] * sy, translation)
