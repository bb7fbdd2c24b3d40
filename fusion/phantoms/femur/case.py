"""The digital femur case: the simulated sweep, its ground truth and writer.

``style`` picks the look of the images (:data:`~fusion.phantoms.femur.render.STYLES`):
``digital`` (seed 002's) or ``fascia`` (bright fascia lines, a grey shadow and black
columns beside the field, like the real ``plus-bone-l14`` recording); the leg, the
robot poses and the truth are the same for one seed.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from calib import transforms as tf
from calib.io import (
    TrackedSequence,
    atomic_path,
    atomic_write,
    write_matrix,
    write_sequence,
    write_transforms_json,
)
from fusion.choices import FEMUR_SIZES as SIZES  # paper, small, tiny: what each size is
from fusion.phantoms.femur.anatomy import FemurAnatomy, _make_anatomy, femur_surface_mesh
from fusion.phantoms.femur.render import (
    DISPLAY_GAIN,
    ECHO_AMPLITUDE,
    ECHO_SIGMA_MM,
    PSF_SIGMA_MM,
    STYLES,
    _render_slice,
    _Texture,
)
from fusion.phantoms.femur.robot import (
    _probe_from_image,
    _robot_fixed,
    _rot,
    _smooth_sway,
    calibration_chain,
)

SLICE_SPACING_MM = 0.6061  # seed 002 §IV: 297 images over 18 cm
VISIBLE_ANGLE_DEG = 60.0


@dataclass
class FemurCase:
    """One simulated sweep: the tracked sequence and its ground truth.

    ``sequence`` holds the frames, ``ProbeToTrackerTransform`` (the robot
    chain T0·T1·T2·T3, world ← probe), ``EndEffectorToRobotBaseTransform``
    (T1) and ``ImageToProbeTransform`` (P) per frame. ``clean`` are the
    noise-free images (float32, None unless asked for). ``shift_px`` (N, 2)
    is the true in-plane displacement (u, v) of the image content against
    where the recorded poses put it; ``shift_mm`` the same in mm.
    ``leg_from_probe`` (N, 4, 4) is the true probe pose relative to the leg at
    rest (which is the world frame): compounding with it places every pixel
    where the anatomy is.
    """

    seed: int
    size: str
    sequence: TrackedSequence
    probe_from_image: np.ndarray
    robot: dict[str, np.ndarray]
    anatomy: FemurAnatomy
    shift_px: np.ndarray
    shift_mm: np.ndarray
    leg_from_probe: np.ndarray
    clean: np.ndarray | None
    z_sweep: tuple[float, float]
    pixel_mm: float
    seconds: float = 0.0
    style: str = "digital"
    field_columns: tuple[int, int] | None = None   # first, last imaged column; None: all

    def surface_mesh(self, canal: bool = False):
        """True bone surface (or canal), world frame at the leg's rest pose, LPS mm."""
        lo, hi = self.anatomy.z_range
        return femur_surface_mesh(self.anatomy, lo, hi, canal=canal)

    def visible_surface_points(self, step_mm: float = 0.5) -> np.ndarray:
        """(M, 3) points of the true surface the probe sees: normal within 60° of the beam
        (towards the probe, −y), inside the swept heights and the image's lateral extent."""
        z0, z1 = sorted(self.z_sweep)
        zs = np.arange(z0, z1 + 1e-9, step_mm)
        theta = np.radians(np.arange(180.0, 360.0, 0.5))   # upper half: y below the centre
        cx, cy = self.anatomy.centre(zs)
        a, b = self.anatomy.semi_axes(zs)
        x = cx[:, None] + a[:, None] * np.cos(theta)
        y = cy[:, None] + b[:, None] * np.sin(theta)
        nx = np.cos(theta)[None] / a[:, None]
        ny = np.sin(theta)[None] / b[:, None]
        cos_beam = -ny / np.sqrt(nx * nx + ny * ny)
        cols, _ = self.sequence.image_size
        if self.field_columns is not None:
            cols = self.field_columns[1] - self.field_columns[0] + 1
        half_width = self.pixel_mm * (cols - 1) / 2 - 1.0
        order = np.argsort(self.leg_from_probe[:, 2, 3])
        probe_x = np.interp(zs, self.leg_from_probe[order, 2, 3],
                            self.leg_from_probe[order, 0, 3])
        keep = (cos_beam >= np.cos(np.radians(VISIBLE_ANGLE_DEG))) & (
            np.abs(x - probe_x[:, None]) < half_width)
        z = np.broadcast_to(zs[:, None], x.shape)
        return np.stack([x[keep], y[keep], z[keep]], axis=1)

    def true_surface_rows(self, k: int) -> np.ndarray:
        """Sub-pixel row of the bone surface in every column of frame ``k`` (NaN: no bone)."""
        cols, rows = self.sequence.image_size
        m = self.leg_from_probe[k] @ self.probe_from_image
        v = np.arange(rows, dtype=np.float64)
        out = np.full(cols, np.nan)
        u_lo, u_hi = self.field_columns or (0, cols - 1)
        for u in range(u_lo, u_hi + 1):
            p = m[:3, 0] * u + np.outer(v, m[:3, 1]) + m[:3, 3]
            cx, cy = self.anatomy.centre(p[:, 2])
            a, b = self.anatomy.semi_axes(p[:, 2])
            f = np.hypot((p[:, 0] - cx) / a, (p[:, 1] - cy) / b) - 1.0
            hit = np.flatnonzero(f < 0)
            if hit.size == 0 or hit[0] == 0:
                continue
            i = hit[0]
            out[u] = (i - 1) + f[i - 1] / (f[i - 1] - f[i])   # linear root between rows
        return out

    def truth_dict(self) -> dict:
        an = self.anatomy
        return {
            "seed": self.seed,
            "size": self.size,
            "style": self.style,
            "field_columns": None if self.field_columns is None else list(self.field_columns),
            "source": "usnav phantom femur",
            "frames": len(self.sequence),
            "image_size": list(self.sequence.image_size),
            "pixel_mm": self.pixel_mm,
            "slice_spacing_mm": SLICE_SPACING_MM,
            "reference_frame": "Tracker (world; the leg at rest is in this frame, LPS)",
            "probe_from_image": self.probe_from_image.tolist(),
            "robot": {k: v.tolist() for k, v in self.robot.items()},
            "chain": "seed 002 eq. 2: world_from_image = T0 T1 T2 T3 P",
            "z_sweep_mm": list(self.z_sweep),
            "shift_px": self.shift_px.tolist(),
            "shift_mm": self.shift_mm.tolist(),
            "visible_angle_deg": VISIBLE_ANGLE_DEG,
            "bone": {"z_range_mm": list(an.z_range), "tilt": an.tilt,
                     "bow_radius_mm": an.bow_radius, "radius_mm": list(an.radius),
                     "aspect": an.aspect, "cortex_mm": an.cortex_mm,
                     "depth_top_mm": list(an.depth_top)},
            "bmode": {"psf_sigma_mm": list(PSF_SIGMA_MM), "echo_sigma_mm": ECHO_SIGMA_MM,
                      "echo_amplitude": ECHO_AMPLITUDE, "display_gain": DISPLAY_GAIN,
                      "speckle": "Rayleigh envelope, linear 8-bit display"},
        }


