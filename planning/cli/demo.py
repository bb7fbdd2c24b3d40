"""``usnav demo``: the whole system on the built-in synthetic case, against ground truth.

First the geometry underneath (the transform chain, paired points, the PLUS
file round trip, a robust pivot, eq. 8–11 on an exact chain); then the
clinical chain of seed 003 in one pass of the puncture digital twin
(:mod:`planning.sim.puncture`) at one breath hold: probe, dual-arm and needle
calibrations from noisy measurements, 3D US–CT by vessel CPD, 2D US–3D US by
the slice registration (fast preset), the plan on the CT (with a path through a vessel refused),
the robot pose, and the simulated punctures. Each stage reports what it
achieved against the truth and the paper's figure; with ``--out`` the
volumes, transforms (ITK ``.tfm`` and JSON), plan, markups and figures are
written there, ready for 3D Slicer and ``usnav plan`` / ``usnav register``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the stages import what they use: usnav builds its parser without them
    import numpy as np

    from calib.frames import FrameGraph

SEED = 3


@dataclass
class StageResult:
    stage: str
    measured: str
    truth: str
    ok: bool
    seconds: float = 0.0
    notes: list[str] = field(default_factory=list)


def _random_rigid(rng: np.random.Generator, spread_mm: float = 200.0) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    from calib import transforms as tf

    return tf.make_transform(Rotation.random(random_state=rng).as_matrix(),
                             rng.uniform(-spread_mm, spread_mm, 3))


def stage_transform_chain(rng: np.random.Generator) -> StageResult:
    """Seed 003 eq. 8: a CT target mapped into the puncture robot base through the frame graph."""
    import numpy as np

    from calib import transforms as tf
    from calib.frames import FrameGraph

    names = ["pb_from_ib", "ib_from_if", "if_from_us2d", "us2d_from_us3d", "us3d_from_ct"]
    truth = {n: _random_rigid(rng) for n in names}
    graph = FrameGraph()
    for i, name in enumerate(names):  # register every other edge reversed
        to, frm = name.split("_from_")
        if i % 2:
            graph.add(frm, to, tf.invert(truth[name]))
        else:
            graph.add(name, truth[name])
    direct = np.linalg.multi_dot([truth[n] for n in names])
    target_ct = rng.uniform(-100, 100, (1, 3))
    mapped = graph.map_points(target_ct, "pb", "ct")
    err = float(np.linalg.norm(mapped - tf.apply(direct, target_ct)))
    return StageResult("transform chain pb_from_ct (5 edges)", f"target error {err:.1e} mm",
                       "direct matrix product", err < 1e-9)


def stage_paired_points(rng: np.random.Generator) -> StageResult:
    """Paired-point SVD registration with localisation noise, against Fitzpatrick's prediction."""
    import numpy as np

    from calib import transforms as tf
    from calib.registration import expected_fre, expected_tre, paired_point_registration

    truth = _random_rigid(rng)
    fiducials = rng.uniform(-60, 60, (6, 3))
    sigma = 0.3
    fle = np.sqrt(3) * sigma
    target = np.array([[0.0, 0.0, 120.0]])
    trials, tre2, fre2, rot, trans = 200, 0.0, 0.0, [], []
    for _ in range(trials):
        fixed = tf.apply(truth, fiducials) + rng.normal(0, sigma, fiducials.shape)
        result = paired_point_registration(fiducials, fixed)
        tre2 += float(np.sum((tf.apply(result.transform, target) - tf.apply(truth, target)) ** 2))
        fre2 += result.fre**2
        rot.append(np.degrees(tf.rotation_error(result.transform, truth)))
        trans.append(tf.translation_error(result.transform, truth))
    tre = np.sqrt(tre2 / trials)
    fre = np.sqrt(fre2 / trials)
    pred_tre = float(expected_tre(fiducials, target, fle)[0])
    pred_fre = expected_fre(len(fiducials), fle)
    ok = abs(tre / pred_tre - 1) < 0.2 and abs(fre / pred_fre - 1) < 0.2
    return StageResult(
        "paired-point registration (6 fiducials, FLE 0.52 mm, 200 trials)",
        f"FRE {fre:.3f} mm, TRE {tre:.3f} mm, rotation {np.mean(rot):.3f}°",
        f"Fitzpatrick: FRE {pred_fre:.3f} mm, TRE {pred_tre:.3f} mm",
        ok,
    )


