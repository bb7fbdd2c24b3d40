"""``usnav bench calibration-methods``: every tool and robot calibration against simulated truth.

For each method and noise level, the simulators of :mod:`calib.sim.tracking`
draw a recording with known ground truth; the table gives the rotation and
translation error of the result against that truth (the mean over the
trials), the method's own fit statistic, iterations where it iterates, the
median run time, and beside it the figure the seed paper reports for its
method on real hardware:

- seed 001 (joint template pivot): tip calibration error 0.164 mm (253 frames);
- seed 004 (hand-eye without AX = XB + three-point TCP): 0.33 mm and 1.03°
  between the drilled and the planned path (mean; guide axis in the base);
- seed 000 (instrument–plane model): image error on held-out poses, mean
  about 0.6 mm, max < 2 mm.

Noise levels (per axis, Gaussian): tracker marker spheres σ, robot
repeatability σ in mm and degrees, blob centroid σ in pixels; "typical" is an
optical tracker of the Polaris class and an industrial arm.
"""

from __future__ import annotations

import argparse
import math
import time

__all__ = ["NOISE_LEVELS", "run_calibration_benchmark", "add_benchmarks"]

NOISE_LEVELS = {
    "none": {"marker_mm": 0.0, "robot_mm": 0.0, "robot_deg": 0.0, "blob_px": 0.0},
    "low": {"marker_mm": 0.1, "robot_mm": 0.02, "robot_deg": 0.005, "blob_px": 0.5},
    "typical": {"marker_mm": 0.25, "robot_mm": 0.05, "robot_deg": 0.01, "blob_px": 1.0},
    "high": {"marker_mm": 0.5, "robot_mm": 0.1, "robot_deg": 0.02, "blob_px": 2.0},
}

COLUMNS = ["method", "noise", "rotation error (°)", "translation error (mm)", "fit statistic",
           "iterations", "time (ms)", "seed reports"]

_SEED_001 = "seed 001: tip error (E_MSE) 0.164 mm, 253 frames"
_SEED_004 = "seed 004: 0.33 mm, 1.03° (drilled vs planned path, mean)"
_SEED_001_TIP = (0.337, 25.317, 1.33)
_SEED_000 = "seed 000: held-out image error mean ≈ 0.6 mm, max < 2 mm"


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, (time.perf_counter() - t0) * 1e3


class _Acc:
    """Collects per-trial numbers for one row and turns them into the row."""

    def __init__(self, method: str, level: str, seed_figure: str = ""):
        self.method, self.level, self.seed_figure = method, level, seed_figure
        self.rot, self.trans, self.stat, self.iters, self.ms = [], [], [], [], []
        self.stat_name = ""

    def add(self, rot=math.nan, trans=math.nan, stat=math.nan, stat_name="", iters=None,
            ms=math.nan):
        self.rot.append(rot)
        self.trans.append(trans)
        self.stat.append(stat)
        self.stat_name = stat_name or self.stat_name
        if iters is not None:
            self.iters.append(iters)
        self.ms.append(ms)

    def row(self) -> dict:
        import numpy as np

        def mean(v):
            v = np.asarray(v, dtype=float)
            return float(np.mean(v)) if np.all(np.isfinite(v)) and len(v) else float("nan")

        stat = mean(self.stat)
        return {
            "method": self.method, "noise": self.level,
            "rotation error (°)": mean(np.degrees(self.rot)),
            "translation error (mm)": mean(self.trans),
            "fit statistic": f"{self.stat_name} {stat:.3g}" if self.stat_name else "—",
            "iterations": (f"{int(np.median(self.iters))}" if self.iters else "—"),
            "time (ms)": float(np.median(self.ms)),
            "seed reports": self.seed_figure or "—",
            "fit_value": stat, "trials": len(self.ms),
        }


