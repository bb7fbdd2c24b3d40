"""``usnav bench cpd``: our torch rigid CPD against pycpd on the digital abdomen's vessel points.

Seed 003 (§IV-B) registers vessel-surface points with CPD; issue 5 asks that
ours give pycpd's transform (within 0.01 mm) at least 20 times faster on the
same 5,000 × 5,000 points, measured in one run, and finish 50,000 × 50,000
in under a minute and 2 GB. The rows (phantom at the paper's size):

1. **rigid, known motion** — two samples of the US vessel surface, the
   second moved by a known rigid motion plus 0.3 mm noise; ours to
   convergence, then pycpd for as many iterations from the same start (the
   same work). pycpd has no fixed-scale mode: its scale update
   is disabled and its σ² formula replaced by the exact one (its own goes
   negative and diverges), so both run the same EM and must agree.
2. **similarity, known motion** — the same points from row 1's answer;
   pycpd's ``RigidRegistration`` exactly as it is, ours with ``scale=True``.
3. **rigid, CT to US** — the paper's cross-modal pair: CT vessel points the
   US sees against US vessel points, from 5° and 5 mm off the truth, scored
   by the tumour-centroid TRE.
4. **robust start** — ours from no start at all (the multi-start), CT points
   of the whole liver against the US points.
5. **large** — 50,000 × 50,000 as in row 1, ours only, in a fresh process so
   its peak resident memory is its own.
6. **breath-holds** — the whole preoperative pipeline
   (:func:`fusion.vessel_registration.register_vessels`: both segmentations,
   5,000 points each, the robust multi-start with no initial guess) on the
   phantom's US taken at each breath-hold, scored by the tumour-centroid TRE
   against seed 003's 1.32 mm.

``--quick`` uses the small phantom and smaller sets.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

__all__ = ["add_benchmarks", "run_cpd_benchmark"]


def add_benchmarks(bench: argparse._SubParsersAction) -> None:
    p = bench.add_parser(
        "cpd", help="rigid CPD: ours (torch) against pycpd on phantom vessel points",
        description="Register the digital abdomen's vessel points with our torch CPD and with "
        "pycpd in the same run (same points, same start): transform difference, wall time, "
        "iterations; then 50,000 x 50,000 points with ours (time, peak memory).")
    p.add_argument("--quick", action="store_true",
                   help="small phantom, 1,500 and 10,000 points (default: paper size, 5,000 and "
                   "50,000)")
    p.add_argument("--points", type=int, help="points per set for pycpd's rows")
    p.add_argument("--large", type=int, help="points per set of the large row (0: skip it)")
    p.add_argument("--seed", type=int, default=3, help="phantom seed (3)")
    p.add_argument("--breath-hold", type=float, default=1.0, help="US breath hold, s (1)")
    p.add_argument("--breath-holds", default="0,0.5,1,1.5,2",
                   help="breath holds (s, comma-separated) of the pipeline rows; empty: skip "
                   "them (0,0.5,1,1.5,2)")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    p.add_argument("--protocol", choices=("paper", "partial"), default="paper",
                   help="paper: the rows above; partial: the partial-overlap vessel "
                   "pairs (two tree generators x 30/50/70 %% overlap, ours and pycpd) (paper)")
    p.add_argument("--cases", type=int, help="partial protocol: cases per row (20; --quick 3)")
    p.add_argument("--peer-cases", type=int,
                   help="partial protocol: the peers on the first N cases of each row only "
                   "(all; --quick 1)")
    p.add_argument("--methods", help="partial protocol: comma-separated methods (default: "
                   "partial, torch and every peer: pycpd, probreg-cpd, probreg-filterreg, "
                   "probreg-bcpd, open3d-icp, open3d-icp-plane, cpd-pytorch; also "
                   "partial-dense: partial on the former dense engine)")
    p.add_argument("--first-case", type=int, default=0,
                   help="partial protocol: first case index, to split a run (0)")
    p.add_argument("--generators", default="abdomen,coral",
                   help="partial protocol: tree generators (abdomen,coral)")
    p.add_argument("--out", help="JSON file or folder for the results")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from calib.bench.report import report
    from calib.io.numbers import parse_numbers

    if args.protocol == "partial":
        from calib.bench.report import check_report_out
        from fusion.bench.cpd_partial import run_partial_benchmark

        check_report_out(args.out)
        cases = args.cases if args.cases is not None else (3 if args.quick else 20)
        if cases < 1:
            raise ValueError(f"--cases: expected a positive integer, got {cases}")
        peers = args.peer_cases if args.peer_cases is not None else (1 if args.quick else None)
        if peers is not None and peers < 0:
            raise ValueError(f"--peer-cases: expected a non-negative integer, got {peers}")
        methods = None
        if args.methods:
            methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
        rows, settings, confidence = run_partial_benchmark(
            cases=cases, seed=args.seed, threads=args.threads, peer_cases=peers,
            methods=methods, first_case=args.first_case,
            generators=tuple(g.strip() for g in args.generators.split(",") if g.strip()))
        report("cpd-partial", rows, args.out, settings)
        print()
        out = None if args.out is None else (
            Path(args.out).with_name(Path(args.out).stem + "-confidence.json")
            if Path(args.out).suffix == ".json" else args.out)
        report("cpd-partial-confidence", confidence, out,
               {"wrong": settings["wrong"], "check": "fusion.cpd.partial.assess"})
        return 0
    holds = tuple(parse_numbers(args.breath_holds, "--breath-holds").tolist())
    rows, settings = run_cpd_benchmark(quick=args.quick, points=args.points, large=args.large,
                                       seed=args.seed, breath_hold_s=args.breath_hold,
                                       threads=args.threads, breath_holds=holds)
    report("cpd", rows, args.out, settings)
    return 0


def _vessel_points(seed: int, breath_hold_s: float, size: str):
    import numpy as np

    from calib import transforms as tf
    from fusion.phantoms.abdomen import make_abdomen_case
    from fusion.pointsets import surface_points
    from fusion.vessels import segment_ct_vessels, segment_us_vessels

    case = make_abdomen_case(seed, breath_hold_s, size)
    ct = surface_points(segment_ct_vessels(case.ct).mask, name="CT vessel mask")
    us = surface_points(segment_us_vessels(case.us3d).mask, name="US vessel mask")
    # CT points the US sees: inside the US volume when mapped by the truth.
    size_mm = (np.array(case.us3d.GetSize()) - 1) * np.array(case.us3d.GetSpacing())
    lo = np.array(case.us3d.GetOrigin())
    mapped = tf.apply(case.us3d_from_ct, ct)
    inside = np.all((mapped >= lo) & (mapped <= lo + size_mm), axis=1)
    return case, ct, ct[inside], us


def _say(text: str) -> None:
    print(f"[bench cpd] {text}", file=sys.stderr, flush=True)


def _max_difference(a: np.ndarray, b: np.ndarray, points: np.ndarray) -> float:
    import numpy as np

    from calib.transforms import apply

    return float(np.max(np.linalg.norm(apply(a, points) - apply(b, points), axis=1)))


def _pair_rows(label: str, fixed, moving, init, scale: bool, w: float, threads, tre_of,
               sigma2: float | None = None) -> tuple[list[dict], object]:
    """Ours to convergence, then pycpd for as many iterations from the same start.

    Equal iterations make the comparison one of implementations: the same EM
    must give the same transform, and the wall times are for the same work.
    """
    from fusion.cpd import rigid_cpd

    out = {}
    iterations = 500
    for method in ("torch", "pycpd"):
        _say(f"{label}: {method}, {len(fixed)} x {len(moving)} points")
        t = time.perf_counter()
        try:
            r = rigid_cpd(fixed, moving, scale=scale, w=w, method=method, init=init,
                          sigma2=sigma2, tolerance=1e-9 if method == "torch" else 0.0,
                          max_iterations=iterations, threads=threads)
            out[method] = (r, time.perf_counter() - t, None)
            if method == "torch":
                iterations = max(r.iterations, 1)
        except ValueError as exc:
            out[method] = (None, time.perf_counter() - t, str(exc))
    rows = []
    ours = out["torch"][0]
    for method, (r, seconds, error) in out.items():
        row = {"case": label, "method": method, "points": f"{len(fixed)}x{len(moving)}"}
        if r is None:
            row.update({"seconds": seconds, "iterations": "—", "note": error.split(";")[0]})
        else:
            row.update({
                "seconds": seconds, "iterations": r.iterations,
                "ms/iteration": 1000.0 * seconds / max(r.iterations, 1),
                "sigma2 mm²": r.sigma2, "scale": r.scale, "log-likelihood": r.log_likelihood,
                "error mm": tre_of(r.fixed_from_moving),
            })
            if method == "pycpd" and ours is not None:
                row["max |Δ| to ours mm"] = _max_difference(ours.fixed_from_moving,
                                                            r.fixed_from_moving, moving)
                row["ours faster ×"] = seconds / out["torch"][1]
        rows.append(row)
    return rows, ours


_LARGE_WORKER = r"""
import json, sys, time
import numpy as np
from calib import transforms as tf
from fusion.cpd import rigid_cpd
def peak_mb():
    # VmHWM belongs to this process image; getrusage's ru_maxrss would also count the
    # parent's peak, which Linux carries over an exec.
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
data = np.load(sys.argv[1])
threads = None if sys.argv[2] == "none" else int(sys.argv[2])
t = time.perf_counter()
r = rigid_cpd(data["fixed"], data["moving"], init=np.eye(4), w=0.1, threads=threads)
seconds = time.perf_counter() - t
rot, trans = tf.pose_error(r.fixed_from_moving, data["truth"])
err = np.linalg.norm(tf.apply(r.fixed_from_moving, data["moving"])
                     - tf.apply(data["truth"], data["moving"]), axis=1).max()