def stage_plus_sequence(rng: np.random.Generator) -> StageResult | None:
    """PLUS sequence file round trip on the real fCal recording, when it is present."""
    import numpy as np

    path = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "plus-fcal-1.2" \
        / "fCal_Test_Validation_3NWires.igs.mha"
    if not path.is_file():
        return None
    from calib.io.sequence import read_sequence, write_sequence

    seq = read_sequence(path)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "copy.seq.nrrd"
        write_sequence(out, seq)
        back = read_sequence(out)
    same = bool(np.array_equal(seq.frames, back.frames)) and all(
        np.array_equal(seq.transforms[k], back.transforms[k]) for k in seq.transforms)
    return StageResult("PLUS sequence read → .seq.nrrd → read (real fCal data)",
                       f"{len(seq.frames)} frames, {len(seq.transforms)} transforms, "
                       f"{'identical' if same else 'DIFFERENT'}", "the original file", same)


def stage_pivot(rng: np.random.Generator) -> StageResult:
    """Needle-tip pivot calibration, robust variant, on a simulated stylus with slipped poses."""
    import numpy as np

    from calib.pivot import pivot_robust
    from calib.sim.tracking import simulate_pivot

    sim = simulate_pivot(n_poses=60, marker_noise_mm=0.25, outlier_fraction=0.1,
                         seed=int(rng.integers(1 << 31)))
    result = pivot_robust(sim.poses, seed=0)
    err = float(np.linalg.norm(result.tip - sim.tip))
    caught = set(np.flatnonzero(sim.outliers)) <= set(result.rejected.tolist())
    return StageResult("pivot calibration, robust (60 poses, 6 slipped, markers 0.25 mm)",
                       f"tip error {err:.2f} mm, {len(result.rejected)} poses rejected",
                       f"simulated tip; slipped poses {'all' if caught else 'NOT all'} rejected",
                       err < 1.5 and caught)


def stage_needle_pose(rng: np.random.Generator) -> StageResult:
    """Seed 003 eq. 8-11: the planned path through the chain reaches the target."""
    import numpy as np

    from calib import transforms as tf
    from calib.frames import FrameGraph
    from planning.needle_pose import map_plan

    names = ["pb_from_ib", "ib_from_if", "if_from_us2d", "us2d_from_us3d", "us3d_from_ct"]
    chain = FrameGraph({n: _random_rigid(rng) for n in names})
    entry_ct, target_ct = rng.uniform(-80, 80, 3), rng.uniform(-80, 80, 3)
    pose = map_plan(entry_ct, target_ct, chain)
    tip = tf.apply(pose.pb_from_nt, [0.0, -pose.depth, 0.0])
    target_pb = chain.map_points(target_ct, "pb", "ct")
    err = float(np.linalg.norm(tip - target_pb))
    return StageResult("needle pose in the robot base (seed 003 eq. 8-11)",
                       f"needle tip after depth {pose.depth:.1f} mm misses by {err:.1e} mm",
                       "the planned target mapped through the chain", err < 1e-9)


GEOMETRY_STAGES: list[Callable[[np.random.Generator], StageResult | None]] = [
    stage_transform_chain,
    stage_paired_points,
    stage_plus_sequence,
    stage_pivot,
    stage_needle_pose,
]
DEMO_BREATH_HOLD_S = 1.0
DEMO_PATHS = 3


def _timed(fn, *args):
    start = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - start