def _pivot_rows(level, noise, trials, rng) -> list[dict]:
    import numpy as np

    from calib.pivot import pivot_calibration, pivot_joint_template
    from calib.sim import tracking as sim

    rows = {k: _Acc(k, level) for k in ("pivot algebraic", "pivot sphere",
                                         "pivot algebraic, 10% outliers",
                                         "pivot robust, 10% outliers")}
    joint = {s: _Acc(f"pivot joint template ({s}), seed 001 geometry", level, _SEED_001)
             for s in ("lm", "gradient-descent")}
    for _ in range(trials):
        clean = sim.simulate_pivot(60, marker_noise_mm=noise["marker_mm"], seed=rng)
        dirty = sim.simulate_pivot(60, marker_noise_mm=noise["marker_mm"],
                                   outlier_fraction=0.1, seed=rng)
        for key, data, method in (("pivot algebraic", clean, "algebraic"),
                                  ("pivot sphere", clean, "sphere"),
                                  ("pivot algebraic, 10% outliers", dirty, "algebraic"),
                                  ("pivot robust, 10% outliers", dirty, "robust")):
            res, ms = _timed(lambda d=data, m=method: pivot_calibration(d.poses, m))
            rows[key].add(trans=float(np.linalg.norm(res.tip - data.tip)), stat=res.rms_mm,
                          stat_name="rms (mm)", ms=ms)
        # seed 001's set-up: the tip 25 mm from the marker origin (its p_D0), turned over 130°
        frames = sim.simulate_pivot(60, tip=_SEED_001_TIP, max_tilt_deg=65.0,
                                    marker_noise_mm=noise["marker_mm"], seed=rng)
        for solver, acc in joint.items():
            res, ms = _timed(lambda s=solver, f=frames: pivot_joint_template(
                f.marker_points, f.markers, solver=s))
            acc.add(trans=float(np.linalg.norm(res.tip - frames.tip)), stat=res.pivot.rms_mm,
                    stat_name="tip rms (mm)",
                    iters=res.iterations["template"] + res.iterations["tip"], ms=ms)
    return [a.row() for a in (*rows.values(), *joint.values())]


def _tcp_rows(level, noise, trials, rng) -> list[dict]:
    import numpy as np

    from calib.dual_arm import dual_arm_calibration
    from calib.sim import tracking as sim
    from calib.tcp import tcp_four_posture, tcp_from_three_points
    from calib.transforms import rotation_error, translation_error

    three = _Acc("tcp three points (seed 004)", level)
    four = _Acc("tcp four postures (seed 003)", level)
    dual = _Acc("dual-arm, 6 touch points (seed 003)", level)
    for _ in range(trials):
        s3 = sim.simulate_three_point_tcp(point_noise_mm=noise["marker_mm"], seed=rng)
        res, ms = _timed(lambda s=s3: tcp_from_three_points(*s.points, s.tracker_from_marker))
        three.add(rotation_error(res.frame_from_tcp, s3.marker_from_tcp),
                  translation_error(res.frame_from_tcp, s3.marker_from_tcp), ms=ms)
        s4 = sim.simulate_four_posture(4, robot_noise_mm=noise["robot_mm"] + noise["marker_mm"],
                                       robot_noise_deg=noise["robot_deg"], seed=rng)
        res4, ms = _timed(lambda s=s4: tcp_four_posture(s.base_from_flange))
        four.add(trans=float(np.linalg.norm(res4.tcp - s4.tcp)), stat=res4.rms_mm,
                 stat_name="rms (mm)", ms=ms)
        sd = sim.simulate_dual_arm(6, noise_mm=noise["marker_mm"], seed=rng)
        resd, ms = _timed(lambda s=sd: dual_arm_calibration(s.points_ib, s.points_pb))
        dual.add(rotation_error(resd.pb_from_ib, sd.pb_from_ib),
                 translation_error(resd.pb_from_ib, sd.pb_from_ib), resd.validation_rms_mm,
                 "leave-one-out (mm)", ms=ms)
    return [three.row(), four.row(), dual.row()]


