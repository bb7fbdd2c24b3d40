"""The cases of ``usnav bench slice-registration --suite``: each a 3D US and 2D frames with truth.

- ``abdomen``: the digital abdomen of :mod:`fusion.phantoms.slice_pairs`,
  seed 003 §V-B (a 600 × 500 image at 0.25 mm with its fan, independent
  speckle), starts U(±0.2 rad, ±10 mm) and §V-B's U(±0.6 rad, ±15 mm);
- ``bone``: PLUS's tracked L14 bone sweep (21 frames of 820 × 616 at 0.085
  mm, 7.7 mm of sweep): each interior frame k against the volume compounded
  (:func:`fusion.reconstruction.volume.reconstruct_volume`, 0.5 mm, holes
  filled) from the frames more than 1 mm from it; truth = the tracked pose;
  starts U(±0.1 rad, ±5 mm) and U(±0.2 rad, ±10 mm);
- ``linear-seed003-f32``, ``linear-fine-u8``, ``linear-coarse-f32``: the
  independent generator :mod:`fusion.phantoms.linear_probe` at its three
  geometries, starts U(±0.1 rad, ±5 mm) and U(±0.2 rad, ±10 mm).

Every case is a list of groups (one 3D US, the frames registered to it), built
when the suite reaches it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from calib import transforms as tf

__all__ = ["CASES", "Frame", "Group", "build_case", "bone_noise_floor"]

CASES = ("abdomen", "bone", "linear-seed003-f32", "linear-fine-u8", "linear-coarse-f32")
SMALL_STARTS = ((0.1, 5.0), (0.2, 10.0))
PROTOCOL_STARTS = ((0.2, 10.0), (0.6, 15.0))
BONE_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "plus-bone-l14"
EXCLUDE_MM = 1.0  # frames this close to the test frame are left out of its volume


@dataclass
class Frame:
    image: np.ndarray
    spacing: tuple[float, float]
    mask: np.ndarray
    truth: np.ndarray  # (6,) us2d_from_us3d parameters
    label: str


@dataclass
class Group:
    volume: object  # sitk.Image
    frames: list[Frame]


@dataclass
class Case:
    name: str
    description: str
    start_ranges: tuple[tuple[float, float], ...]
    groups: list[Group] = field(default_factory=list)
    notes: dict = field(default_factory=dict)


def _abdomen(quick: bool, seed: int) -> Case:
    from fusion.phantoms.slice_pairs import make_slice_pairs

    anatomies, poses, size = (1, 2, "paper") if quick else (5, 3, "paper")
    case = Case("abdomen", "digital abdomen, seed 003 §V-B: 3D US 460×375×128 at 0.34×0.34×0.66 "
                "mm, 2D US 600×500 at 0.25 mm with its fan, independent speckle",
                PROTOCOL_STARTS)
    for a in range(anatomies):
        made = make_slice_pairs(seed + 3 + a, poses=poses, size=size,
                                breath_hold_s=0.5 * (a % 4), device="cpu")
        case.groups.append(Group(made[0].us3d, [
            Frame(p.us2d, p.spacing, p.fan, p.params, f"phantom {p.seed} pose {p.pose}")
            for p in made]))
    return case


def _subsequence(seq, keep: np.ndarray):
    keep = np.asarray(keep)
    return replace(seq, frames=seq.frames[keep],
                   timestamps=None if seq.timestamps is None else seq.timestamps[keep],
                   transforms={k: v[keep] for k, v in seq.transforms.items()},
                   statuses={k: v[keep] for k, v in seq.statuses.items()},
                   frame_fields={k: [v[i] for i in keep] for k, v in seq.frame_fields.items()})


def _bone_data():
    from calib.io.plus_config import load_image_to_probe
    from calib.io.sequence import read_sequence
    from fusion.reconstruction.volume import image_to_reference

    seq = read_sequence(BONE_DIR / "BoneUltrasound_L14.igs.mha")
    probe_from_image = load_image_to_probe(BONE_DIR / "BoneUltrasound_L14_config.xml")
    ref_from_image, _ = image_to_reference(seq, probe_from_image, "Reference")
    spacing = np.linalg.norm(ref_from_image[0, :3, :2], axis=0)
    # The image's ultrasound region: the rectangle where any frame has signal.
    any_signal = seq.frames.max(axis=0) > 0
    rows, cols = np.nonzero(any_signal)
    mask = np.zeros(any_signal.shape, bool)
    mask[rows.min():rows.max() + 1, cols.min():cols.max() + 1] = True
    us2d_from_ref = []
    for m in ref_from_image:
        r = tf.orthonormalize(m[:3, :3] / np.linalg.norm(m[:3, :3], axis=0))
        us2d_from_ref.append(tf.invert(tf.make_transform(r, m[:3, 3])))
    return seq, probe_from_image, np.array(us2d_from_ref), (float(spacing[0]),
                                                             float(spacing[1])), mask


def _fan_points(mask: np.ndarray, spacing, step: int = 9) -> np.ndarray:
    rows, cols = np.nonzero(mask)
    pts = np.column_stack([cols * spacing[0], rows * spacing[1], np.zeros(len(rows))])
    return pts[::step]


def _fan_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(tf.apply(tf.invert(a), points)
                                        - tf.apply(tf.invert(b), points), axis=1)))


def bone_noise_floor(us2d_from_ref: np.ndarray, mask: np.ndarray, spacing, frames) -> dict:
    """Tracking noise: each frame's tracked pose against the midpoint of its two neighbours.

    The sweep is smooth over three frames (0.2–0.8 mm apart), so the distance
    of a frame's pose from the pose halfway between its neighbours (mean
    translation, rotation halfway) bounds the tracking jitter from above.
    """
    from scipy.spatial.transform import Rotation, Slerp

    pts = _fan_points(mask, spacing)
    tre, rot, trans = [], [], []
    for k in frames:
        a, b = us2d_from_ref[k - 1], us2d_from_ref[k + 1]
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix([a[:3, :3], b[:3, :3]]))
        mid = tf.make_transform(slerp([0.5]).as_matrix()[0], 0.5 * (a[:3, 3] + b[:3, 3]))
        tre.append(_fan_distance(pts, mid, us2d_from_ref[k]))
        pm, pk = tf.euler_from_transform(mid), tf.euler_from_transform(us2d_from_ref[k])
        rot.append(float(np.linalg.norm(pm[:3] - pk[:3])))
        trans.append(float(np.linalg.norm(pm[3:] - pk[3:])))
    return {"fan_tre_median_mm": float(np.median(tre)), "fan_tre_max_mm": float(np.max(tre)),
            "rotation_median_rad": float(np.median(rot)),
            "translation_median_mm": float(np.median(trans)),
            "method": "tracked pose of frame k vs the pose halfway between frames k-1 and k+1"}


def _bone(quick: bool, seed: int) -> Case:
    from fusion.reconstruction.volume import reconstruct_volume

    seq, probe_from_image, us2d_from_ref, spacing, mask = _bone_data()
    pts = _fan_points(mask, spacing)
    n = len(seq)
    interior = []
    for k in range(1, n - 1):
        far = [j for j in range(n) if _fan_distance(pts, us2d_from_ref[j], us2d_from_ref[k])
               > EXCLUDE_MM]
        if any(j < k for j in far) and any(j > k for j in far):
            interior.append((k, far))
    if quick:
        interior = [interior[len(interior) // 3], interior[(2 * len(interior)) // 3]]
    case = Case("bone", "PLUS L14 bone sweep: frame k (820×616 at 0.085 mm) against the volume "
                f"compounded at 0.5 mm (holes filled) from the frames over {EXCLUDE_MM:g} mm "
                "from it; truth = tracked pose", SMALL_STARTS)
    for k, far in interior:
        volume, _ = reconstruct_volume(_subsequence(seq, np.array(far)), probe_from_image,
                                       "Reference", spacing=0.5, fill=True, device="cpu")
        case.groups.append(Group(volume, [Frame(seq.frames[k], spacing, mask,
                                                tf.euler_from_transform(us2d_from_ref[k]),
                                                f"frame {k} ({len(far)} frames compounded)")]))
    case.notes["tracking_noise_floor"] = bone_noise_floor(
        us2d_from_ref, mask, spacing, [k for k, _ in interior])
    case.notes["test_frames"] = [k for k, _ in interior]
    return case


def _linear(name: str, quick: bool, seed: int) -> Case:
    from fusion.phantoms.linear_probe import GEOMETRIES, make_linear_probe_pairs

    _, geometry, kind = name.split("-")
    dtype = {"f32": "float32", "u8": "uint8"}[kind]
    g = GEOMETRIES[geometry]
    tissues, poses = (1, 2) if quick else (3, 3)
    case = Case(name, f"independent linear-probe generator: 3D US {'×'.join(map(str, g['volume']))}"
                f" at {'×'.join(map(str, g['voxel']))} mm ({dtype}), 2D US "
                f"{g['image'][1]}×{g['image'][0]} at {g['pixel']} mm, no fan", SMALL_STARTS)
    for t in range(tissues):
        pairs = make_linear_probe_pairs(seed + 100 * t + 1, geometry, dtype, poses)
        case.groups.append(Group(pairs[0].us3d, [
            Frame(p.us2d, p.spacing, p.mask, p.params, f"tissue {t} pose {i}")
            for i, p in enumerate(pairs)]))
    return case


def build_case(name: str, quick: bool = False, seed: int = 0) -> Case:
    """The case ``name`` (:data:`CASES`) with its volumes and frames."""
    if name == "abdomen":
        return _abdomen(quick, seed)
    if name == "bone":
        return _bone(quick, seed)
    if name in CASES:
        return _linear(name, quick, seed)
    raise ValueError(f"--cases: unknown case {name!r} (have {', '.join(CASES)})")