def chain_stages(sim, out: Path | None = None) -> list[StageResult]:
    """The seed 003 stages, read off one puncture simulation (and its files, with ``out``)."""
    import numpy as np
    import SimpleITK as sitk

    from calib import transforms as tf
    from calib.frames import FrameGraph
    from planning.needle_pose import flange_from_needle_pose, map_plan, ur_pose, urscript_movel
    from planning.path_safety import UnsafePathError, index_to_physical
    from planning.plan import make_plan
    from planning.sim.puncture import TABLE_III, TABLE_III_MAX

    cal = sim.calibrations
    art = sim.artefacts
    ref = art["reference"]
    t = sim.settings.breath_holds[0]
    results = []
    p = cal["probe calibration"]
    results.append(StageResult(
        f"probe calibration (seed 003 N-wire, SVD, {p['frames']} robot poses)",
        f"{p['max_error_over_image_mm']:.2f} mm max over the image, "
        f"{p['rotation_error_deg']:.2f}°; PRE3D {p['pre3d_mm']['mean']:.2f} mm",
        "simulated probe_from_image; seed 003 PRA 1.28 mm",
        p["max_error_over_image_mm"] < 1.5, p["seconds"]))
    d = cal["dual-arm calibration"]
    results.append(StageResult(
        f"dual-arm calibration ({d['points']} shared points, 0.2 mm noise)",
        f"{d['rotation_error_deg']:.2f}°, FRE {d['fre_mm']:.2f} mm",
        "simulated pb_from_ib", d["rotation_error_deg"] < 0.5 and d["fre_mm"] < 1.0, d["seconds"]))
    n = cal["needle TCP"]
    results.append(StageResult(
        f"needle TCP (seed 003, {n['postures']} postures, arm 0.1 mm)",
        f"tip error {n['error_mm']:.2f} mm", "simulated TCP", n["error_mm"] < 0.5, n["seconds"]))
    c = sim.cpd
    results.append(StageResult(
        "3D US–CT: vessel segmentation + rigid CPD, no initial guess",
        f"tumour TRE {c['landmark_tre_mean_mm']:.2f} mm (max {c['landmark_tre_max_mm']:.2f})",
        "phantom tumour centroids; seed 003 1.32 mm", c["landmark_tre_mean_mm"] <= 1.32,
        sim.seconds["cpd"]))
    frame = art["frames"][float(t)]
    reg = frame["registration"]
    rot, trans = tf.pose_error(reg.us2d_from_us3d, frame["us2d_from_us3d"])
    ps = [q for q in sim.punctures if q["breath_hold_s"] == t]
    at_targets = ps[0]["stage_errors_mm"]["2D US–3D US"]
    stale = ps[0]["error_without_2d_update_mm"]
    results.append(StageResult(
        f"2D US–3D US at breath hold {t:g} s ({sim.settings.preset} preset, "
        f"{sim.settings.similarity.upper()})",
        f"{rot:.3f} rad, {trans:.2f} mm in {reg.seconds:.1f} s; at the target "
        f"{at_targets:.2f} mm (liver moved {ps[0]['liver_shift_mm']:.1f} mm)",
        "true us2d_from_us3d; seed 003 0.016 rad / 1.94 mm in ~120 s; ok: target within "
        "3 mm and the breathing shift at least halved",
        at_targets <= 3.0 and at_targets <= 0.5 * stale, sim.seconds["slice_registration"]))

    # The plan on the CT, with the estimated chain: the first path.
    start = time.perf_counter()
    masks, body = art["masks"], art["body"]
    path = sim.paths[0]
    est = art["estimated_chain"]
    chain = FrameGraph({k: v for k, v in est.items() if k != "us2d_from_us3d"})
    chain.add("us2d_from_us3d", reg.us2d_from_us3d)
    plan = make_plan(ref.ct, path["entry_ct"], path["target_ct"], art["structures"],
                     sim.settings.margin_mm, chain, body)
    vessel = masks[0][1]
    zyx = np.argwhere(sitk.GetArrayViewFromImage(vessel) > 0)
    vessel_pts = index_to_physical(vessel, zyx[:, ::-1].astype(np.float64))
    through = vessel_pts[np.argmin(np.linalg.norm(vessel_pts - plan.target, axis=1))]
    try:
        make_plan(ref.ct, plan.entry, through, art["structures"], sim.settings.margin_mm)
        refused = ""
    except UnsafePathError as exc:
        refused = str(exc)
    name, clearance = plan.safety.min_clearance
    results.append(StageResult(
        f"plan on the CT: {path['target_name']}, margin {sim.settings.margin_mm:g} mm",
        f"depth {plan.safety.length_mm:.1f} mm, {clearance:.1f} mm from {name}; "
        f"a path into a vessel {'refused' if refused else 'ACCEPTED'}",
        "clearance ≥ margin; refusal names the structure",
        clearance >= sim.settings.margin_mm and "vessels" in refused,
        time.perf_counter() - start))

    # The robot pose: the commanded flange puts the estimated needle tip on the planned
    # target (eq. 8-11 and the TCP, self-consistently); beside it, how far it is from the
    # pose the true chain would give.
    start = time.perf_counter()
    true = art["true_chain"]
    true_chain = FrameGraph({k: v for k, v in true.items() if k != "us2d_from_us3d"})
    true_chain.add("us2d_from_us3d", frame["us2d_from_us3d"])
    exact = map_plan(plan.entry, plan.target, true_chain)
    axis_deg = float(np.degrees(np.arccos(np.clip(plan.robot.direction @ exact.direction,
                                                  -1.0, 1.0))))
    flange = flange_from_needle_pose(plan.robot.pb_from_nt, est["pf_from_nt"])
    pose = ur_pose(flange)
    back = tf.transform_from_rotvec(np.concatenate([pose[:3] * 1000.0, pose[3:]]))
    tip = tf.apply(flange @ est["pf_from_nt"], [0.0, -plan.robot.depth, 0.0])[0]
    miss = float(np.linalg.norm(tip - plan.robot.target))
    movel = urscript_movel(pose)
    results.append(StageResult(
        "robot pose (eq. 8–11, flange from the TCP, UR pose)",
        f"{movel.split(', a=')[0]}); tip on the target to {miss:.0e} mm; needle axis "
        f"{axis_deg:.2f}° from the true chain's",
        "planned target in pb; UR vector round trip",
        miss < 1e-6 and np.allclose(back, flange, atol=1e-9), time.perf_counter() - start))
    errors = np.array([q["error_mm"] for q in ps])
    no_update = np.mean([q["error_without_2d_update_mm"] for q in ps])
    results.append(StageResult(
        f"simulated puncture at {t:g} s ({len(ps)} paths, arm ±0.1 mm, insertion ±0.005 mm)",
        f"error mean {errors.mean():.2f} mm, max {errors.max():.2f} mm "
        f"(without the 2D update {no_update:.1f} mm)",
        f"seed 003 Table III at {t:g} s: {TABLE_III.get(float(t), float('nan')):.2f} mm "
        f"(max {TABLE_III_MAX} mm)", errors.max() <= TABLE_III_MAX, 0.0))
    if out is not None:
        _write_outputs(out, sim, plan, masks, frame, chain)
    return results


