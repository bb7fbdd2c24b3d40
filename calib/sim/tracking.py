"""Simulated tracker and robot recordings, with their ground truth, for every tool calibration.

Each simulator draws the poses a real session would record (a stylus
pivoting in a divot, an arm touching a point in four postures, two arms
touching at shared points, a robot moving a marker before a tracker, a fixed
probe watching a robot-held instrument) and corrupts them the way hardware
does:

- **marker noise**: the tracker sees each marker sphere with isotropic
  Gaussian noise of ``marker_noise_mm`` per axis and fits the tool pose to
  the noisy spheres (the pose noise a tracker really reports, larger in
  rotation for a small tool);
- **robot repeatability**: the flange's actual pose differs from the
  reported one by a random rotation and translation (``robot_noise_deg``,
  ``robot_noise_mm`` per axis);
- **outlier poses**: a fraction of poses grossly wrong (a tip slipping out of
  the divot, a tracker glitch), flagged in the returned ``outliers`` mask.

Everything is reproducible from ``seed`` (an int or a ``numpy.random.Generator``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from calib.pivot import rigid_fit_batch
from calib.transforms import apply, invert, make_transform

__all__ = [
    "STYLUS_MARKERS",
    "ROBOT_MARKERS",
    "random_rotations",
    "perturb_poses",
    "observe_markers",
    "PivotSimulation",
    "simulate_pivot",
    "ThreePointSimulation",
    "simulate_three_point_tcp",
    "FourPostureSimulation",
    "simulate_four_posture",
    "DualArmSimulation",
    "simulate_dual_arm",
    "HandEyeSimulation",
    "simulate_hand_eye",
    "TrajectorySimulation",
    "simulate_trajectory_hand_eye",
    "InstrumentPlaneSimulation",
    "simulate_instrument_plane",
]

#: four asymmetric marker spheres of a passive stylus (mm, stylus frame)
STYLUS_MARKERS = np.array([[0.0, 0.0, 0.0], [0.0, 28.0, 0.0], [0.0, 78.0, -14.0],
                           [0.0, 44.0, 35.0]])
#: a larger reference body clamped to a robot flange (mm, marker frame)
ROBOT_MARKERS = np.array([[0.0, 0.0, 0.0], [62.0, 0.0, 0.0], [20.0, 75.0, 0.0],
                          [-35.0, 40.0, 12.0]])


def _rng(seed) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def random_rotations(n: int, max_angle: float, rng, min_angle: float = 0.0) -> np.ndarray:
    """(n, 3, 3) rotations about uniformly random axes by angles uniform in [min, max] (radians)."""
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(min_angle, max_angle, size=n)
    return Rotation.from_rotvec(axes * angles[:, None]).as_matrix()


def perturb_poses(poses, rotation_sigma: float, translation_sigma: float, rng) -> np.ndarray:
    """Right-multiply each pose by a random rigid error (rotvec σ rad, translation σ mm/axis)."""
    p = np.array(poses, dtype=np.float64)
    if rotation_sigma == 0 and translation_sigma == 0:
        return p
    n = len(p)
    err = np.tile(np.eye(4), (n, 1, 1))
    err[:, :3, :3] = Rotation.from_rotvec(rng.normal(0.0, rotation_sigma, (n, 3))).as_matrix()
    err[:, :3, 3] = rng.normal(0.0, translation_sigma, (n, 3))
    return p @ err


def observe_markers(poses, markers, noise_mm: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """What a tracker reports for a tool at ``poses`` (tracker_from_tool, (N, 4, 4)).

    Returns ``(observed_poses, marker_points)``: the spheres' positions with
    Gaussian noise (N, M, 3) and the poses fitted to them.
    """
    p = np.asarray(poses, dtype=np.float64)
    m = np.asarray(markers, dtype=np.float64)
    pts = np.einsum("nij,mj->nmi", p[:, :3, :3], m) + p[:, None, :3, 3]
    if noise_mm > 0:
        pts = pts + rng.normal(0.0, noise_mm, pts.shape)
        r, t = rigid_fit_batch(m, pts)
        out = np.tile(np.eye(4), (len(p), 1, 1))
        out[:, :3, :3] = r
        out[:, :3, 3] = t
        return out, pts
    return p.copy(), pts


# ---------------------------------------------------------------- pivot

@dataclass(frozen=True)
class PivotSimulation:
    """A stylus pivoting in a divot: ``poses`` are ref_from_marker as the tracker reports them."""

    poses: np.ndarray
    marker_points: np.ndarray
    markers: np.ndarray
    tip: np.ndarray
    pivot: np.ndarray
    outliers: np.ndarray


def simulate_pivot(n_poses: int = 60, tip=(2.0, 40.0, -155.0), pivot=(30.0, -20.0, -900.0),
                   max_tilt_deg: float = 35.0, marker_noise_mm: float = 0.0,
                   outlier_fraction: float = 0.0, outlier_mm: float = 8.0,
                   markers=STYLUS_MARKERS, seed=0) -> PivotSimulation:
    """Poses of a stylus tilted up to ``max_tilt_deg`` about random axes, tip in the divot.

    An outlier pose has the tip ``outlier_mm`` away from the divot in a random
    direction (the tip slipped).
    """
    rng = _rng(seed)
    tip = np.asarray(tip, dtype=np.float64)
    pivot = np.asarray(pivot, dtype=np.float64)
    base = Rotation.from_euler("xyz", [0.3, -0.2, 0.5]).as_matrix()
    rot = base @ random_rotations(n_poses, np.radians(max_tilt_deg), rng)
    outliers = np.zeros(n_poses, dtype=bool)
    n_out = int(round(outlier_fraction * n_poses))
    if n_out:
        outliers[rng.choice(n_poses, n_out, replace=False)] = True
    where = np.tile(pivot, (n_poses, 1))
    shift = rng.normal(size=(n_out, 3))
    where[outliers] += outlier_mm * shift / np.linalg.norm(shift, axis=1, keepdims=True)
    poses = np.tile(np.eye(4), (n_poses, 1, 1))
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = where - rot @ tip
    observed, pts = observe_markers(poses, markers, marker_noise_mm, rng)
    return PivotSimulation(poses=observed, marker_points=pts, markers=np.asarray(markers, float),
                           tip=tip, pivot=pivot, outliers=outliers)


# ---------------------------------------------------------------- TCP

@dataclass(frozen=True)
class ThreePointSimulation:
    """Seed 004's TCP: points P1, P2, P3 digitised in the tracker, the marker pose at that time."""

    points: np.ndarray           # (3, 3) P1, P2, P3 in the tracker frame
    tracker_from_marker: np.ndarray
    marker_from_tcp: np.ndarray  # truth


