"""Digital twin of seed 003 §V-C: robotic punctures at four breath holds, every stage simulated.

Seed 003 punctures a CIRS abdomen phantom carried by a hexapod that moves it
by eq. 7 (a rigid 3D translation), 5 paths at each of the breath holds
t = 0.5, 1, 1.5, 2 s, and reports the distance between the needle tip and
the target (Table III: 2.30, 2.38, 2.78, 2.46 mm; mean 2.48, max 3.19). Here
every link of eq. 8 is produced by this project's own code from simulated
measurements with realistic noise, and the truth is known:

- ``if_from_us2d`` — probe calibration (:func:`calib.probe_calibration.calibrate_probe`,
  seed 003's SVD method) from wire points of the seed 003 multilayer N-wire
  phantom imaged by the robot-held probe (pose noise, point noise, divot
  registration noise);
- ``pb_from_ib`` — dual-arm calibration (:func:`calib.dual_arm.dual_arm_calibration`)
  from tool tips touching shared points;
- ``pf_from_nt`` — the needle's tool centre point by seed 003's four postures
  (:func:`calib.tcp.tcp_four_posture`); the needle axis is the mechanism's design;
- ``us3d_from_ct`` — vessel CPD (:func:`fusion.vessel_registration.register_vessels`)
  on the digital abdomen's CT and 3D US at the reference breath hold t = 0;
- ``us2d_from_us3d`` — at each breath hold, the slice registration
  (:func:`fusion.mrf.register_slice`) of a 2D US image (independent speckle,
  the phantom shifted by eq. 7 under the still probe) to the 3D US, started
  from the reference ``us2d_from_us3d₀`` with the label space bounded by the
  largest liver motion (seed 003 §IV-C's prior);
- ``ib_from_if`` — the imaging arm's reported flange pose, which the real arm
  misses by up to its repeatability (±0.1 mm); the puncture arm likewise misses
  its commanded flange pose, and the insertion mechanism its depth by ±0.005 mm.

The paths are planned on the CT: each target is a tumour centroid the US
sees, its entry the safest skin point (:func:`planning.path_safety.suggest_entries`,
clear of vessels and bone by the margin) near the point straight anterior of
it. The needle pose comes from eq. 8–11 (:func:`planning.needle_pose.map_plan`),
the flange pose from the estimated TCP; the simulated tip is where the real
arm and needle put it. Each puncture's error is then split by stage: the
error with only that stage's estimate wrong (every other link exact, no
repeatability), so one sees what limits the total.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import SimpleITK as sitk

from calib import transforms as tf
from calib.frames import FrameGraph
from calib.progress import heartbeat
from fusion.breathing import breathing_displacement, breathing_fraction
from planning.needle_pose import flange_from_needle_pose, map_plan

__all__ = [
    "TABLE_III",
    "STAGES",
    "PunctureSettings",
    "Calibrations",
    "simulate_calibrations",
    "planning_masks",
    "plan_paths",
    "PunctureSimulation",
    "run_puncture_simulation",
]

TABLE_III = {0.5: 2.30, 1.0: 2.38, 1.5: 2.78, 2.0: 2.46}
"""Seed 003 Table III: mean puncture error (mm) per breath hold (s); mean 2.48, max 3.19."""
TABLE_III_MEAN, TABLE_III_MAX = 2.48, 3.19

STAGES = ("probe calibration", "dual-arm calibration", "needle TCP", "3D US–CT (CPD)",
          "2D US–3D US", "arm and insertion repeatability")
"""The links whose error each puncture is split into (see the module docstring)."""

# The needle frame nt (Y back along the needle) in the flange: the needle advances along
# the flange's +Z, as on an insertion mechanism mounted at the tool flange.
FLANGE_FROM_NEEDLE_ROTATION = tf.rotation_x(-math.pi / 2.0)
TRUE_TCP_MM = (4.0, -3.0, 210.0)
# Where the imaging arm holds the probe: face centre above the patient, beam down.
IB_FROM_US3D = tf.make_transform(np.column_stack([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0],
                                                  [-1.0, 0.0, 0.0]]), [520.0, -30.0, 330.0])


@dataclass(frozen=True)
class PunctureSettings:
    """Everything the simulation draws from; the defaults are seed 003's experiment."""

    size: str = "paper"
    seed: int = 3
    breath_holds: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0)
    paths: int = 5
    preset: str = "fast"
    similarity: str = "ncc"  # the speckle of the 2D frame is not the volume's: NCC copes better
    volume_axes: tuple[int, ...] = (0, 1, 2)  # 3D US axes the coarse levels reduce
    max_motion: tuple[float, float] = (0.1, 20.0)  # prior: rad, mm (|a| = 19.5 mm)
    arm_repeatability_mm: float = 0.1
    insertion_repeatability_mm: float = 0.005
    probe_frames: int = 30
    probe_point_noise_px: float = 0.5
    probe_pose_noise: tuple[float, float] = (0.02, 0.1)  # robot-held probe: deg, mm per pose
    divot_noise_mm: float = 0.2
    dual_arm_points: int = 6
    dual_arm_noise_mm: float = 0.2
    tcp_postures: int = 8
    tcp_noise_mm: float = 0.1
    margin_mm: float = 5.0
    image_noise: float = 4.0  # grey levels of electronic noise drawn anew for each 2D frame
    cpd_points: int = 5000

    def check(self) -> PunctureSettings:
        if self.size not in ("paper", "small"):
            raise ValueError(f"size: expected 'paper' or 'small', got {self.size!r}")
        if not self.breath_holds:
            raise ValueError("breath_holds: need at least one breath hold")
        if any(not math.isfinite(t) or t < 0 for t in self.breath_holds):
            raise ValueError(f"breath_holds: expected non-negative seconds, got "
                             f"{list(self.breath_holds)}")
        if self.paths < 1:
            raise ValueError(f"paths: need at least one path per breath hold, got {self.paths}")
        for name in ("arm_repeatability_mm", "insertion_repeatability_mm", "probe_point_noise_px",
                     "divot_noise_mm", "dual_arm_noise_mm", "tcp_noise_mm", "image_noise",
                     "margin_mm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: must be a non-negative number, got {value}")
        return self