def _write_outputs(out: Path, sim, plan, masks, frame, chain: FrameGraph) -> None:
    """Volumes, transforms, plan, markups and figures for Slicer and the other commands."""
    import numpy as np
    import SimpleITK as sitk

    from calib.io.atomic import atomic_path, atomic_write
    from calib.io.json_text import jsonable
    from calib.io.markups import write_markups
    from calib.io.transform_files import write_itk_transform, write_transforms_json
    from fusion import slicing
    from fusion.phantoms.abdomen import write_abdomen_case
    from fusion.slice_io import overlay_figure
    from planning.plan import plan_figure, write_plan_json
    from planning.sim.puncture_report import puncture_figure

    out.mkdir(parents=True, exist_ok=True)
    art = sim.artefacts
    write_abdomen_case(art["reference"], out / "phantom")
    reg = frame["registration"]
    spacing = float(sim.artefacts["spacing"])
    for name, pixels in (("us2d.mha", frame["pixels"]),
                         ("us2d_fan.mha", frame["fan"].astype(np.uint8))):
        image = sitk.GetImageFromArray(pixels)
        image.SetSpacing((spacing, spacing))
        with atomic_path(out / name) as tmp:
            sitk.WriteImage(image, str(tmp), True)
    links = {name: chain.get(*name.split("_from_")) for name in
             ("pb_from_ib", "ib_from_if", "if_from_us2d", "us2d_from_us3d", "us3d_from_ct")}
    links["pf_from_nt"] = art["estimated_chain"]["pf_from_nt"]
    write_transforms_json(out / "chain.json", links,
                          {"source": "usnav demo", "breath_hold_s": sim.settings.breath_holds[0],
                           "frames": "pb puncture base, ib imaging base, if imaging flange, "
                           "us2d image, us3d volume, ct; pf puncture flange, nt needle tip"})
    for name in ("us3d_from_ct", "us2d_from_us3d", "if_from_us2d", "pb_from_ib"):
        write_itk_transform(out / f"{name}.tfm", links[name], rigid=True)
    write_plan_json(out / "plan.json", plan)
    write_markups(out / "plan.mrk.json", np.vstack([plan.entry, plan.target]),
                  labels=["entry", "target"], name="plan")
    plan_figure(out / "plan.png", art["reference"].ct, plan, masks)
    shape = frame["pixels"].shape
    before, _ = slicing.cut_slice(art["reference"].us3d, reg.params_init, shape, spacing)
    after, _ = slicing.cut_slice(art["reference"].us3d, reg.params, shape, spacing)
    overlay_figure(out / "slice_registration.png", frame["pixels"].astype(float), frame["fan"],
                   before, after)
    puncture_figure(out / "puncture.png", sim)
    with atomic_write(out / "puncture.json") as fh:
        json.dump(jsonable(sim.to_dict()), fh, indent=2)