def _axis_errors(base_from_tcp_true, base_from_tcp_est) -> tuple[float, float]:
    """Seed 004's e_θ (radians) between guide axes and e_d (mm) from the true tip to the line."""
    import numpy as np

    zt, ze = base_from_tcp_true[:3, 2], base_from_tcp_est[:3, 2]
    angle = float(np.arctan2(np.linalg.norm(np.cross(zt, ze)), abs(zt @ ze)))
    d = base_from_tcp_true[:3, 3] - base_from_tcp_est[:3, 3]
    return angle, float(np.linalg.norm(np.cross(d, ze)))


def _hand_eye_rows(level, noise, trials, rng) -> list[dict]:
    from calib import hand_eye as he
    from calib.sim import tracking as sim
    from calib.tcp import tcp_from_three_points
    from calib.transforms import rotation_error, translation_error

    names = [*he.HAND_EYE_METHODS, *he.ROBOT_WORLD_METHODS]
    accs = {m: _Acc(f"hand-eye {m} (OpenCV), 20 poses", level) for m in names}
    traj = {f: _Acc(f"hand-eye trajectory (seed 004, {f}), 42 poses", level)
            for f in ("mean", "paper")}
    combined = _Acc("hand-eye trajectory + tcp three points: guide axis", level, _SEED_004)
    for _ in range(trials):
        s = sim.simulate_hand_eye(20, "eye-to-hand", marker_noise_mm=noise["marker_mm"],
                                  robot_noise_mm=noise["robot_mm"],
                                  robot_noise_deg=noise["robot_deg"], seed=rng)
        for m in names:
            res, ms = _timed(lambda m=m, s=s: he.hand_eye_calibration(
                s.base_from_flange, s.sensor_from_target, "eye-to-hand", m))
            accs[m].add(rotation_error(res.flange_from_mounted, s.flange_from_mounted),
                        translation_error(res.flange_from_mounted, s.flange_from_mounted),
                        res.translation_rms_mm, "residual (mm)", ms=ms)
        st = sim.simulate_trajectory_hand_eye(marker_noise_mm=noise["marker_mm"],
                                              robot_noise_mm=noise["robot_mm"],
                                              robot_noise_deg=noise["robot_deg"], seed=rng)
        for fit, acc in traj.items():
            res, ms = _timed(lambda f=fit, st=st: he.hand_eye_trajectory(st.segments, f))
            acc.add(rotation_error(res.flange_from_mounted, st.flange_from_marker),
                    translation_error(res.flange_from_mounted, st.flange_from_marker),
                    res.translation_rms_mm, "residual (mm)", ms=ms)
            if fit == "mean":
                hand = res
        # TCP digitised with the same tracker: tube points and the marker pose both noisy
        s3 = sim.simulate_three_point_tcp(point_noise_mm=noise["marker_mm"], seed=rng)
        seen, _ = sim.observe_markers(s3.tracker_from_marker[None], sim.ROBOT_MARKERS,
                                      noise["marker_mm"], rng)
        tcp = tcp_from_three_points(*s3.points, seen[0])
        base_from_flange = st.segments["rotation"][0][0]
        truth = base_from_flange @ st.flange_from_marker @ s3.marker_from_tcp
        est = base_from_flange @ hand.flange_from_mounted @ tcp.frame_from_tcp
        e_theta, e_d = _axis_errors(truth, est)
        combined.add(e_theta, e_d, ms=math.nan)
    out = [a.row() for a in (*accs.values(), *traj.values())]
    row = combined.row()
    row["fit statistic"] = "e_θ, e_d of the guide axis"
    out.append(row)
    return out