# ------------------------------------------------------------------ calibrations


@dataclass
class Calibrations:
    """True and estimated ``if_from_us2d``, ``pb_from_ib``, ``pf_from_nt`` and how they were got."""

    true: dict[str, np.ndarray]
    estimated: dict[str, np.ndarray]
    details: dict = field(default_factory=dict)


def _image_from_us2d(geometry, width_mm: float) -> np.ndarray:
    """us2d (mm, top-left pixel centre) → calibration-image pixels (2D image = its top centre)."""
    sx, sy = geometry.spacing
    offset = (geometry.cols - 1) / 2.0 - width_mm / 2.0 / sx
    m = np.eye(4)
    # PLUS's calibration scales its third column by the mean pixel size: undo that too.
    m[0, 0], m[1, 1], m[2, 2], m[0, 3] = 1.0 / sx, 1.0 / sy, 2.0 / (sx + sy), offset
    return m


def simulate_calibrations(settings: PunctureSettings, rng: np.random.Generator,
                          image_width_mm: float) -> Calibrations:
    """Probe, dual-arm and TCP calibrations solved from simulated measurements."""
    from calib.dual_arm import dual_arm_calibration
    from calib.phantoms_builtin import seed003_multilayer
    from calib.probe_calibration import calibrate_probe, register_phantom
    from calib.probe_errors import compare_probe_calibrations
    from calib.probe_observations import WireObservations
    from calib.sim.tracking import simulate_dual_arm, simulate_four_posture
    from calib.sim.ultrasound import GEOMETRIES, TrackingNoise, simulate_recording
    from calib.tcp import tcp_four_posture

    # Probe calibration: the robot-held probe images the N-wire phantom (seed 003 §IV-A).
    clock = time.perf_counter()
    phantom, geo = seed003_multilayer(), GEOMETRIES["seed003"]
    rot_deg, shift_mm = settings.probe_pose_noise
    rec = simulate_recording(phantom, settings.probe_frames, geometry=geo,
                             tracking=TrackingNoise(rot_deg, shift_mm), render=False, seed=rng,
                             slide_fraction=0.5, min_separation_mm=4.0)
    divots = tf.apply(rec.reference_from_phantom, phantom.landmark_positions())
    reg = register_phantom(phantom, divots + rng.normal(0.0, settings.divot_noise_mm,
                                                        divots.shape))
    points = rec.points_px + rng.normal(0.0, settings.probe_point_noise_px, rec.points_px.shape)
    obs = WireObservations(phantom, points, rec.probe_from_phantom(reg.transform))
    probe = calibrate_probe(obs, "svd", pixel_spacing=geo.spacing)
    image_from_us2d = _image_from_us2d(geo, image_width_mm)
    compare = compare_probe_calibrations(probe.probe_from_image, rec.probe_from_image,
                                         (geo.cols, geo.rows))

    probe_s, clock = time.perf_counter() - clock, time.perf_counter()
    # Dual-arm calibration: both tool tips on shared points.
    arms = simulate_dual_arm(settings.dual_arm_points, settings.dual_arm_noise_mm, seed=rng)
    dual = dual_arm_calibration(arms.points_ib, arms.points_pb)

    dual_s, clock = time.perf_counter() - clock, time.perf_counter()
    # The needle's TCP: seed 003's postures about one point.
    sim = simulate_four_posture(settings.tcp_postures, tcp=TRUE_TCP_MM,
                                robot_noise_mm=settings.tcp_noise_mm, seed=rng)
    tcp = tcp_four_posture(sim.base_from_flange)
    tcp_s = time.perf_counter() - clock

    true = {"if_from_us2d": rec.probe_from_image @ image_from_us2d,
            "pb_from_ib": arms.pb_from_ib,
            "pf_from_nt": tf.make_transform(FLANGE_FROM_NEEDLE_ROTATION, sim.tcp)}
    est = {"if_from_us2d": probe.probe_from_image @ image_from_us2d,
           "pb_from_ib": dual.pb_from_ib,
           "pf_from_nt": tf.make_transform(FLANGE_FROM_NEEDLE_ROTATION, tcp.tcp)}
    details = {
        "probe calibration": {"method": "svd", "frames": settings.probe_frames,
                              "pre3d_mm": probe.pre3d_mm,
                              "max_error_over_image_mm": compare["max_point_mm"],
                              "rotation_error_deg": compare["rotation_deg"],
                              "divot_fre_mm": reg.fre, "seconds": probe_s},
        "dual-arm calibration": {"points": settings.dual_arm_points, "fre_mm": dual.fre_mm,
                                 "rotation_error_deg": math.degrees(
                                     tf.rotation_error(dual.pb_from_ib, arms.pb_from_ib)),
                                 "translation_error_mm": tf.translation_error(
                                     dual.pb_from_ib, arms.pb_from_ib), "seconds": dual_s},
        "needle TCP": {"postures": settings.tcp_postures,
                       "error_mm": float(np.linalg.norm(tcp.tcp - sim.tcp)),
                       "rms_mm": tcp.rms_mm, "seconds": tcp_s},
    }
    return Calibrations(true, est, details)


