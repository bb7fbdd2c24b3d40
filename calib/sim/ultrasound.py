"""Synthetic tracked B-mode recordings of any wire phantom, with ground truth.

For each frame the simulator places the image plane in the phantom (probe
above the phantom, looking down the phantom's −z axis, image normal along the
wires, random slide, tilt, yaw, roll and shift), finds where each wire
crosses the plane (the true wire points) and renders a B-mode frame with the
artefacts seed 003 describes (Section III-B, Fig. 4b): a wire shows as a spot
elongated along its projection, more so the larger its angle to the plane
normal (the wire crosses the slice thickness obliquely) and the deeper it is
(the beam widens); below it a fainter comet tail of reverberations; fully
developed speckle (Rayleigh) on the background and multiplicative speckle on
the spots. Tracking noise perturbs the recorded probe poses.

Geometry of one frame (all mm): ``phantom_from_probe`` is the probe pose,
``probe_from_image`` the true pixel→probe calibration (spacing included), so a
pixel ``(u, v)`` lies at ``phantom_from_probe @ probe_from_image @ (u, v, 0,
1)``. The recorded poses are ``tracker_from_probe = tracker_from_reference @
reference_from_phantom @ phantom_from_probe`` with noise, as in a PLUS
recording; :meth:`SimulatedRecording.to_sequence` writes them as one.

Written here because no library simulates wire phantoms in B-mode (Field II
and k-Wave simulate transducer physics far beyond what a calibration test
needs, and are not Python packages); the PSF-and-speckle model is a few
vectorised lines.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calib.io.sequence import TrackedSequence
from calib.phantom import PhantomDefinition
from calib.probe_errors import wire_crossings
from calib.transforms import (
    euler_to_rotation,
    invert,
    make_transform,
    rotation_x,
    rotation_y,
    rotation_z,
    transform_from_rotvec,
)

__all__ = [
    "ImageGeometry",
    "GEOMETRIES",
    "Artefacts",
    "TrackingNoise",
    "default_probe_from_image",
    "sample_probe_poses",
    "wire_image_points",
    "render_frames",
    "perturb_poses",
    "SimulatedRecording",
    "simulate_recording",
]


@dataclass(frozen=True)
class ImageGeometry:
    """Frame size ``cols × rows`` and pixel spacing ``(sx, sy)`` in mm."""

    cols: int = 820
    rows: int = 616
    spacing: tuple[float, float] = (0.078, 0.078)

    @property
    def size_mm(self) -> tuple[float, float]:
        """Width and depth of the image in mm."""
        return self.cols * self.spacing[0], self.rows * self.spacing[1]


GEOMETRIES = {
    # the fCal recordings of PLUS (820×616, ≈0.078 mm)
    "fcal": ImageGeometry(820, 616, (0.078, 0.078)),
    # seed 003, Section V-A: 1024×768 pixels of 0.25 mm
    "seed003": ImageGeometry(1024, 768, (0.25, 0.25)),
    # seed 004, Section 5.1: 5 cm scanning depth
    "seed004": ImageGeometry(640, 500, (0.1, 0.1)),
}


@dataclass(frozen=True)
class Artefacts:
    """B-mode appearance of a wire (mm unless stated); all zero gives clean spots."""

    axial_sigma_mm: float = 0.12
    lateral_sigma_mm: float = 0.18
    lateral_growth: float = 0.006       # lateral σ added per mm of depth (beam widening)
    slice_sigma_mm: float = 0.6         # elevation beam σ: oblique wires smear over it
    tail_mm: float = 0.5                # comet-tail (reverberation) length below the spot
    tail_gain: float = 0.3
    speckle: float = 0.35               # multiplicative speckle contrast on the spots
    background: float = 6.0             # Rayleigh scale of the background grey level
    gain: float = 230.0                 # grey level of a spot's peak

    @classmethod
    def none(cls) -> Artefacts:
        """Sharp spots on a black background: no elongation, tail, speckle."""
        return cls(lateral_growth=0.0, slice_sigma_mm=0.0, tail_mm=0.0, tail_gain=0.0,
                   speckle=0.0, background=0.0)


@dataclass(frozen=True)
class TrackingNoise:
    """Gaussian noise on each recorded probe pose: σ of the rotation angle (°) and per axis (mm)."""

    rotation_deg: float = 0.0
    translation_mm: float = 0.0


def default_probe_from_image(geometry: ImageGeometry = GEOMETRIES["fcal"]) -> np.ndarray:
    """A fixed, fCal-like ground-truth calibration for ``geometry`` (spacing included)."""
    sx, sy = geometry.spacing
    r = euler_to_rotation(0.12, -0.11, -1.545)
    t = np.array([11.0, 46.0, -7.0])
    out = make_transform(r, t)
    out[:3, 0] *= sx
    out[:3, 1] *= sy
    out[:3, 2] *= 0.5 * (sx + sy)
    return out


def _rigid_part(probe_from_image: np.ndarray) -> np.ndarray:
    m = np.asarray(probe_from_image, dtype=np.float64)
    out = m.copy()
    for k in range(3):
        out[:3, k] = m[:3, k] / np.linalg.norm(m[:3, k])
    return out


def _image_from_probe(probe_from_image) -> np.ndarray:
    """Inverse calibration with its third row in mm of elevation (for rendering)."""
    m = np.asarray(probe_from_image, dtype=np.float64)
    return np.diag([1.0, 1.0, np.linalg.norm(m[:3, 2]), 1.0]) @ np.linalg.inv(m)


def _wires(phantom: PhantomDefinition) -> tuple[np.ndarray, np.ndarray]:
    front = np.array([w.front for w in phantom.wires], dtype=np.float64)
    back = np.array([w.back for w in phantom.wires], dtype=np.float64)
    return front, back


def wire_image_points(phantom: PhantomDefinition, image_from_phantom, geometry=None
                      ) -> np.ndarray:
    """(F, W, 2) pixel points where each wire crosses each frame's image plane.

    ``image_from_phantom`` (F, 4, 4) maps phantom mm to pixels (``inverse of
    phantom_from_probe @ probe_from_image``). NaN where the wire is parallel to
    the plane, crosses it outside the wire's end points, or (with
    ``geometry``) outside the image.
    """
    p, s = wire_crossings(phantom, image_from_phantom)
    bad = ~((s >= 0) & (s <= 1))
    if geometry is not None:
        bad |= ~((p[..., 0] >= 0) & (p[..., 0] <= geometry.cols - 1)
                 & (p[..., 1] >= 0) & (p[..., 1] <= geometry.rows - 1))
    p[bad] = np.nan
    return p


def sample_probe_poses(phantom: PhantomDefinition, n: int, probe_from_image=None,
                       geometry: ImageGeometry = GEOMETRIES["fcal"], *, tilt_deg: float = 12.0,
                       yaw_deg: float = 12.0, roll_deg: float = 6.0, shift_mm: float = 3.0,
                       depth_fraction: float = 0.45, margin_px: float = 40.0,
                       slide_fraction: float = 0.6, min_separation_mm: float = 0.0,
                       lateral_flip: bool = True, seed=None) -> np.ndarray:
    """(n, 4, 4) ``phantom_from_probe`` poses from which every wire crosses the image.

    The image looks down the phantom's −z axis with its normal along the
    wires' mean direction; ``lateral_flip`` puts the phantom's +x to the
    image's left (as in PLUS's fCal recordings). Each pose slides along the
    wires over their middle ``slide_fraction``, tilts about the lateral axis
    (``tilt_deg``), yaws about the depth axis, rolls in plane (uniform within
    ±), shifts by ``shift_mm``; the wires' centre sits at ``depth_fraction`` of
    the image depth. Poses where a wire would miss the image (closer than
    ``margin_px`` to its border) or two wire points come closer than
    ``min_separation_mm`` (their spots would merge) are drawn again.
    """
    rng = np.random.default_rng(seed)
    m = default_probe_from_image(geometry) if probe_from_image is None else probe_from_image
    probe_from_image_mm = _rigid_part(m)
    front, back = _wires(phantom)
    d = back - front
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[d[:, 1] < 0] *= -1
    axis = d.mean(axis=0)
    axis[2] = 0.0
    if np.linalg.norm(axis) < 1e-6:
        raise ValueError(f"phantom {phantom.name!r}: the wires run along z; the probe (looking "
                         "down z) cannot image them across")
    axis /= np.linalg.norm(axis)
    z = np.array([0.0, 0.0, 1.0])
    lateral = np.cross(z, axis) if lateral_flip else np.cross(axis, z)
    depth_dir = -z
    normal = np.cross(lateral, depth_dir)
    base = np.column_stack([lateral, depth_dir, normal])
    ends = np.vstack([front, back])
    centre = 0.5 * (ends.min(axis=0) + ends.max(axis=0))
    along = ends @ axis
    lo, hi = along.min(), along.max()
    width_mm, depth_mm = geometry.size_mm
    out = []
    attempts = 0
    while len(out) < n:
        attempts += 1
        if attempts > 200 * n + 1000:
            raise ValueError(f"phantom {phantom.name!r}: could not place the image so that "
                             f"every wire crosses it ({geometry.cols}x{geometry.rows} px of "
                             f"{geometry.spacing} mm)")
        slide = lo + (0.5 + slide_fraction * (rng.random() - 0.5)) * (hi - lo)
        target = centre + (slide - centre @ axis) * axis + rng.uniform(-1, 1, 3) * shift_mm
        angles = np.radians([tilt_deg, yaw_deg, roll_deg]) * rng.uniform(-1, 1, 3)
        # tilt about the image's lateral axis, yaw about its depth axis, roll about its normal
        r = base @ rotation_x(angles[0]) @ rotation_y(angles[1]) @ rotation_z(angles[2])
        centre_px = np.array([0.5 * width_mm, depth_fraction * depth_mm, 0.0])
        phantom_from_image_mm = make_transform(r, target - r @ centre_px)
        phantom_from_probe = phantom_from_image_mm @ invert(probe_from_image_mm)
        image_from_phantom = _image_from_probe(m) @ invert(phantom_from_probe)
        pts = wire_image_points(phantom, image_from_phantom[None])[0]
        if not np.all(np.isfinite(pts)):
            continue
        if (pts[:, 0].min() < margin_px or pts[:, 0].max() > geometry.cols - 1 - margin_px
                or pts[:, 1].min() < margin_px or pts[:, 1].max() > geometry.rows - 1 - margin_px):
            continue
        if min_separation_mm > 0:
            mm = pts * np.asarray(geometry.spacing)
            gap = np.linalg.norm(mm[:, None] - mm[None], axis=2)
            if np.min(gap[np.triu_indices(len(mm), 1)]) < min_separation_mm:
                continue
        out.append(phantom_from_probe)
    return np.array(out)


def perturb_poses(poses, noise: TrackingNoise, seed=None) -> np.ndarray:
    """``poses @ δ`` with δ a random rigid motion (σ per axis of its rotation vector and shift)."""
    rng = np.random.default_rng(seed)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    out = poses.copy()
    if noise.rotation_deg == 0 and noise.translation_mm == 0:
        return out
    for i in range(len(poses)):
        rv = rng.normal(0.0, np.radians(noise.rotation_deg) / np.sqrt(3), 3)
        tv = rng.normal(0.0, noise.translation_mm, 3)
        out[i] = poses[i] @ transform_from_rotvec(np.concatenate([tv, rv]))
    return out


def _window(center: float, size: int, half: int):
    lo = max(0, int(np.floor(center)) - half)
    hi = min(size, int(np.floor(center)) + half + 1)
    return lo, hi, np.arange(lo, hi, dtype=np.float64)


def render_frames(phantom: PhantomDefinition, image_from_phantom,
                  geometry: ImageGeometry = GEOMETRIES["fcal"],
                  artefacts: Artefacts = Artefacts(), seed=None) -> np.ndarray:
    """(F, rows, cols) uint8 B-mode frames of ``phantom`` seen through ``image_from_phantom``.

    ``image_from_phantom`` (F, 4, 4) maps phantom mm to pixels (its third row
    the elevation in mm). Each wire is rendered from points sampled along it
    through the slice (weighted by the elevation beam profile), each a
    Gaussian PSF widening with depth, plus a comet tail; then speckle.
    """
    rng = np.random.default_rng(seed)
    t = np.asarray(image_from_phantom, dtype=np.float64).reshape(-1, 4, 4)
    front, back = _wires(phantom)
    sx, sy = geometry.spacing
    a = artefacts
    frames = np.empty((len(t), geometry.rows, geometry.cols), dtype=np.uint8)
    n_slice = 9 if a.slice_sigma_mm > 0 else 1
    z_samples = (np.linspace(-2.0, 2.0, n_slice) * a.slice_sigma_mm if n_slice > 1
                 else np.zeros(1))
    z_weights = np.exp(-0.5 * (z_samples / a.slice_sigma_mm) ** 2) if n_slice > 1 else np.ones(1)
    z_weights /= z_weights.max()
    n_tail = 4 if a.tail_mm > 0 and a.tail_gain > 0 else 0
    for k in range(len(t)):
        img = np.zeros((geometry.rows, geometry.cols), dtype=np.float64)
        f = t[k, :3, :3] @ front.T + t[k, :3, 3:4]
        b = t[k, :3, :3] @ back.T + t[k, :3, 3:4]
        for w in range(len(front)):
            p0, p1 = f[:, w], b[:, w]
            dz = p1[2] - p0[2]
            if abs(dz) < 1e-9:
                continue
            for z, wz in zip(z_samples, z_weights, strict=True):
                s = (z - p0[2]) / dz
                if not 0 <= s <= 1:
                    continue
                u, v = p0[0] + s * (p1[0] - p0[0]), p0[1] + s * (p1[1] - p0[1])
                depth = v * sy
                sig_u = (a.lateral_sigma_mm + a.lateral_growth * depth) / sx
                sig_v = a.axial_sigma_mm / sy
                blobs = [(v, 1.0)] + [(v + j * a.tail_mm / n_tail / sy,
                                       a.tail_gain * (1 - j / (n_tail + 1)))
                                      for j in range(1, n_tail + 1)]
                half_u = int(np.ceil(4 * sig_u)) + 1
                half_v = int(np.ceil(4 * sig_v + a.tail_mm / sy)) + 1
                u0, u1, xu = _window(u, geometry.cols, half_u)
                v0, v1, xv = _window(v, geometry.rows, half_v)
                if u1 <= u0 or v1 <= v0:
                    continue
                gu = np.exp(-0.5 * ((xu - u) / sig_u) ** 2)
                gv = np.zeros_like(xv)
                for vc, amp in blobs:
                    gv += amp * np.exp(-0.5 * ((xv - vc) / sig_v) ** 2)
                img[v0:v1, u0:u1] += wz * np.outer(gv, gu)
        if a.speckle > 0:
            shape = 1.0 / a.speckle**2
            lit = img > 1e-4
            img[lit] *= rng.gamma(shape, 1.0 / shape, int(lit.sum()))
        img = np.clip(img, 0.0, 1.5) * a.gain
        if a.background > 0:
            img += rng.rayleigh(a.background, img.shape)
        frames[k] = np.clip(img, 0, 255).astype(np.uint8)
    return frames


@dataclass(eq=False)
class SimulatedRecording:
    """A simulated calibration recording and its ground truth.

    Attributes:
        phantom, geometry: what was imaged and how.
        probe_from_image: the true calibration.
        phantom_from_probe: (F, 4, 4) true probe poses.
        tracker_from_probe: (F, 4, 4) recorded (noisy) probe poses.
        tracker_from_reference: (F, 4, 4) recorded reference poses.
        reference_from_phantom: the phantom registration used to record.
        points_px: (F, W, 2) true wire points (u, v).
        frames: (F, rows, cols) uint8 B-mode frames, or None when not rendered.
    """

    phantom: PhantomDefinition
    geometry: ImageGeometry
    probe_from_image: np.ndarray
    phantom_from_probe: np.ndarray
    tracker_from_probe: np.ndarray
    tracker_from_reference: np.ndarray
    reference_from_phantom: np.ndarray
    points_px: np.ndarray
    frames: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def probe_from_phantom(self, reference_from_phantom=None) -> np.ndarray:
        """(F, 4, 4) measured ``probe_from_phantom`` (recorded poses, given registration)."""
        ref = self.reference_from_phantom if reference_from_phantom is None \
            else reference_from_phantom
        out = np.empty_like(self.tracker_from_probe)
        for i in range(len(out)):
            out[i] = invert(self.tracker_from_probe[i]) @ self.tracker_from_reference[i] @ ref
        return out

    def to_sequence(self) -> TrackedSequence:
        """The recording as a PLUS sequence (``ProbeToTracker``, ``ReferenceToTracker``)."""
        if self.frames is None:
            raise ValueError("simulated recording: frames were not rendered")
        n = len(self.frames)
        ok = np.array(["OK"] * n)
        return TrackedSequence(
            frames=self.frames, timestamps=np.arange(n) * 0.1,
            transforms={"ProbeToTrackerTransform": self.tracker_from_probe.copy(),
                        "ReferenceToTrackerTransform": self.tracker_from_reference.copy()},
            statuses={"ProbeToTrackerTransform": ok.copy(),
                      "ReferenceToTrackerTransform": ok.copy()},
            header={"UltrasoundImageOrientation": "MF"})


def simulate_recording(phantom: PhantomDefinition, n_frames: int, *,
                       geometry: ImageGeometry = GEOMETRIES["fcal"], probe_from_image=None,
                       artefacts: Artefacts = Artefacts(),
                       tracking: TrackingNoise = TrackingNoise(), render: bool = True, seed=None,
                       **pose_options) -> SimulatedRecording:
    """Draw poses, true wire points, noisy recorded poses and (optionally) frames.

    ``pose_options`` go to :func:`sample_probe_poses`. Reproducible from ``seed``.
    """
    if int(n_frames) < 1:
        raise ValueError(f"n_frames: need at least 1, got {n_frames}")
    rng = np.random.default_rng(seed)
    m = default_probe_from_image(geometry) if probe_from_image is None else \
        np.asarray(probe_from_image, dtype=np.float64)
    poses = sample_probe_poses(phantom, int(n_frames), m, geometry, seed=rng, **pose_options)
    image_from_phantom = _image_from_probe(m)[None] @ np.array([invert(p) for p in poses])
    points = wire_image_points(phantom, image_from_phantom)
    tracker_from_reference = make_transform(euler_to_rotation(0.3, -0.2, 1.1),
                                            [250.0, 60.0, -40.0])
    reference_from_phantom = make_transform(euler_to_rotation(-1.56, 0.02, 3.1),
                                            [9.6, 36.0, 87.9])
    tracker_from_probe = np.array([tracker_from_reference @ reference_from_phantom @ p
                                   for p in poses])
    tracker_from_probe = perturb_poses(tracker_from_probe, tracking, rng)
    frames = render_frames(phantom, image_from_phantom, geometry, artefacts, rng) if render \
        else None
    return SimulatedRecording(
        phantom=phantom, geometry=geometry, probe_from_image=m, phantom_from_probe=poses,
        tracker_from_probe=tracker_from_probe,
        tracker_from_reference=np.repeat(tracker_from_reference[None], len(poses), axis=0),
        reference_from_phantom=reference_from_phantom, points_px=points, frames=frames,
        info={"artefacts": artefacts, "tracking": tracking})
