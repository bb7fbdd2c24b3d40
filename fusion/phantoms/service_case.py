"""A simulated operating-room case for the service: a session folder and a stream of frames.

The frames and the 3D US volume come from the slice-registration simulator
(:func:`fusion.phantoms.slice_pairs.make_slice_pairs`: the digital abdomen's 3D US at
a reference breath-hold and 2D frames cut, with fresh speckle, at known
``us2d_from_us3d``). Around them this module places a robot set-up with
plausible, fixed calibrations (``if_from_us2d``, ``pb_from_ib``) and the
volume's reference place in the imaging arm's base ``ib_from_us3d``, and
makes the liver move: at frame ``k`` (time ``k / rate_hz``) the volume's
content is shifted by ``d(t) = motion_scale · P(t)`` with seed 003 eq. 7's
breathing ``P(t) = a cos²(π t / T − π/2)``. The flange pose the robot would
report for a frame follows from the truth,

    ib_from_if = ib_from_us3d(t) @ us2d_from_us3d⁻¹ @ if_from_us2d⁻¹,
    ib_from_us3d(t) = ib_from_us3d @ Translation(d(t)),

so the service's warm start (which knows the probe motion, not the liver's)
is off by ``d(t)`` and the registration has to find it; the true
``pb_from_ct(t) = pb_from_ib @ ib_from_us3d(t) @ us3d_from_ct``.

With ``phantom_plan`` the CT side is the phantom's own (``us3d_from_ct`` of
the abdomen case and the first tumour centroid as the target); without it
(faster, for tests) ``us3d_from_ct`` is a fixed rigid transform and the
target the volume's centre, which is all the service's chain needs.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib import transforms as tf
from fusion.phantoms import abdomen, slice_pairs
from fusion.service.session import create_session

__all__ = ["StreamFrame", "ServiceCase", "CALIBRATIONS", "SMALL_SEARCH", "make_service_case",
           "cached_service_case"]

# Fixed, plausible set-up (LPS mm): probe calibration, dual-arm calibration, and where the
# 3D US volume sat in the imaging arm's base at the reference breath-hold.
CALIBRATIONS = {
    "if_from_us2d": tf.transform_from_euler([0.04, -0.03, 1.55, 14.0, -38.0, 92.0]),
    "pb_from_ib": tf.transform_from_euler([0.0, 0.02, 3.10, 820.0, 45.0, -12.0]),
    "ib_from_us3d": tf.transform_from_euler([2.9, 0.1, -0.3, 420.0, 160.0, 180.0]),
}
# A small custom search (two levels, 3 labels, a few iterations, a short Levenberg–Marquardt
# refinement) for tests and quick runs on a busy machine; ``fast`` is the real default.
# The simulated stream cycles through a few probe views, so the flange jumps 10-28 mm and
# 5-12 degrees from one frame to the next, which the service's consistency check rightly calls
# doubtful. Sessions that stream it for transport, memory or latency turn the check off.
CONSISTENCY_OFF = {"consistency": {"max_pose_step_mm": None, "max_pose_step_deg": None,
                                   "max_similarity_ratio": None}}
SMALL_SEARCH = {
    "preset": "small", "labels": 3, "shrink": 0.2, "device": "cpu",
    "levels": [
        {"factor": 2, "rotation_radius": 0.05, "translation_radius": 2.0, "max_iterations": 6,
         "patience": 3, "pixels": 800},
        {"factor": 1, "rotation_radius": 0.02, "translation_radius": 0.5, "max_iterations": 0,
         "pixels": 3000, "refine_iterations": 6},
    ],
}
_SYNTHETIC_US3D_FROM_CT = tf.transform_from_euler([0.05, -0.08, 0.12, 95.0, -40.0, 30.0])


@dataclass
class StreamFrame:
    """One frame to send and the truth to check the answer against."""

    pixels: np.ndarray  # (rows, cols) uint8
    spacing: tuple[float, float]
    ib_from_if: np.ndarray
    us2d_from_us3d: np.ndarray
    pb_from_ct: np.ndarray
    target_pb: np.ndarray
    liver_offset_mm: np.ndarray
    time_s: float


@dataclass
class ServiceCase:
    session: Path
    frames: list[StreamFrame]
    us3d_from_ct: np.ndarray
    entry_ct: np.ndarray
    target_ct: np.ndarray


def make_service_case(out_dir, seed: int = 3, size: str = "small", poses: int = 4,
                      n_frames: int | None = None, rate_hz: float = 10.0,
                      motion_scale: float = 0.25, image_shape=None, image_spacing=None,
                      settings: dict | None = None, phantom_plan: bool = True) -> ServiceCase:
    """Write a session folder at ``out_dir``; return it and ``n_frames`` frames (default ``poses``).

    ``size``/``image_shape``/``image_spacing`` go to the slice simulator;
    ``settings`` overrides the session's defaults (e.g. a smaller search).
    """
    pairs = slice_pairs.make_slice_pairs(int(seed), poses=int(poses), size=size,
                                         image_shape=image_shape, image_spacing=image_spacing,
                                         device="cpu")
    volume = pairs[0].us3d
    if phantom_plan:
        case = abdomen.make_abdomen_case(int(seed), pairs[0].breath_holds_s[0], size)
        us3d_from_ct = case.us3d_from_ct
        target_ct = case.landmarks_ct[0]
    else:
        us3d_from_ct = _SYNTHETIC_US3D_FROM_CT
        size_vox = np.asarray(volume.GetSize(), dtype=np.float64)
        centre = np.asarray(volume.TransformContinuousIndexToPhysicalPoint(
            ((size_vox - 1) / 2.0).tolist()))
        target_ct = tf.apply(tf.invert(us3d_from_ct), centre)[0]
    # Entry 80 mm from the target, anterior and to the right (LPS: −y anterior, −x right).
    entry_ct = target_ct + 80.0 * np.array([-0.3, -0.9, 0.3]) / np.linalg.norm([-0.3, -0.9, 0.3])
    cal = CALIBRATIONS
    shape = pairs[0].us2d.shape
    fan = np.logical_or.reduce([p.fan for p in pairs])
    out = create_session(out_dir, volume, us3d_from_ct, cal["if_from_us2d"], cal["pb_from_ib"],
                         cal["ib_from_us3d"], entry_ct, target_ct, (shape[1], shape[0]),
                         pairs[0].spacing, settings=settings, fan=fan,
                         name=f"simulated abdomen seed {seed}")
    frames = []
    for k in range(int(poses if n_frames is None else n_frames)):
        pair = pairs[k % len(pairs)]
        t = k / float(rate_hz)
        offset = motion_scale * abdomen.breathing_displacement(t)
        ib_from_us3d_t = cal["ib_from_us3d"] @ tf.make_transform(None, offset)
        ib_from_if = (ib_from_us3d_t @ tf.invert(pair.us2d_from_us3d)
                      @ tf.invert(cal["if_from_us2d"]))
        pb_from_ct = cal["pb_from_ib"] @ ib_from_us3d_t @ us3d_from_ct
        frames.append(StreamFrame(pixels=pair.us2d, spacing=pair.spacing, ib_from_if=ib_from_if,
                                  us2d_from_us3d=pair.us2d_from_us3d, pb_from_ct=pb_from_ct,
                                  target_pb=tf.apply(pb_from_ct, target_ct)[0],
                                  liver_offset_mm=np.asarray(offset, dtype=np.float64),
                                  time_s=t))
    return ServiceCase(session=out, frames=frames, us3d_from_ct=us3d_from_ct,
                       entry_ct=np.asarray(entry_ct), target_ct=np.asarray(target_ct))


_ARRAYS = ("pixels", "spacing", "ib_from_if", "us2d_from_us3d", "pb_from_ct", "target_pb",
           "liver_offset_mm", "time_s")


def _source_bytes(module) -> bytes:
    """The source of a module, or of every module of a package."""
    path = Path(module.__file__)
    files = sorted(path.parent.glob("*.py")) if path.name == "__init__.py" else [path]
    return b"".join(f.read_bytes() for f in files)


def cached_service_case(cache_dir, dest, **kwargs) -> ServiceCase:
    """:func:`make_service_case` once per ``cache_dir`` and arguments; a fresh copy at ``dest``.

    The case (session folder and frames) is kept under ``cache_dir`` keyed by
    the arguments and the source of the simulators that made it; each call
    copies the session folder to ``dest`` (which must not exist) so every
    caller gets its own, empty store.
    """
    h = hashlib.sha256(json.dumps(kwargs, sort_keys=True, default=str).encode())
    for module in (abdomen, slice_pairs, slice_pairs.slicing, sys.modules[__name__],
                   sys.modules[create_session.__module__]):
        h.update(_source_bytes(module))  # code changed: build anew
    key = h.hexdigest()
    root = Path(cache_dir) / key[:16]
    if not (root / "frames.npz").is_file():
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
        tmp = root.with_name(f".{root.name}.tmp-{secrets.token_hex(4)}")
        tmp.mkdir()
        try:
            case = make_service_case(tmp / "session", **kwargs)
            np.savez_compressed(
                tmp / "frames.npz", us3d_from_ct=case.us3d_from_ct, entry_ct=case.entry_ct,
                target_ct=case.target_ct,
                **{k: np.stack([np.asarray(getattr(f, k)) for f in case.frames])
                   for k in _ARRAYS})
            if root.exists():  # built meanwhile by someone else: keep theirs
                shutil.rmtree(tmp)
            else:
                os.replace(tmp, root)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    shutil.copytree(root / "session", dest)
    data = np.load(root / "frames.npz")
    frames = [StreamFrame(pixels=data["pixels"][i], spacing=tuple(data["spacing"][i].tolist()),
                          ib_from_if=data["ib_from_if"][i],
                          us2d_from_us3d=data["us2d_from_us3d"][i],
                          pb_from_ct=data["pb_from_ct"][i], target_pb=data["target_pb"][i],
                          liver_offset_mm=data["liver_offset_mm"][i],
                          time_s=float(data["time_s"][i]))
              for i in range(len(data["pixels"]))]
    return ServiceCase(session=Path(dest), frames=frames, us3d_from_ct=data["us3d_from_ct"],
                       entry_ct=data["entry_ct"], target_ct=data["target_ct"])