# ------------------------------------------------------------------ paths


def _body_exit(body: sitk.Image, start: np.ndarray, direction: np.ndarray,
               step_mm: float = 0.5) -> np.ndarray | None:
    """Last point inside the body mask along ``start + s·direction`` (the skin), or None."""
    from planning.path_safety import physical_to_index

    arr = sitk.GetArrayViewFromImage(body)
    size = np.asarray(body.GetSize())
    last = None
    for s in np.arange(0.0, 400.0, step_mm):
        p = start + s * direction
        idx = np.rint(physical_to_index(body, p)[0]).astype(int)
        if np.any(idx < 0) or np.any(idx >= size):
            break
        if arr[idx[2], idx[1], idx[0]]:
            last = p
        elif last is not None:
            break
    return last


def planning_masks(case) -> tuple[list[tuple[str, sitk.Image]], sitk.Image]:
    """The structures a planner marks on the phantom's CT (vessels, bone) and the body mask."""
    from fusion.phantoms.abdomen import LABELS, VESSEL_LABELS

    labels = case.ct_labels
    arr = sitk.GetArrayViewFromImage(labels)

    def mask(values) -> sitk.Image:
        img = sitk.GetImageFromArray(np.isin(arr, values).astype(np.uint8))
        img.CopyInformation(labels)
        return img

    structures = [("vessels", mask(VESSEL_LABELS))]
    if np.any(arr == LABELS["bone"]):
        structures.append(("bone", mask([LABELS["bone"]])))
    return structures, mask([v for k, v in LABELS.items() if k != "air"])