def simulate_three_point_tcp(tube_length_mm: float = 60.0, guide_offset_mm: float = 25.0,
                             point_noise_mm: float = 0.0, seed=0) -> ThreePointSimulation:
    """A guiding tube (P1 → P2 its axis, P3 on the guide) digitised by a tracked pointer."""
    rng = _rng(seed)
    marker_from_tcp = make_transform(Rotation.from_euler("zyx", [0.4, -0.3, 1.1]).as_matrix(),
                                     [40.0, -15.0, 120.0])
    local = np.array([[0.0, 0.0, tube_length_mm], [0.0, 0.0, 0.0],
                      [guide_offset_mm, 0.0, 0.4 * tube_length_mm]])  # P1, P2, P3 in O_t
    tracker_from_marker = make_transform(Rotation.from_euler("xyz", [2.0, 0.3, -0.7]).as_matrix(),
                                         [-120.0, 60.0, -1100.0])
    pts = apply(tracker_from_marker @ marker_from_tcp, local)
    if point_noise_mm:
        pts = pts + rng.normal(0.0, point_noise_mm, pts.shape)
    return ThreePointSimulation(points=pts, tracker_from_marker=tracker_from_marker,
                                marker_from_tcp=marker_from_tcp)


@dataclass(frozen=True)
class FourPostureSimulation:
    """Seed 003's four-posture TCP: flange poses (base_from_flange), the tool tip on one point."""

    base_from_flange: np.ndarray
    tcp: np.ndarray        # tool tip in the flange frame (truth)
    point: np.ndarray      # the touched point in the base frame (truth)


