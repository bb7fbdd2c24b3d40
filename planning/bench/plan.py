"""``usnav bench plan``: one path planned on the paper-size abdomen, whole-CT maps vs cropped.

The reference is today's way, measured in the same run: every structure's
distance map over the whole CT, and the skin normal from the whole body mask
smoothed. Ours computes the maps only around the path (the margin + 20 mm,
:func:`planning.plan.make_plan`) and smooths the body ±30 mm around the
entry. The path is the demo's first one (:func:`planning.sim.puncture.plan_paths`
on the seed's phantom). The clearances must agree: equal to the bit below the
reach, the reference's at least the reach beyond it. Last, the whole ``usnav
plan`` command on the volumes written to a temporary folder, in a fresh
process, beside the start-up alone (``usnav plan --help``).
"""

from __future__ import annotations

import math
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def add_benchmarks(bench) -> None:
    """``usnav bench plan``."""
    p = bench.add_parser(
        "plan", help="usnav plan on the paper-size abdomen: distance maps over the whole CT "
        "vs around the path, and the command's wall time",
        description="Build the digital abdomen CT (seed 3, paper size), pick the demo's first "
        "path (a tumour target, the safest skin entry), plan it with distance maps over the "
        "whole CT (the reference) and around the path only, check both give the same "
        "clearances, and time the whole usnav plan command on files in a temporary folder.")
    p.add_argument("--seed", type=int, default=3, help="phantom seed (3)")
    p.add_argument("--size", default="paper", choices=("paper", "small"),
                   help="phantom size (paper)")
    p.add_argument("--margin", type=float, default=5.0, help="safety margin in mm (5)")
    p.add_argument("--repeats", type=int, default=3,
                   help="timed runs of ours and of the command, median reported (3); the "
                   "reference runs once")
    p.add_argument("--out", help="JSON file or folder for the results")
    p.set_defaults(func=_bench)


def _timed(fn, *args, **kwargs):
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - start


def _median_time(repeats: int, fn, *args, **kwargs):
    runs = [_timed(fn, *args, **kwargs) for _ in range(repeats)]
    return runs[-1][0], statistics.median(t for _, t in runs)


def _clearances(safety) -> str:
    return ", ".join(f"{name} {'≥ ' if name in safety.at_least else ''}{value:.3f}"
                     for name, value in safety.clearance_mm.items())


def _agree(reference, ours) -> bool:
    """Ours equal to the bit below its reach, the reference at least the reach beyond it."""
    for name, value in ours.clearance_mm.items():
        truth = reference.clearance_mm[name]
        if name in ours.at_least:
            if truth < value:
                return False
        elif truth != value:
            return False
    return True


def _command(args: list[str], cwd: Path) -> float:
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "planning.cli", *args], cwd=cwd,
                          capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"usnav {' '.join(args[:2])} failed: {done.stderr.strip()}")
    return seconds