def plan_paths(case, count: int, margin_mm: float = 5.0, seed: int = 0,
               structures=None, body: sitk.Image | None = None) -> list[dict]:
    """``count`` safe paths on the CT: tumour centroids the US sees, entries clear of structures.

    The planned entry is the skin straight anterior of the target (then
    antero-lateral on the right, then lateral when that is blocked);
    :func:`planning.path_safety.suggest_entries` picks the safest skin point
    within 30 mm of it. Tumours are used in turn; when there are fewer
    tumours than paths, a tumour's next-safest entry gives another path.
    ``structures`` (their :class:`~planning.path_safety.Structure` distance
    maps) and ``body``: from :func:`planning_masks` when the caller has them.
    """
    from planning.path_safety import structure_from_mask, suggest_entries

    if structures is None or body is None:
        masks, body = planning_masks(case)
        structures = [structure_from_mask(m, name) for name, m in masks]
    size_mm = (np.array(case.us3d.GetSize()) - 1) * np.array(case.us3d.GetSpacing())
    lo = np.array(case.us3d.GetOrigin())
    # LPS: anterior is -y, the patient's right is -x.
    directions = [np.array(d, float) / np.linalg.norm(d) for d in
                  ([0.0, -1.0, 0.0], [-1.0, -1.0, 0.0], [-1.0, 0.0, 0.0])]
    options: list[list[dict]] = []
    for name, target_ct, target_us in zip(case.landmark_names, case.landmarks_ct,
                                          case.landmarks_us3d, strict=True):
        if not np.all((target_us >= lo + 5.0) & (target_us <= lo + size_mm - 5.0)):
            continue  # the US does not see this tumour
        found: list = []
        for d in directions:
            skin = _body_exit(body, target_ct, d)
            if skin is None:
                continue
            try:
                found = suggest_entries(target_ct, skin, structures, body, radius_mm=30.0,
                                        count=3, margin_mm=margin_mm, max_candidates=150,
                                        seed=seed)
            except ValueError:
                found = []
            if found:
                break
        options.append([{"target_name": name, "target_ct": target_ct, "entry_ct": s.entry,
                         "depth_mm": s.length_mm, "clearance_mm": s.min_clearance[1],
                         "closest_structure": s.min_clearance[0]} for s in found])
    paths: list[dict] = []
    rank = 0
    while len(paths) < count and any(len(o) > rank for o in options):
        paths += [o[rank] for o in options if len(o) > rank][:count - len(paths)]
        rank += 1
    if len(paths) < count:
        raise ValueError(f"paths: only {len(paths)} safe paths (margin {margin_mm:g} mm) to "
                         f"tumours the US sees; {count} were asked for")
    return paths


# ------------------------------------------------------------------ punctures


def _ball(rng: np.random.Generator, radius: float) -> np.ndarray:
    """A displacement drawn uniformly in the ball of ``radius`` (repeatability ±radius)."""
    if radius <= 0:
        return np.zeros(3)
    v = rng.normal(size=3)
    return v / np.linalg.norm(v) * radius * rng.uniform() ** (1.0 / 3.0)


_CHAIN = ("pb_from_ib", "ib_from_if", "if_from_us2d", "us2d_from_us3d", "us3d_from_ct")


def _tip_error(used: dict, true: dict, entry_ct, target_ct, arm_shift, depth_error) -> float:
    """Distance (mm) between where the arm puts the needle tip and where the target truly is."""
    pose = map_plan(entry_ct, target_ct, FrameGraph({k: used[k] for k in _CHAIN}))
    commanded = flange_from_needle_pose(pose.pb_from_nt, used["pf_from_nt"])
    actual = tf.make_transform(translation=arm_shift) @ commanded
    tip = tf.apply(actual @ true["pf_from_nt"], [0.0, -(pose.depth + depth_error), 0.0])[0]
    target = tf.apply(np.linalg.multi_dot([true[k] for k in _CHAIN]), target_ct)[0]
    return float(np.linalg.norm(tip - target))