def simulate_four_posture(n_postures: int = 4, tcp=(3.0, -2.0, 185.0),
                          point=(450.0, -120.0, 210.0), max_tilt_deg: float = 40.0,
                          min_tilt_deg: float = 20.0, robot_noise_mm: float = 0.0,
                          robot_noise_deg: float = 0.0, seed=0) -> FourPostureSimulation:
    """The arm touches one fixed point with its tool tip in ``n_postures`` tilted postures."""
    rng = _rng(seed)
    tcp = np.asarray(tcp, dtype=np.float64)
    point = np.asarray(point, dtype=np.float64)
    down = Rotation.from_euler("x", np.pi).as_matrix()  # tool pointing down
    rot = down @ random_rotations(n_postures, np.radians(max_tilt_deg), rng,
                                  np.radians(min_tilt_deg))
    actual = np.tile(np.eye(4), (n_postures, 1, 1))
    actual[:, :3, :3] = rot
    actual[:, :3, 3] = point - rot @ tcp
    # the controller reports the commanded pose; the arm sits a little off it
    reported = perturb_poses(actual, np.radians(robot_noise_deg), robot_noise_mm, rng)
    return FourPostureSimulation(base_from_flange=reported, tcp=tcp, point=point)


# ---------------------------------------------------------------- dual arm

@dataclass(frozen=True)
class DualArmSimulation:
    """Tool tips of two arms touching at shared points, recorded in both bases."""

    points_ib: np.ndarray
    points_pb: np.ndarray
    pb_from_ib: np.ndarray


def simulate_dual_arm(n_points: int = 6, noise_mm: float = 0.0, seed=0,
                      pb_from_ib=None) -> DualArmSimulation:
    """Asymmetric touch points in the imaging base, mapped to the puncture base, with noise."""
    rng = _rng(seed)
    if pb_from_ib is None:
        pb_from_ib = make_transform(Rotation.from_euler("z", np.radians(172.0)).as_matrix()
                                    @ Rotation.from_euler("x", np.radians(3.0)).as_matrix(),
                                    [980.0, 35.0, -12.0])
    # distinct radii and heights: no symmetry that would let a swapped pair fit
    angles = np.sort(rng.uniform(0, 2 * np.pi, n_points))
    radii = np.linspace(120.0, 260.0, n_points) + rng.uniform(-10, 10, n_points)
    pts = np.column_stack([500.0 + radii * np.cos(angles), radii * np.sin(angles),
                           150.0 + np.linspace(0.0, 140.0, n_points)[rng.permutation(n_points)]])
    ib = pts + rng.normal(0.0, noise_mm, pts.shape) if noise_mm else pts.copy()
    pb = apply(pb_from_ib, pts)
    if noise_mm:
        pb = pb + rng.normal(0.0, noise_mm, pb.shape)
    return DualArmSimulation(points_ib=ib, points_pb=pb, pb_from_ib=np.asarray(pb_from_ib, float))


# ---------------------------------------------------------------- hand-eye

@dataclass(frozen=True)
class HandEyeSimulation:
    """Robot poses and the sensor's observations of the target, for AX = XB.

    ``setup="eye-to-hand"``: the sensor (tracker, camera) is fixed and the
    target (marker) rides on the flange; ``"eye-in-hand"``: the sensor rides
    on the flange and the target is fixed. Either way ``flange_from_mounted``
    and ``base_from_fixed`` are the truth.
    """

    base_from_flange: np.ndarray
    sensor_from_target: np.ndarray
    flange_from_mounted: np.ndarray
    base_from_fixed: np.ndarray
    setup: str
    outliers: np.ndarray


def _default_hand_eye_truth(setup: str) -> tuple[np.ndarray, np.ndarray]:
    flange_from_mounted = make_transform(
        Rotation.from_euler("zyx", [0.6, -0.25, 0.15]).as_matrix(), [35.0, -60.0, 95.0])
    if setup == "eye-to-hand":
        base_from_fixed = make_transform(
            Rotation.from_euler("zyx", [2.4, 0.1, -1.9]).as_matrix(), [1500.0, 250.0, 900.0])
    else:
        base_from_fixed = make_transform(
            Rotation.from_euler("zyx", [0.3, 0.05, 3.0]).as_matrix(), [550.0, 80.0, -20.0])
    return flange_from_mounted, base_from_fixed