print(json.dumps({"seconds": seconds, "iterations": r.iterations, "sigma2": r.sigma2,
                  "rotation_deg": float(np.degrees(rot)), "max_error_mm": float(err),
                  "stages": r.stages, "device": r.device,
                  "peak_rss_mb": peak_mb()}))
"""


def _large_row(us_points: np.ndarray, n: int, threads, rng) -> dict:
    import numpy as np

    fixed, moving, truth = _known_motion(us_points, n, rng)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "large.npz"
        np.savez(path, fixed=fixed, moving=moving, truth=truth)
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
        proc = subprocess.run([sys.executable, "-c", _LARGE_WORKER, str(path),
                               "none" if threads is None else str(threads)],
                              capture_output=True, text=True, encoding="utf-8", env=env,
                              check=False)
    if proc.returncode != 0:
        raise ValueError(f"large row: the worker failed: {proc.stderr.strip().splitlines()[-1]}")
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    return {"case": "large: US vessel surface, known motion", "method": "torch",
            "points": f"{n}x{n}", "seconds": res["seconds"], "iterations": res["iterations"],
            "ms/iteration": 1000.0 * res["seconds"] / max(res["iterations"], 1),
            "sigma2 mm²": res["sigma2"], "peak memory MB": res["peak_rss_mb"],
            "error mm": res["max_error_mm"], "rotation error °": res["rotation_deg"],
            "note": " then ".join(s["stage"] for s in res["stages"])}


def _breath_hold_rows(seed: int, size: str, breath_holds, n: int, threads) -> list[dict]:
    """Row 6: the whole pipeline, no initial guess, at each breath hold."""
    from fusion.phantoms.abdomen import make_abdomen_case
    from fusion.vessel_registration import landmark_tre, register_vessels

    rows = []
    for hold in breath_holds:
        _say(f"pipeline at breath hold {hold:g} s: phantom, segmentation, points, CPD")
        case = make_abdomen_case(seed, hold, size)
        t = time.perf_counter()
        reg = register_vessels(case.ct, case.us3d, points=n, seed=seed, threads=threads)
        seconds = time.perf_counter() - t
        tre = landmark_tre(reg.us3d_from_ct, case.landmarks_ct, case.landmarks_us3d)
        rows.append({"case": f"pipeline: breath hold {hold:g} s, no init", "method": "torch",
                     "points": f"{len(reg.us_points)}x{len(reg.ct_points)}",
                     "seconds": seconds, "iterations": reg.cpd.iterations,
                     "sigma2 mm²": reg.cpd.sigma2, "error mm": float(tre.mean()),
                     "max error mm": float(tre.max()),
                     "note": f"seed 003: 1.32 mm; CPD {reg.seconds['cpd']:.1f} s"})
    return rows


def _known_motion(points: np.ndarray, n: int, rng):
    """Two samples of ``n`` surface points; the second moved by a known rigid motion + noise.

    The samples are disjoint when the surface has ``2n`` vertices, else drawn
    independently (they share some vertices; the noise still differs).
    """
    import numpy as np

    from calib import transforms as tf

    if len(points) < n:
        raise ValueError(f"the US vessel surface has {len(points)} vertices, fewer than the "
                         f"{n} this row needs")
    if len(points) >= 2 * n:
        order = rng.permutation(len(points))
        fixed, other = points[order[:n]], points[order[n:2 * n]]
    else:
        fixed = points[rng.choice(len(points), n, replace=False)]
        other = points[rng.choice(len(points), n, replace=False)]
    truth = tf.transform_from_euler([np.radians(6.0), np.radians(-4.0), np.radians(5.0),
                                     6.0, -4.0, 3.0])
    moving = tf.apply(tf.invert(truth), other) + rng.normal(0.0, 0.3, other.shape)
    return fixed, moving, truth


def run_cpd_benchmark(quick: bool = False, points: int | None = None, large: int | None = None,
                      seed: int = 3, breath_hold_s: float = 1.0, threads: int | None = None,
                      breath_holds=(0.0, 0.5, 1.0, 1.5, 2.0)) -> tuple[list[dict], dict]:
    """Rows of the benchmark (see the module docstring) and its settings."""
    import numpy as np
    import torch

    from calib import transforms as tf
    from fusion.cpd import default_threads, rigid_cpd
    from fusion.pointsets import thin_points
    from fusion.vessel_registration import landmark_tre

    size = "small" if quick else "paper"
    n = points or (1500 if quick else 5000)
    n_large = (10000 if quick else 50000) if large is None else large
    rng = np.random.default_rng(seed)
    t = time.perf_counter()
    _say(f"phantom seed {seed} ({size}), vessel segmentation and surfaces")
    case, ct_all, ct_seen, us = _vessel_points(seed, breath_hold_s, size)
    prep = time.perf_counter() - t

    # 1-2: the same EM in both, on a well-posed pair (US vessel surface, known motion).
    fixed, moving, truth = _known_motion(us, n, rng)

    def motion_error(m):
        return float(np.max(np.linalg.norm(tf.apply(m, moving) - tf.apply(truth, moving),
                                           axis=1)))

    rows, rigid = _pair_rows("rigid: US vessel surface, known motion", fixed, moving,
                             np.eye(4), False, 0.1, threads, motion_error)
    # Similarity from the rigid answer and a small variance: from far, with a large variance,
    # both implementations shrink the moving set (the scale collapses) the same way.
    more, _ = _pair_rows("similarity: US vessel surface, known motion", fixed, moving,
                         rigid.fixed_from_moving, True, 0.1, threads, motion_error,
                         sigma2=4.0 * rigid.sigma2)
    rows += more
    # 3: the cross-modal pair of the paper, CT points the US sees, 5 degrees / 5 mm off.
    us_n = thin_points(us, n, rng)
    seen = thin_points(ct_seen, n, rng)
    init = tf.transform_from_euler([np.radians(3.0), np.radians(-2.5), np.radians(3.0),
                                    3.0, -3.0, 2.5]) @ case.us3d_from_ct

    def tre_of(m):
        return float(landmark_tre(m, case.landmarks_ct, case.landmarks_us3d).mean())

    more, _ = _pair_rows("rigid: CT (seen) to US vessel points", us_n, seen, init, False, 0.1,
                         threads, tre_of)
    rows += more
    # 4: no start at all, whole-liver CT.
    whole = thin_points(ct_all, n, rng)
    _say("robust start, whole-liver CT to US")
    t = time.perf_counter()
    r = rigid_cpd(us_n, whole, w=0.1, threads=threads, seed=rng)
    rows.append({"case": "robust start: whole-liver CT to US, no init", "method": "torch",
                 "points": f"{len(us_n)}x{len(whole)}", "seconds": time.perf_counter() - t,
                 "iterations": r.iterations, "sigma2 mm²": r.sigma2,
                 "error mm": tre_of(r.fixed_from_moving),
                 "note": f"{len(r.starts)} starts, won: {r.start}"})
    if n_large > 0:
        _say(f"large: {n_large} x {n_large} points in a fresh process")
        try:
            rows.append(_large_row(us, n_large, threads, rng))
        except ValueError as exc:
            rows.append({"case": "large", "method": "torch", "points": f"{n_large}x{n_large}",
                         "note": f"failed: {exc}"})
    rows += _breath_hold_rows(seed, size, breath_holds, n, threads)
    settings = {
        "phantom": {"seed": seed, "breath_hold_s": breath_hold_s, "size": size,
                    "vessel_surface_vertices": {"ct": len(ct_all), "ct_in_us_field": len(ct_seen),
                                                "us": len(us)},
                    "preparation_s": prep},
        "error mm": "known-motion rows: largest displacement error over the moving points; "
                    "CT rows: mean tumour-centroid TRE",
        "known motion": "6, -4, 5 degrees and (6, -4, 3) mm, noise 0.3 mm per axis",
        "CT start": "truth composed with 3, -2.5, 3 degrees and (3, -3, 2.5) mm",
        "w": 0.1, "tolerance": "ours: 1e-9 relative change of the log-likelihood (at most 500 "
        "iterations); pycpd: the same number of iterations as ours, from the same start",
        "breath-hold rows": "register_vessels on the CT and the US at that breath hold: "
        "both segmentations, surface points, the multi-start with no initial guess; "
        "seconds = the whole pipeline",
        "similarity start": "the rigid row's result, sigma² four times its final one",
        "pycpd_fixed_scale": "scale update disabled, exact sigma² update (its own diverges)",
        "torch_threads": threads if threads else "per run: fusion.cpd.default_threads() (torch's "
        f"count, one when the load average is at least the cores; {default_threads()} at the "
        "start)", "cpus": os.cpu_count(),
        "load_average_at_start": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "torch": torch.__version__,
        "device": "cuda (auto)" if torch.cuda.is_available() else "cpu",
    }
    return rows, settings