def _bench(args) -> int:
    import json

    import numpy as np
    import SimpleITK as sitk

    from calib.bench.report import report
    from fusion.phantoms.abdomen import make_abdomen_case
    from planning.path_safety import skin_angle, structure_from_mask
    from planning.plan import make_plan, read_image
    from planning.sim.puncture import plan_paths, planning_masks

    if args.repeats < 1:
        raise ValueError(f"--repeats: must be at least 1, got {args.repeats}")
    case, build_s = _timed(make_abdomen_case, seed=args.seed, size=args.size)
    masks, body = planning_masks(case)
    print(f"phantom (seed {args.seed}, {args.size}, CT {case.ct.GetSize()}) in {build_s:.1f} s")
    # The demo's first path, chosen on whole-CT maps as the demo does.
    structures = [structure_from_mask(mask, name) for name, mask in masks]
    path = plan_paths(case, 1, args.margin, args.seed, structures, body)[0]
    entry, target = path["entry_ct"], path["target_ct"]
    margin = args.margin

    # Clearances alone: distance maps and sampling, without the body.
    ref_maps, ref_maps_s = _timed(make_plan, case.ct, entry, target, masks, margin,
                                  reach_mm=math.inf)
    our_maps, our_maps_s = _median_time(args.repeats, make_plan, case.ct, entry, target, masks,
                                        margin)
    # The skin normal at the entry: the whole body smoothed, or the box around the entry.
    direction = (target - entry) / np.linalg.norm(target - entry)
    ref_angle, ref_angle_s = _timed(skin_angle, body, entry, direction, None)
    our_angle, our_angle_s = _median_time(args.repeats, skin_angle, body, entry, direction)
    # The whole plan as usnav plan makes it: masks in, body mask, margin.
    ref_plan, ref_plan_s = _timed(make_plan, case.ct, entry, target, masks, margin, body=body,
                                  reach_mm=math.inf)
    ref_plan_s += ref_angle_s - our_angle_s  # today's make_plan smoothed the whole body too
    our_plan, our_plan_s = _median_time(args.repeats, make_plan, case.ct, entry, target, masks,
                                        margin, body=body)
    agree = _agree(ref_maps.safety, our_maps.safety) and _agree(ref_plan.safety, our_plan.safety)

    with tempfile.TemporaryDirectory(prefix="usnav-bench-plan-") as tmp:
        folder = Path(tmp)
        files = {"ct": case.ct, **dict(masks), "body": body}
        for name, image in files.items():  # compressed NRRD, as the demo writes them
            sitk.WriteImage(image, str(folder / f"{name}.nrrd"), True)
        _, read_s = _timed(lambda: [read_image(folder / f"{n}.nrrd") for n in files])
        command = ["plan", "--ct", "ct.nrrd", "--entry=" + ",".join(f"{v:.6f}" for v in entry),
                   "--target=" + ",".join(f"{v:.6f}" for v in target), "--structures",
                   *[f"{name}={name}.nrrd" for name, _ in masks], "--body", "body.nrrd",
                   "--margin", f"{margin:g}", "--out", "plan.json"]
        wall_s = statistics.median(_command(command, folder) for _ in range(args.repeats))
        start_s = statistics.median(_command(["plan", "--help"], folder)
                                    for _ in range(args.repeats))
        written = json.loads((folder / "plan.json").read_text())
    command_agrees = all(abs(written["clearance_mm"][k] - v) < 1e-4
                         for k, v in our_plan.safety.clearance_mm.items())

    rows = [
        {"step": "distance maps + clearances (" + ", ".join(n for n, _ in masks) + ")",
         "whole CT (s)": round(ref_maps_s, 3), "around the path (s)": round(our_maps_s, 3),
         "speed-up": round(ref_maps_s / our_maps_s, 1),
         "whole CT": _clearances(ref_maps.safety), "around the path": _clearances(our_maps.safety),
         "same": "yes" if agree else "NO"},
        {"step": "skin angle at the entry (body smoothed)", "whole CT (s)": round(ref_angle_s, 3),
         "around the path (s)": round(our_angle_s, 3),
         "speed-up": round(ref_angle_s / our_angle_s, 1), "whole CT": f"{ref_angle:.4f}°",
         "around the path": f"{our_angle:.4f}°",
         "same": "yes" if abs(ref_angle - our_angle) < 1e-3 else "NO"},
        {"step": "make_plan with the body (what usnav plan computes)",
         "whole CT (s)": round(ref_plan_s, 3), "around the path (s)": round(our_plan_s, 3),
         "speed-up": round(ref_plan_s / our_plan_s, 1),
         "whole CT": f"tissue {ref_plan.safety.tissue_length_mm:.2f} mm",
         "around the path": f"tissue {our_plan.safety.tissue_length_mm:.2f} mm",
         "same": "yes" if ref_plan.safety.tissue_length_mm == our_plan.safety.tissue_length_mm
         else "NO"},
        {"step": "usnav plan, whole command (fresh process)", "around the path (s)":
         round(wall_s, 2), "whole CT": "", "around the path": f"start-up {start_s:.2f} s, "
         f"reading the 4 volumes {read_s:.2f} s, the rest {wall_s - start_s - read_s:.2f} s",
         "same": "yes" if command_agrees else "NO"},
    ]
    settings = {"seed": args.seed, "size": args.size, "margin_mm": margin,
                "repeats": args.repeats, "ct_size": list(case.ct.GetSize()),
                "ct_spacing_mm": list(case.ct.GetSpacing()), "path": path,
                "reach_mm": our_plan.safety.clearance_limit_mm,
                "command_wall_s": wall_s, "command_start_up_s": start_s, "read_volumes_s": read_s,
                "plan_json": written}
    report("plan", rows, args.out, settings)
    return 0 if agree and command_agrees else 1