def simulate_hand_eye(n_poses: int = 20, setup: str = "eye-to-hand",
                      max_rotation_deg: float = 35.0, workspace_mm: float = 150.0,
                      marker_noise_mm: float = 0.0, robot_noise_mm: float = 0.0,
                      robot_noise_deg: float = 0.0, outlier_fraction: float = 0.0,
                      markers=ROBOT_MARKERS, seed=0, flange_from_mounted=None,
                      base_from_fixed=None) -> HandEyeSimulation:
    """Robot poses about a working point and the observations the sensor makes at each.

    An outlier pose has its observation displaced by 20 mm and turned by 5°.
    """
    if setup not in ("eye-to-hand", "eye-in-hand"):
        raise ValueError(f"setup: expected 'eye-to-hand' or 'eye-in-hand', got {setup!r}")
    rng = _rng(seed)
    x_true, y_true = _default_hand_eye_truth(setup)
    x_true = x_true if flange_from_mounted is None else np.asarray(flange_from_mounted, float)
    y_true = y_true if base_from_fixed is None else np.asarray(base_from_fixed, float)
    centre = make_transform(Rotation.from_euler("x", np.pi).as_matrix(), [500.0, 0.0, 400.0])
    actual = np.tile(centre, (n_poses, 1, 1))
    actual[:, :3, :3] = centre[:3, :3] @ random_rotations(n_poses, np.radians(max_rotation_deg),
                                                          rng, np.radians(5.0))
    actual[:, :3, 3] += rng.uniform(-workspace_mm, workspace_mm, (n_poses, 3))
    reported = perturb_poses(actual, np.radians(robot_noise_deg), robot_noise_mm, rng)
    if setup == "eye-to-hand":  # tracker_from_marker = tracker_from_base · base_from_flange · X
        true_obs = invert(y_true) @ actual @ x_true
    else:                       # camera_from_target = X⁻¹ · flange_from_base · base_from_target
        true_obs = invert(x_true) @ np.linalg.inv(actual) @ y_true
    observed, _ = observe_markers(true_obs, markers, marker_noise_mm, rng)
    outliers = np.zeros(n_poses, dtype=bool)
    n_out = int(round(outlier_fraction * n_poses))
    if n_out:
        idx = rng.choice(n_poses, n_out, replace=False)
        outliers[idx] = True
        glitch = make_transform(Rotation.from_rotvec([0.0, np.radians(5.0), 0.0]).as_matrix(),
                                [20.0, 0.0, 0.0])
        observed[idx] = observed[idx] @ glitch
    return HandEyeSimulation(base_from_flange=reported, sensor_from_target=observed,
                             flange_from_mounted=x_true, base_from_fixed=y_true, setup=setup,
                             outliers=outliers)


@dataclass(frozen=True)
class TrajectorySimulation:
    """Seed 004's recording: straight flange moves along base x, y, z, then turns about its origin.

    ``segments`` maps ``"x"``, ``"y"``, ``"z"``, ``"rotation"`` to
    ``(base_from_flange, tracker_from_marker)`` stacks.
    """

    segments: dict
    flange_from_marker: np.ndarray
    base_from_tracker: np.ndarray


def simulate_trajectory_hand_eye(steps: int = 10, step_mm: float = 10.0,
                                 n_rotations: int = 12, max_rotation_deg: float = 30.0,
                                 marker_noise_mm: float = 0.0, robot_noise_mm: float = 0.0,
                                 robot_noise_deg: float = 0.0, markers=ROBOT_MARKERS,
                                 seed=0) -> TrajectorySimulation:
    """The motions seed 004 (section 3.2, Fig. 4–5) records, seen by a fixed tracker."""
    rng = _rng(seed)
    x_true, y_true = _default_hand_eye_truth("eye-to-hand")
    start = make_transform(Rotation.from_euler("x", np.pi).as_matrix(), [450.0, -50.0, 350.0])
    segments = {}
    for axis, name in enumerate("xyz"):
        poses = np.tile(start, (steps, 1, 1))
        poses[:, axis, 3] += step_mm * np.arange(steps)
        segments[name] = poses
    rot = start[:3, :3] @ random_rotations(n_rotations, np.radians(max_rotation_deg), rng,
                                           np.radians(5.0))
    turn = np.tile(start, (n_rotations, 1, 1))
    turn[:, :3, :3] = rot
    segments["rotation"] = turn
    out = {}
    for name, commanded in segments.items():
        actual = perturb_poses(commanded, np.radians(robot_noise_deg), robot_noise_mm, rng)
        obs, _ = observe_markers(invert(y_true) @ actual @ x_true, markers, marker_noise_mm, rng)
        out[name] = (commanded, obs)
    return TrajectorySimulation(segments=out, flange_from_marker=x_true, base_from_tracker=y_true)


