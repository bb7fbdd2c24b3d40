"""``usnav bench slice-registration --suite``: the slice registration on data it was not tuned on.

Issue 21's evaluation suite. Each case of :mod:`fusion.bench.slice_suite_cases`
(the digital abdomen, PLUS's real bone sweep, the independent linear-probe
generator at three geometries) gets one table: every method of
:data:`METHODS` from the same starts, SimpleITK's own registration framework
(:mod:`fusion.bench.slice_suite_sitk`) among them, measured in the same run.
Starts are the truth plus U(±rotation) and U(±translation) per parameter,
redrawn while under a quarter of the fan falls in the volume. Success = at
most 0.05 rad and 5 mm (seed 003's Euclidean errors of the Euler angles and
of the translation) and a fan TRE of at most 2 mm.
"""

from __future__ import annotations

import time

import numpy as np

from fusion.bench.slice_suite_cases import CASES, build_case

__all__ = ["METHODS", "SUCCESS_TRE_MM", "run_suite", "case_rows"]

SUCCESS_TRE_MM = 2.0
# name -> (preset, similarity) of fusion.mrf, or "sitk" for the reference
METHODS = {"fast-ssd": ("fast", "ssd"), "fast-ncc": ("fast", "ncc"),
           "fast-lncc": ("fast", "lncc"), "paper-ssd": ("paper", "ssd"), "sitk": "sitk"}
DEFAULT_METHODS = ("fast-ssd", "fast-ncc", "fast-lncc", "sitk")
COLUMNS = ["method", "starts", "registrations", "rotation after mean / max (rad)",
           "translation after mean / max (mm)", "fan TRE mean / max (mm)", "success",
           "s / registration median / max", "SimpleITK time / ours"]


def _draw_start(rng, truth, level, points, rotation, translation, max_tries=200):
    from fusion import slicing

    for _ in range(max_tries):
        dev = np.concatenate([rng.uniform(-rotation, rotation, 3),
                              rng.uniform(-translation, translation, 3)])
        _, inside = slicing.sample_slices(level, (truth + dev)[None], points)
        if inside.mean() >= slicing.MIN_OVERLAP:
            return truth + dev
    raise ValueError("suite: no start keeps a quarter of the fan in the volume")