def _extra_septa(rng: np.random.Generator, anat: FemurAnatomy, n: int) -> list[dict]:
    """More intermuscular fascia lines (the ``fascia`` style), in the muscle above the bone."""
    top = float(min(anat.depth_top)) - 2.0
    return [{"kind": "muscle", "depth": float(rng.uniform(anat.fat_mm + 2.0, top)),
             "ax": float(rng.uniform(0.3, 1.5)), "kx": float(2 * np.pi / rng.uniform(25, 60)),
             "px": float(rng.uniform(0, 2 * np.pi)), "az": float(rng.uniform(0.5, 2.0)),
             "kz": float(2 * np.pi / rng.uniform(40, 120)), "pz": float(rng.uniform(0, 2 * np.pi))}
            for _ in range(n)]


def _check_size(size: str) -> dict:
    if size not in SIZES:
        raise ValueError(f"size: expected one of {sorted(SIZES)}, got {size!r}")
    return SIZES[size]


def make_femur_case(seed: int = 2, size: str = "paper", n_slices: int | None = None,
                    keep_clean: bool = False, motion: bool = True,
                    style: str = "digital") -> FemurCase:
    """Simulate one robot sweep along a thigh; the same ``seed`` gives the same leg at every size.

    ``n_slices`` overrides the size's slice count (slices stay 0.6061 mm
    apart, centred on the femur's mid-shaft). ``motion=False`` leaves out the
    probe-placement errors and leg sway (the poses are then exact). ``style``:
    ``digital`` or ``fascia`` (see the module docstring); with ``fascia`` the
    size's frame is the imaging field and black columns widen it on both sides.
    """
    spec = _check_size(size)
    if style not in STYLES:
        raise ValueError(f"style: expected one of {sorted(STYLES)}, got {style!r}")
    look = STYLES[style]
    n = spec["n_slices"] if n_slices is None else int(n_slices)
    if n < 2:
        raise ValueError(f"n_slices: need at least 2 slices, got {n}")
    t_start = time.perf_counter()
    image_size = spec["image_size"]
    pixel_mm = spec["pixel_mm"]
    cols, rows = image_size
    sweep = (n - 1) * SLICE_SPACING_MM
    anat = _make_anatomy(np.random.default_rng([seed, 1]), max(sweep, 179.9))
    robot = _robot_fixed(np.random.default_rng([seed, 2]))
    motion_rng = np.random.default_rng([seed, 3])
    speckle_rng = np.random.default_rng([seed, 4, n, cols])
    p = _probe_from_image(image_size, pixel_mm)
    p_field = p
    margin = int(round(cols * (1.0 / look["field_fraction"] - 1.0) / 2.0))
    render_anat = anat
    if margin or look["extra_septa"]:
        # the full frame's pixel u is the field's u − margin
        p = p_field @ tf.make_transform(np.eye(3), [-float(margin), 0.0, 0.0])
        render_anat = replace(anat, septa=anat.septa + _extra_septa(
            np.random.default_rng([seed, 6]), anat, look["extra_septa"]))

    # Nominal sweep: hip → knee (z decreasing), probe axes x lateral, y depth (+y), z superior.
    zs = sweep / 2 - SLICE_SPACING_MM * np.arange(n)
    x_probe = float(anat.centre(0.0)[0])
    world_from_probe = np.repeat(np.eye(4)[None], n, axis=0)
    world_from_probe[:, 0, 3] = x_probe
    world_from_probe[:, 1, 3] = anat.skin_y(zs) - 0.3
    world_from_probe[:, 2, 3] = zs
    chain_fixed = robot["ee_from_support"] @ robot["support_from_probe"]
    base_from_ee = tf.invert(robot["world_from_base"]) @ world_from_probe @ tf.invert(chain_fixed)
    recorded = calibration_chain(robot["world_from_base"], base_from_ee, robot["ee_from_support"],
                                 robot["support_from_probe"])

    # What the poses miss: probe placement errors and leg sway (leg_from_world per slice)
    if motion:
        err_t = motion_rng.normal(0.0, [0.15, 0.10, 0.05], size=(n, 3))
        err_r = np.radians(motion_rng.normal(0.0, [0.2, 0.2, 0.2], size=(n, 3)))
        sway = np.stack([_smooth_sway(motion_rng, n, 0.5, (6, 30)),
                         _smooth_sway(motion_rng, n, 0.25, (6, 30)),
                         np.zeros(n)], axis=1)
    else:
        err_t = np.zeros((n, 3))
        err_r = np.zeros((n, 3))
        sway = np.zeros((n, 3))
    true_probe = np.empty_like(recorded)
    leg_from_world = np.repeat(np.eye(4)[None], n, axis=0)
    leg_from_world[:, :3, 3] = -sway
    for k in range(n):
        true_probe[k] = recorded[k] @ tf.make_transform(_rot(*err_r[k]), err_t[k])

    # Texture field over the swept region
    corners = []
    for k in (0, n - 1):
        for u in (0, cols - 1):
            for v in (0, rows - 1):
                corners.append(tf.apply(leg_from_world[k] @ true_probe[k] @ p_field,
                                        [u, v, 0.0])[0])
    corners = np.array(corners)
    texture = _Texture(np.random.default_rng([seed, 5]), corners.min(0) - 3, corners.max(0) + 3)

    full_cols = cols + 2 * margin
    frames = np.zeros((n, rows, full_cols), dtype=np.uint8)
    clean = np.zeros((n, rows, full_cols), dtype=np.float32) if keep_clean else None
    shift_px = np.zeros((n, 2))
    for k in range(n):
        leg_from_image = leg_from_world[k] @ true_probe[k] @ p_field
        img, cl = _render_slice(render_anat, texture, leg_from_image, image_size, pixel_mm,
                                speckle_rng, keep_clean, look)
        frames[k, :, margin:margin + cols] = img
        if clean is not None:
            clean[k, :, margin:margin + cols] = cl
        # True in-plane shift of the content at the bone top: where the recorded pose
        # and the rest leg put a point vs where it is imaged.
        cx, cy = anat.centre(zs[k])
        _, b = anat.semi_axes(zs[k])
        top = np.array([cx, cy - b, zs[k]])
        pix_nominal = tf.apply(tf.invert(recorded[k] @ p), top)[0]
        pix_true = tf.apply(tf.invert(leg_from_world[k] @ true_probe[k] @ p), top)[0]
        shift_px[k] = (pix_true - pix_nominal)[:2]

    image_to_probe = np.repeat(p[None], n, axis=0)
    seq = TrackedSequence(
        frames=frames,
        timestamps=np.arange(n) * 0.1,
        transforms={"ProbeToTrackerTransform": recorded,
                    "EndEffectorToRobotBaseTransform": base_from_ee,
                    "ImageToProbeTransform": image_to_probe},
        header={"UltrasoundImageOrientation": "MF"},
    )
    return FemurCase(seed=seed, size=size, sequence=seq, probe_from_image=p, robot=robot,
                     anatomy=anat, shift_px=shift_px, shift_mm=shift_px * pixel_mm,
                     leg_from_probe=leg_from_world @ true_probe,
                     clean=clean, z_sweep=(float(zs[0]), float(zs[-1])), pixel_mm=pixel_mm,
                     seconds=time.perf_counter() - t_start, style=style,
                     field_columns=(margin, margin + cols - 1) if margin else None)