@dataclass
class PunctureSimulation:
    """Every puncture with its error and stage split, and how each stage did."""

    settings: PunctureSettings
    punctures: list[dict]
    calibrations: dict
    cpd: dict
    paths: list[dict]
    seconds: dict
    artefacts: dict = field(default_factory=dict, repr=False)
    """Objects for the demo and notebooks, not serialised: ``reference`` (the t = 0
    :class:`~fusion.phantoms.abdomen.AbdomenCase`), ``vessels`` (the CPD result),
    ``estimated_chain`` / ``true_chain`` (eq. 8's links and ``pf_from_nt``, reference
    ``ib_from_if``), ``frames`` (per breath hold: the first 2D frame, its fan, the
    registration result, the true ``us2d_from_us3d``), ``pyramid`` (the 3D US levels),
    ``structures``, ``masks``, ``body`` (the CT's distance maps, structure masks
    and body mask the paths were planned with)."""

    def to_dict(self) -> dict:
        return {"settings": asdict(self.settings), "punctures": self.punctures,
                "calibrations": self.calibrations, "cpd": self.cpd, "paths": self.paths,
                "seconds": self.seconds, "table_iii": {str(k): v for k, v in TABLE_III.items()},
                "table_iii_mean": TABLE_III_MEAN, "table_iii_max": TABLE_III_MAX}


def _say(progress, text: str) -> None:
    if progress:
        print(f"[puncture] {text}", file=sys.stderr, flush=True)