def _fan_tre(fan_points: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance (mm) between where two us2d_from_us3d put the fan pixels in us3d."""
    from calib import transforms as tf

    q = np.column_stack([fan_points, np.zeros(len(fan_points))])
    return float(np.mean(np.linalg.norm(tf.apply(tf.invert(a), q) - tf.apply(tf.invert(b), q),
                                        axis=1)))


def _fan_points(mask, spacing, step):
    rows, cols = np.nonzero(mask)
    return np.column_stack([cols * spacing[0], rows * spacing[1]])[::step]


def _register(method, prepared, volume, frame, init, seed):
    from fusion import mrf
    from fusion.bench.slice_suite_sitk import sitk_register

    if METHODS[method] == "sitk":
        return sitk_register(volume, frame.image, frame.spacing, frame.mask, init, seed)
    preset, similarity = METHODS[method]
    res = mrf.register_slice(prepared[preset], frame.image, frame.spacing, init, preset=preset,
                             similarity=similarity, mask=frame.mask, seed=seed, device="cpu")
    return res.params, res.seconds


def run_case(name: str, methods=DEFAULT_METHODS, starts: int = 3, quick: bool = False,
             seed: int = 0, say=lambda text: None) -> tuple[list[dict], dict]:
    """All registrations of one case; returns (records, case information)."""
    from calib import transforms as tf
    from fusion import mrf, slicing

    t0 = time.perf_counter()
    case = build_case(name, quick, seed)
    info = {"case": name, "description": case.description, "build_seconds":
            time.perf_counter() - t0, "start_ranges": [list(r) for r in case.start_ranges],
            "prepare_seconds": [], **case.notes}
    say(f"{name}: built in {info['build_seconds']:.1f} s")
    records = []
    for g, group in enumerate(case.groups):
        t0 = time.perf_counter()
        presets = sorted({METHODS[m][0] for m in methods if METHODS[m] != "sitk"})
        prepared = {p: mrf.prepare_volume(group.volume, p, "cpu") for p in presets}
        info["prepare_seconds"].append(time.perf_counter() - t0)
        full = slicing.volume_level(group.volume, "cpu")
        for f, frame in enumerate(group.frames):
            fan = _fan_points(frame.mask, frame.spacing, 1)
            check = fan[::max(1, len(fan) // 4000)]
            truth_m = tf.transform_from_euler(frame.truth)
            for rot, trans in case.start_ranges:
                rng = np.random.default_rng([seed, g, f, int(1000 * rot), int(trans)])
                for _ in range(starts):
                    init = _draw_start(rng, frame.truth, full, check, rot, trans)
                    for method in methods:
                        params, seconds = _register(method, prepared, group.volume, frame,
                                                    init, len(records))
                        rec = {"case": name, "group": g, "frame": frame.label,
                               "starts": f"U(±{rot:g} rad, ±{trans:g} mm)", "method": method,
                               "truth": frame.truth.tolist(), "init": init.tolist(),
                               "params": np.asarray(params).tolist(), "seconds": seconds,
                               "rot_before": float(np.linalg.norm(init[:3] - frame.truth[:3])),
                               "trans_before": float(np.linalg.norm(init[3:] - frame.truth[3:])),
                               "rot_after": float(np.linalg.norm(params[:3] - frame.truth[:3])),
                               "trans_after": float(np.linalg.norm(params[3:]
                                                                   - frame.truth[3:])),
                               "fan_tre_after": _fan_tre(check, tf.transform_from_euler(params),
                                                         truth_m)}
                        records.append(rec)
                        say(f"{name} {frame.label} {rec['starts']} {method}: "
                            f"{rec['rot_before']:.3f} rad {rec['trans_before']:.1f} mm → "
                            f"{rec['rot_after']:.4f} rad {rec['trans_after']:.2f} mm, TRE "
                            f"{rec['fan_tre_after']:.2f} mm in {seconds:.2f} s")
    return records, info


def _ok(records) -> np.ndarray:
    from fusion.slice_io import succeeded

    ra, ta, tre = (np.array([r[k] for r in records]) for k in ("rot_after", "trans_after",
                                                               "fan_tre_after"))
    return succeeded(ra, ta) & (tre <= SUCCESS_TRE_MM)


def case_rows(records: list[dict]) -> list[dict]:
    """One row per (method, start range) of a case's records, with the numbers behind it."""
    rows = []
    ranges = list(dict.fromkeys(r["starts"] for r in records))
    methods = list(dict.fromkeys(r["method"] for r in records))
    for rng_text in ranges:
        ref = [r for r in records if r["starts"] == rng_text and r["method"] == "sitk"]
        ref_median = float(np.median([r["seconds"] for r in ref])) if ref else None
        for method in methods:
            runs = [r for r in records if r["starts"] == rng_text and r["method"] == method]
            if not runs:
                continue

            def col(key, runs=runs):
                return np.array([r[key] for r in runs], dtype=float)

            ok = _ok(runs)
            sec = col("seconds")
            good = ok if ok.any() else np.ones(len(runs), bool)
            ratio = ref_median / float(np.median(sec)) if ref_median else None
            rows.append({
                "method": method, "starts": rng_text, "registrations": len(runs),
                "rotation after mean / max (rad)":
                    f"{col('rot_after').mean():.3f} / {col('rot_after').max():.3f}",
                "translation after mean / max (mm)":
                    f"{col('trans_after').mean():.2f} / {col('trans_after').max():.2f}",
                "fan TRE mean / max (mm)":
                    f"{col('fan_tre_after').mean():.2f} / {col('fan_tre_after').max():.2f}",
                "success": f"{int(ok.sum())}/{len(runs)} ({100 * ok.mean():.0f} %)",
                "s / registration median / max": f"{np.median(sec):.2f} / {sec.max():.2f}",
                "SimpleITK time / ours": "—" if method == "sitk" or ratio is None
                else f"{ratio:.1f}×",
                "_numbers": {"success_rate": float(ok.mean()),
                             "rotation_after_mean_success": float(col("rot_after")[good].mean()),
                             "translation_after_mean_success":
                                 float(col("trans_after")[good].mean()),
                             "fan_tre_mean_success": float(col("fan_tre_after")[good].mean()),
                             "seconds_median": float(np.median(sec)),
                             "seconds_max": float(sec.max()), "sitk_over_ours": ratio}})
    return rows


def run_suite(cases=CASES, methods=DEFAULT_METHODS, starts: int | None = None,
              quick: bool = False, seed: int = 0, progress=None) -> list[dict]:
    """Every case in turn; returns one ``{"case", "info", "rows", "records"}`` per case."""
    for c in cases:
        if c not in CASES:
            raise ValueError(f"--cases: unknown case {c!r} (have {', '.join(CASES)})")
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"--methods: unknown method {m!r} (have {', '.join(METHODS)})")
    n = starts if starts is not None else (1 if quick else 3)
    if n < 1:
        raise ValueError(f"--starts: expected a positive integer, got {n}")
    say = progress or (lambda text: None)
    out = []
    for c in cases:
        records, info = run_case(c, tuple(methods), n, quick, seed, say)
        out.append({"case": c, "info": info, "rows": case_rows(records), "records": records})
    return out