def _instrument_rows(level, noise, trials, rng) -> list[dict]:
    import numpy as np

    from calib.instrument_plane import instrument_plane_calibration, instrument_plane_errors
    from calib.sim import tracking as sim
    from calib.transforms import invert, rotation_error, translation_error

    acc = _Acc("instrument-plane (seed 000), 20 fit + 5 held out", level, _SEED_000)
    worst = []
    for _ in range(trials):
        s = sim.simulate_instrument_plane(25, blob_noise_px=noise["blob_px"],
                                          robot_noise_mm=noise["robot_mm"],
                                          robot_noise_deg=noise["robot_deg"], seed=rng)
        res, ms = _timed(lambda s=s: instrument_plane_calibration(s.base_from_flange[:20],
                                                                  s.blobs[:20]))
        val = instrument_plane_errors(s.base_from_flange[20:], s.blobs[20:],
                                      res.us2d_from_base, res.pixels_per_mm)
        base_truth = invert(s.us2d_from_base)
        base_est = invert(res.us2d_from_base)
        acc.add(rotation_error(base_est, base_truth), translation_error(base_est, base_truth),
                val["mean_distance_mm"], "held-out mean (mm)", iters=res.iterations, ms=ms)
        worst.append(val["max_distance_mm"])
    row = acc.row()
    row["fit statistic"] += f", max {np.max(worst):.3g}"
    row["held_out_max_mm"] = float(np.max(worst))
    return [row]


def run_calibration_benchmark(quick: bool = False, seed: int = 0, trials: int | None = None,
                              levels=None) -> list[dict]:
    """All rows of the benchmark (see the module docstring); reproducible from ``seed``."""
    levels = levels or (("none", "typical") if quick else ("none", "low", "typical", "high"))
    import numpy as np

    trials = trials or (2 if quick else 5)
    rng = np.random.default_rng(seed)
    rows = []
    for level in levels:
        noise = NOISE_LEVELS[level]
        rows += _pivot_rows(level, noise, trials, rng)
        rows += _tcp_rows(level, noise, trials, rng)
        rows += _hand_eye_rows(level, noise, trials, rng)
        rows += _instrument_rows(level, noise, trials, rng)
    # group by method so each method's sweep reads down the table
    order = list(dict.fromkeys(r["method"] for r in rows))
    return sorted(rows, key=lambda r: (order.index(r["method"]), levels.index(r["noise"])))


def _bench(args: argparse.Namespace) -> int:
    from calib.bench.report import report

    t0 = time.perf_counter()
    rows = run_calibration_benchmark(quick=args.quick, seed=args.seed, trials=args.trials)
    levels = sorted({r["noise"] for r in rows}, key=list(NOISE_LEVELS).index)
    settings = {"quick": args.quick, "seed": args.seed,
                "trials": rows[0]["trials"] if rows else 0,
                "noise_levels": {k: NOISE_LEVELS[k] for k in levels}}
    report("calibration-methods", rows, args.out, settings, COLUMNS)
    print("\nnoise levels (σ per axis): " + "; ".join(
        f"{k}: markers {v['marker_mm']} mm, robot {v['robot_mm']} mm / {v['robot_deg']}°, blobs "
        f"{v['blob_px']} px" for k, v in settings["noise_levels"].items()))
    print(f"mean over {settings['trials']} trials; time is the median per call; "
          f"total {time.perf_counter() - t0:.1f} s")
    return 0


def add_benchmarks(bench: argparse._SubParsersAction) -> None:
    """Register ``usnav bench calibration-methods``."""
    p = bench.add_parser("calibration-methods",
                         help="pivot, TCP, dual-arm, hand-eye, instrument-plane vs simulated truth",
                         description="Sweep noise levels over simulated recordings and compare "
                         "every tool/robot calibration's error against ground truth, beside the "
                         "figures seeds 000, 001 and 004 report.")
    p.add_argument("--quick", action="store_true",
                   help="two noise levels, two trials (a few seconds)")
    p.add_argument("--trials", type=int, default=None, help="trials per row (default 5, quick 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", metavar="DIR", help="folder (or .json file) for the JSON report")
    p.set_defaults(func=_bench)