def run_puncture_simulation(settings: PunctureSettings = PunctureSettings(),
                            progress: bool = True) -> PunctureSimulation:
    """Calibrate, register, plan and puncture (see the module docstring)."""
    from fusion import slicing
    from fusion.mrf import PRESETS, prepare_volume, register_slice
    from fusion.phantoms.abdomen import BREATHING_PERIOD_S, make_abdomen_case
    from fusion.phantoms.slice_pairs import PAPER_IMAGE, image_fan
    from fusion.vessel_registration import landmark_tre, register_vessels

    settings = settings.check()
    rng = np.random.default_rng([settings.seed, 8])
    seconds: dict[str, float] = {}
    if settings.size == "small":
        shape, spacing = (250, 300), 0.5
    else:
        shape, spacing = PAPER_IMAGE["shape"], PAPER_IMAGE["spacing"]
    width = (shape[1] - 1) * spacing

    t0 = time.perf_counter()
    _say(progress, "calibrations from simulated measurements: probe, dual arm, needle TCP")
    cal = simulate_calibrations(settings, rng, width)
    seconds["calibrations"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    _say(progress, f"digital abdomen seed {settings.seed} ({settings.size}): CT and 3D US at "
         "t = 0, a second acquisition for the 2D frames")
    with heartbeat("[puncture] digital abdomen", enabled=progress):
        ref = make_abdomen_case(settings.seed, 0.0, settings.size)
        src = make_abdomen_case(settings.seed, BREATHING_PERIOD_S, settings.size)  # new speckle
    seconds["phantom"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    _say(progress, "3D US–CT: vessel segmentation, surface points, rigid CPD (no initial guess)")
    with heartbeat("[puncture] 3D US–CT", enabled=progress):
        vessels = register_vessels(ref.ct, ref.us3d, points=settings.cpd_points,
                                   seed=settings.seed)
    tre = landmark_tre(vessels.us3d_from_ct, ref.landmarks_ct, ref.landmarks_us3d)
    cpd = {"landmark_tre_mean_mm": float(tre.mean()), "landmark_tre_max_mm": float(tre.max()),
           "iterations": vessels.cpd.iterations, "seconds": vessels.seconds}
    seconds["cpd"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    _say(progress, f"planning {settings.paths} paths on the CT (margin {settings.margin_mm:g} mm)")
    from planning.path_safety import structure_from_mask

    with heartbeat("[puncture] planning", enabled=progress):
        masks, body = planning_masks(ref)
        structures = [structure_from_mask(m, name) for name, m in masks]
        paths = plan_paths(ref, settings.paths, settings.margin_mm, settings.seed, structures,
                           body)
    seconds["planning"] = time.perf_counter() - t0

    # Frames of the setup: the 2D image is the central plane of the volume probe.
    us2d_from_us3d_0 = tf.make_transform(translation=[width / 2.0, 0.0, 0.0])
    if_from_us3d = cal.true["if_from_us2d"] @ us2d_from_us3d_0
    ib_from_if = IB_FROM_US3D @ tf.invert(if_from_us3d)
    us3d_from_ct = ref.us3d_from_ct
    search = replace(PRESETS[settings.preset], volume_axes=tuple(settings.volume_axes))
    with heartbeat("[puncture] 3D US pyramid", enabled=progress):
        pyramid = prepare_volume(ref.us3d, search)
    source = slicing.volume_level(src.us3d)
    fan = image_fan(shape, spacing)

    punctures = []
    frames = {}
    reg_seconds = 0.0
    for t in settings.breath_holds:
        shift_us = us3d_from_ct[:3, :3] @ breathing_displacement(t)
        us2d_from_us3d_t = us2d_from_us3d_0 @ tf.make_transform(translation=shift_us)
        values, inside = slicing.cut_slice(source, tf.euler_from_transform(us2d_from_us3d_t),
                                           shape, spacing)
        mask = fan & inside
        for k, path in enumerate(paths):
            _say(progress, f"breath hold {t:g} s, path {k + 1}/{len(paths)}: 2D US–3D US "
                 f"registration ({settings.preset}), puncture")
            noisy = values + rng.normal(0.0, settings.image_noise, values.shape)
            pixels = np.where(mask, np.clip(np.rint(noisy), 0, 255), 0).astype(np.uint8)
            t1 = time.perf_counter()
            reg = register_slice(pyramid, pixels, (spacing, spacing), init=us2d_from_us3d_0,
                                 preset=search, mask=mask,
                                 max_motion=settings.max_motion, similarity=settings.similarity,
                                 seed=[settings.seed, k, int(round(t * 1000))])
            reg_seconds += time.perf_counter() - t1
            if k == 0:
                frames[float(t)] = {"pixels": pixels, "fan": mask, "registration": reg,
                                    "us2d_from_us3d": us2d_from_us3d_t}
            arm_true = tf.make_transform(translation=_ball(rng, settings.arm_repeatability_mm))
            true = dict(cal.true, ib_from_if=arm_true @ ib_from_if,
                        us2d_from_us3d=us2d_from_us3d_t, us3d_from_ct=us3d_from_ct)
            used = dict(cal.estimated, ib_from_if=ib_from_if, us2d_from_us3d=reg.us2d_from_us3d,
                        us3d_from_ct=vessels.us3d_from_ct)
            shift = _ball(rng, settings.arm_repeatability_mm)
            depth_err = rng.uniform(-1.0, 1.0) * settings.insertion_repeatability_mm
            entry, target = path["entry_ct"], path["target_ct"]
            error = _tip_error(used, true, entry, target, shift, depth_err)
            exact = dict(true, ib_from_if=ib_from_if)  # every link right, arms exact
            only = {
                "probe calibration": dict(exact, if_from_us2d=used["if_from_us2d"]),
                "dual-arm calibration": dict(exact, pb_from_ib=used["pb_from_ib"]),
                "needle TCP": dict(exact, pf_from_nt=used["pf_from_nt"]),
                "3D US–CT (CPD)": dict(exact, us3d_from_ct=used["us3d_from_ct"]),
                "2D US–3D US": dict(exact, us2d_from_us3d=used["us2d_from_us3d"]),
            }
            stage_errors = {s: _tip_error(m, dict(exact), entry, target, np.zeros(3), 0.0)
                            for s, m in only.items()}
            stage_errors["arm and insertion repeatability"] = _tip_error(
                exact, true, entry, target, shift, depth_err)
            no_update = _tip_error(dict(used, us2d_from_us3d=us2d_from_us3d_0), true, entry,
                                   target, shift, depth_err)
            rot, trans = tf.pose_error(reg.us2d_from_us3d, us2d_from_us3d_t)
            punctures.append({
                "breath_hold_s": float(t), "deviation": breathing_fraction(t),
                "liver_shift_mm": float(np.linalg.norm(shift_us)), "path": k + 1,
                "target": path["target_name"], "depth_mm": float(path["depth_mm"]),
                "error_mm": error, "stage_errors_mm": stage_errors,
                "error_without_2d_update_mm": no_update,
                "slice_rotation_error_rad": rot, "slice_translation_error_mm": trans,
                "slice_seconds": reg.seconds})
    seconds["slice_registration"] = reg_seconds
    paths_doc = [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in p.items()}
                 for p in paths]
    artefacts = {"reference": ref, "vessels": vessels, "structures": structures,
                 "masks": masks, "body": body,
                 "frames": frames, "pyramid": pyramid,
                 "estimated_chain": dict(cal.estimated, ib_from_if=ib_from_if,
                                         us3d_from_ct=vessels.us3d_from_ct),
                 "true_chain": dict(cal.true, ib_from_if=ib_from_if, us3d_from_ct=us3d_from_ct),
                 "us2d_from_us3d_0": us2d_from_us3d_0, "spacing": spacing}
    return PunctureSimulation(settings, punctures, cal.details, cpd, paths_doc, seconds,
                              artefacts)