# ---------------------------------------------------------------- seed 000

@dataclass(frozen=True)
class InstrumentPlaneSimulation:
    """A fixed probe watching a robot-held instrument (seed 000).

    ``blobs`` (N, 2) are the blob centroids (u, v) in pixels; the instrument
    axis is the flange's z axis through its origin. Truth: ``us2d_from_base``
    and the scales ``pixels_per_mm`` (k_x, k_y).
    """

    base_from_flange: np.ndarray
    blobs: np.ndarray
    us2d_from_base: np.ndarray
    pixels_per_mm: np.ndarray
    outliers: np.ndarray


def simulate_instrument_plane(n_poses: int = 25, blob_noise_px: float = 0.0,
                              robot_noise_mm: float = 0.0, robot_noise_deg: float = 0.0,
                              outlier_fraction: float = 0.0, pixels_per_mm=(1.83, 1.81),
                              field_mm=(60.0, 120.0), seed=0) -> InstrumentPlaneSimulation:
    """Instrument poses crossing the image plane at random points and angles.

    Each axis meets the plane inside ``field_mm`` (width, depth) at 25–65°
    from the plane's normal, with the flange origin 60–160 mm before the
    plane. The default scales are those seed 000 identified (1.83, 1.81
    pixel/mm). An outlier blob is 15 pixels off (an artefact taken for the
    instrument).
    """
    rng = _rng(seed)
    k = np.asarray(pixels_per_mm, dtype=np.float64)
    us2d_from_base = make_transform(
        Rotation.from_euler("xyz", [0.05, -0.08, 1.75]).as_matrix(), [291.1, 217.4, 251.7])
    base_from_us2d = invert(us2d_from_base)
    m = np.column_stack([rng.uniform(-field_mm[0] / 2, field_mm[0] / 2, n_poses),
                         rng.uniform(10.0, field_mm[1], n_poses), np.zeros(n_poses)])
    tilt = rng.uniform(np.radians(25.0), np.radians(65.0), n_poses)
    azim = rng.uniform(0, 2 * np.pi, n_poses)
    axis = np.column_stack([np.sin(tilt) * np.cos(azim), np.sin(tilt) * np.sin(azim),
                            np.cos(tilt)])
    depth = rng.uniform(60.0, 160.0, n_poses)
    origin = m - depth[:, None] * axis
    poses = np.tile(np.eye(4), (n_poses, 1, 1))
    for i in range(n_poses):
        z = axis[i]
        helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = np.cross(helper, z)
        x /= np.linalg.norm(x)
        r = np.column_stack([x, np.cross(z, x), z])
        twist = Rotation.from_rotvec([0.0, 0.0, rng.uniform(-np.pi, np.pi)]).as_matrix()
        poses[i, :3, :3] = r @ twist
        poses[i, :3, 3] = origin[i]
    actual = base_from_us2d @ poses
    reported = perturb_poses(actual, np.radians(robot_noise_deg), robot_noise_mm, rng)
    blobs = m[:, :2] * k
    if blob_noise_px:
        blobs = blobs + rng.normal(0.0, blob_noise_px, blobs.shape)
    outliers = np.zeros(n_poses, dtype=bool)
    n_out = int(round(outlier_fraction * n_poses))
    if n_out:
        idx = rng.choice(n_poses, n_out, replace=False)
        outliers[idx] = True
        blobs[idx] += 15.0 * np.array([0.6, 0.8])
    return InstrumentPlaneSimulation(base_from_flange=reported, blobs=blobs,
                                     us2d_from_base=us2d_from_base, pixels_per_mm=k,
                                     outliers=outliers)