def suite_main(args) -> int:
    """``usnav bench slice-registration --suite``: a table per case, the JSON to ``--out``."""
    import sys
    from pathlib import Path

    import SimpleITK as sitk
    import torch

    from calib.bench.report import report, write_benchmark_json
    from fusion.bench.slice_suite_sitk import SETTINGS as SITK_SETTINGS

    torch.set_num_threads(args.threads)
    sitk.ProcessObject_SetGlobalDefaultNumberOfThreads(args.threads)
    cases = tuple(c.strip() for c in (args.cases or ",".join(CASES)).split(",") if c.strip())
    methods = tuple(m.strip() for m in (args.methods or ",".join(DEFAULT_METHODS)).split(",")
                    if m.strip())
    results = run_suite(cases, methods, args.starts, args.quick, args.seed,
                        None if args.quiet else (lambda t: print(t, file=sys.stderr,
                                                                 flush=True)))
    numbers = []
    for res in results:
        info = res["info"]
        print(f"\n### {res['case']}: {info['description']}\n")
        report(f"slice-registration --suite {res['case']}",
               [{k: v for k, v in r.items() if k != "_numbers"} for r in res["rows"]],
               None, None, COLUMNS)
        floor = info.get("tracking_noise_floor")
        if floor:
            print("\ntracking-noise floor (frame vs the midpoint of its neighbours): fan TRE "
                  f"median {floor['fan_tre_median_mm']:.2f} mm (max "
                  f"{floor['fan_tre_max_mm']:.2f}), {floor['rotation_median_rad']:.4f} rad, "
                  f"{floor['translation_median_mm']:.2f} mm")
        prep = info["prepare_seconds"]
        print(f"\ncase built in {info['build_seconds']:.1f} s; volume pyramids "
              f"{np.median(prep):.2f} s median" if prep else "")
        numbers += [{"case": res["case"]} | {k: v for k, v in r.items() if k != "_numbers"}
                    | r["_numbers"] for r in res["rows"]]
    if args.out is not None:
        target = Path(args.out)
        target = (target / "slice-registration-suite.json" if target.suffix != ".json"
                  else target)
        write_benchmark_json(target, "slice-registration --suite", numbers, {
            "cases": list(cases), "methods": list(methods), "quick": args.quick,
            "success": {"rotation_rad": 0.05, "translation_mm": 5.0,
                        "fan_tre_mm": SUCCESS_TRE_MM},
            "seconds": "per registration, with the 2D image's pyramid; the volume's pyramid "
                       "is built once per 3D US", "threads": args.threads,
            "sitk_reference": SITK_SETTINGS, "case_info": [r["info"] for r in results],
            "registrations": [rec for r in results for rec in r["records"]]})
        print(f"\nwrote {target}")
    return 0