def _save_mesh(path: Path, mesh) -> None:
    with atomic_path(path) as tmp:
        mesh.save(str(tmp), binary=True)


def write_femur_case(case: FemurCase, out_dir) -> dict[str, Path]:
    """Write the sweep and its truth into ``out_dir``; every file atomically.

    Files: ``femur.igs.mha`` (frames with ProbeToTracker, EndEffectorToRobotBase
    and ImageToProbe per frame), ``image_to_probe.txt`` (P, 4×4), ``robot.json``
    (T0, T2, T3), ``femur_truth.stl`` (outer bone surface, world LPS),
    ``femur_canal.stl``, ``visible_surface.json`` (points of the surface the
    probe sees) and ``truth.json`` (everything else, including the true
    per-slice shifts).
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "sequence": out / "femur.igs.mha",
        "image_to_probe": out / "image_to_probe.txt",
        "robot": out / "robot.json",
        "surface": out / "femur_truth.stl",
        "canal": out / "femur_canal.stl",
        "visible": out / "visible_surface.json",
        "truth": out / "truth.json",
    }
    write_sequence(files["sequence"], case.sequence)
    write_matrix(files["image_to_probe"], case.probe_from_image,
                 comment="probe_from_image (PLUS ImageToProbe): pixel (u, v, 0) -> probe mm")
    write_transforms_json(files["robot"], case.robot,
                          {"chain": "world_from_probe = world_from_base @ base_from_ee @ "
                           "ee_from_support @ support_from_probe (seed 002 eq. 2)"})
    _save_mesh(files["surface"], case.surface_mesh())
    _save_mesh(files["canal"], case.surface_mesh(canal=True))
    with atomic_write(files["visible"]) as f:
        json.dump({"frame": "Tracker (world, LPS mm)",
                   "points": np.round(case.visible_surface_points(), 4).tolist()}, f)
    doc = case.truth_dict()
    doc["files"] = {k: v.name for k, v in files.items()}
    doc["seconds_to_simulate"] = case.seconds
    with atomic_write(files["truth"]) as f:
        f.write(json.dumps(doc, indent=2) + "\n")
    return files