def run_demo(seed: int = SEED, out=None, size: str = "paper", progress: bool = True
             ) -> list[StageResult]:
    """Every stage, in order; with ``out`` the files go there (see the module docstring)."""
    import numpy as np

    from planning.sim.puncture import PunctureSettings, run_puncture_simulation

    rng = np.random.default_rng(seed)
    results = []
    for stage in GEOMETRY_STAGES:
        result, seconds = _timed(stage, rng)
        if result is not None:
            result.seconds = seconds
            results.append(result)
    settings = PunctureSettings(size=size, seed=seed, breath_holds=(DEMO_BREATH_HOLD_S,),
                                paths=DEMO_PATHS)
    sim = run_puncture_simulation(settings, progress=progress)
    results += chain_stages(sim, None if out is None else Path(out))
    return results


def format_results(results: list[StageResult]) -> str:
    lines = ["| stage | achieved | ground truth / reference | ok | s |",
             "|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r.stage} | {r.measured} | {r.truth} | {'yes' if r.ok else 'NO'} "
                     f"| {r.seconds:.2f} |")
    return "\n".join(lines)


# ------------------------------------------------------------------ usnav demo


def add_demo_command(sub: argparse._SubParsersAction) -> None:
    """Register ``usnav demo``."""
    demo = sub.add_parser(
        "demo", help="run the whole system on the built-in case against ground truth",
        description="Run every stage on the built-in synthetic case: the geometry checks, then "
        "seed 003's chain (probe, dual-arm and needle calibrations, 3D US-CT by vessel CPD, "
        "2D US-3D US slice registration at a breath hold, the plan, the robot pose, simulated "
        "punctures). "
        "Prints one table: each stage's result against ground truth and the paper's figure.")
    demo.add_argument("--seed", type=int, default=3, help="random seed of the case (default 3)")
    demo.add_argument("--out", metavar="DIR", help="write volumes, transforms, plan, markups "
                      "and figures into DIR")
    demo.add_argument("--size", choices=("paper", "small"), default="paper",
                      help="phantom resolution: paper (seed 003's voxels, default) or small "
                      "(coarser, quicker; the slice registration is less reliable there)")
    demo.set_defaults(func=_demo)


def _demo(args: argparse.Namespace) -> int:
    from calib.io.atomic import check_output

    out = check_output(args.out, "--out", folder=True) if args.out else None
    results = run_demo(seed=args.seed, out=out, size=args.size)
    print(format_results(results))
    if out is not None:
        print(f"wrote the outputs into {out}/")
    failed = [r.stage for r in results if not r.ok]
    if failed:
        print(f"usnav demo: {len(failed)} stage(s) missed their ground truth: {', '.join(failed)}")
        return 1
    return 0
