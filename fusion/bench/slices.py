"""``usnav bench slice-registration``: seed 003 §V-B on the digital abdomen, both presets.

15 pairs, 3 starts each within 15 mm and 0.6 rad of the truth, on the
digital abdomen (:mod:`fusion.phantoms.slice_pairs`); both presets beside the
paper's figures (0.526 → 0.016 rad, 13.39 → 1.94 mm, about 120 s on 8 cores).
``--suite`` runs issue 21's evaluation suite instead (:mod:`fusion.bench.slice_suite`).
``--diagnose`` registers each failure of the fast preset again from the truth
itself with the screen off, to say where the miss comes from
(:func:`classify_failure`).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import TYPE_CHECKING

from fusion.choices import SIMILARITIES

if TYPE_CHECKING:
    import numpy as np

__all__ = ["run_slice_benchmark", "add_benchmarks", "classify_failure", "diagnose_failure",
           "DIAGNOSES"]

PAPER_FIGURES = {"registrations": 45, "rotation_before": 0.526, "rotation_after": 0.016,
                 "translation_before": 13.39, "translation_after": 1.94, "seconds": 120.0}


# the kinds of failure --diagnose tells apart (classify_failure), and how, for the report
DIAGNOSES = ("similarity", "search", "levels")
DIAGNOSIS_METHOD = ("each failure of the fast preset registered again from the truth with the "
                    "screen off; similarity: a pose outside the success bounds scores better "
                    "than the truth's basin; search: from the truth it succeeds; levels: from "
                    "the truth it fails too")


# --------------------------------------------------------------------------- benchmark


def _start(rng: np.random.Generator, truth: np.ndarray, level, fan_points, max_tries: int = 200):
    """A §V-B start: truth + U(±0.6 rad) and U(±15 mm) per parameter, redrawn if it misses."""
    import numpy as np

    from fusion import slicing

    for tries in range(1, max_tries + 1):
        dev = np.concatenate([rng.uniform(-0.6, 0.6, 3), rng.uniform(-15.0, 15.0, 3)])
        _, inside = slicing.sample_slices(level, (truth + dev)[None], fan_points)
        if inside.mean() >= slicing.MIN_OVERLAP:
            return truth + dev, tries
    raise ValueError("benchmark: no start within the protocol keeps a quarter of the fan in "
                     "the volume")


def _fan_tre(fan_points: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance (mm) between where two us2d_from_us3d put the fan pixels in us3d."""
    import numpy as np

    from calib import transforms as tf

    q = np.column_stack([fan_points, np.zeros(len(fan_points))])
    pa = tf.apply(tf.invert(a), q)
    pb = tf.apply(tf.invert(b), q)
    return float(np.mean(np.linalg.norm(pa - pb, axis=1)))


def classify_failure(cost_failed: float, cost_truth: float, from_truth_succeeds: bool,
                     cost_from_truth: float) -> str:
    """Where a failed registration's miss comes from, one of :data:`DIAGNOSES`.

    Costs are the similarity on every fan pixel at full resolution (lower is
    better): of the failed end pose, of the truth, and of where the preset
    started at the truth ends. ``similarity``: a pose outside the success
    bounds scores better than the truth's basin (the truth, or where the
    preset started there ends when that is a success), so no search can
    help; ``search``: the preset started at the truth succeeds, at a better
    cost than the failed run's, so the search never reached the truth's
    basin; ``levels``: started at the truth it fails too, at a worse cost than
    the truth's: its pyramid levels carry the pose off the truth and the finer
    ones do not bring it back.
    """
    basin = min(cost_truth, cost_from_truth) if from_truth_succeeds else cost_truth
    if cost_failed < basin or (not from_truth_succeeds and cost_from_truth < cost_truth):
        return "similarity"
    return "search" if from_truth_succeeds else "levels"


def diagnose_failure(pyramid, pair, preset: str, similarity: str, cost_failed: float,
                     seed: int, device="cpu") -> dict:
    """Register ``pair`` again from its truth with the preset's screen off; the diagnosis.

    The same search, with every level's ``global_candidates`` set to 0 (so
    the start's own line of descent is all there is), from the true pose;
    :func:`classify_failure` reads the result against the failed run's
    full-resolution cost ``cost_failed``.
    """
    from dataclasses import replace

    import numpy as np

    from fusion import mrf
    from fusion.mrf.settings import resolve_settings
    from fusion.slice_io import succeeded

    settings = resolve_settings(preset)
    unscreened = replace(settings, levels=tuple(replace(lv, global_candidates=0)
                                                for lv in settings.levels))
    res = mrf.register_slice(pyramid, pair.us2d, pair.spacing, pair.params, preset=unscreened,
                             similarity=similarity, mask=pair.fan, seed=seed, device=device)
    rot = float(np.linalg.norm(res.params[:3] - pair.params[:3]))
    trans = float(np.linalg.norm(res.params[3:] - pair.params[3:]))
    ok = bool(succeeded(rot, trans))
    return {"kind": classify_failure(cost_failed, res.similarity_before, ok,
                                     res.similarity_after),
            "cost_failed": float(cost_failed), "cost_truth": float(res.similarity_before),
            "from_truth": {"rot_after": rot, "trans_after": trans, "success": ok,
                           "similarity_after": float(res.similarity_after),
                           "seconds": float(res.seconds)}}


def _row(name: str, runs: list[dict], note: str = "") -> dict:
    import numpy as np

    from fusion.slice_io import succeeded

    def col(key):
        return np.array([r[key] for r in runs], dtype=float)

    rb, ra, tb, ta = (col(k) for k in ("rot_before", "rot_after", "trans_before", "trans_after"))
    ok = succeeded(ra, ta)
    return {
        "preset": name,
        "registrations": len(runs),
        "rotation before mean / max (rad)": f"{rb.mean():.3f} / {rb.max():.3f}",
        "rotation after mean / max (rad)": f"{ra.mean():.3f} / {ra.max():.3f}",
        "translation before mean / max (mm)": f"{tb.mean():.2f} / {tb.max():.2f}",
        "translation after mean / max (mm)": f"{ta.mean():.2f} / {ta.max():.2f}",
        "fan TRE after mean (mm)": f"{col('fan_tre_after').mean():.2f}",
        "success": f"{100 * ok.mean():.0f} %",
        "s / registration": f"{col('seconds').mean():.2f}",
        "note": note,
        "_numbers": {"rotation_before_mean": rb.mean(), "rotation_before_max": rb.max(),
                     "rotation_after_mean": ra.mean(), "rotation_after_max": ra.max(),
                     "translation_before_mean": tb.mean(), "translation_before_max": tb.max(),
                     "translation_after_mean": ta.mean(), "translation_after_max": ta.max(),
                     "fan_tre_after_mean": col("fan_tre_after").mean(),
                     "success_rate": ok.mean(), "seconds_mean": col("seconds").mean()},
    }


def run_slice_benchmark(pairs: int = 15, starts: int = 3, size: str = "paper",
                        presets=("fast", "paper"), paper_registrations: int | None = None,
                        seed: int = 0, device="cpu", similarity: str = "ssd",
                        progress=None, diagnose: bool = False
                        ) -> tuple[list[dict], dict, list[dict]]:
    """Seed 003 §V-B on the digital abdomen; returns (table rows, settings, per-run records).

    ``pairs`` pairs come from ``ceil(pairs / 3)`` phantom anatomies (three probe
    poses each); every pair gets ``starts`` starts. ``paper_registrations``
    limits the paper preset to that many registrations spread evenly over the
    run (it takes tens of minutes each on a CPU); the fast preset also runs on
    exactly those, so the speed ratio compares the same registrations.
    ``diagnose``: each failure of the fast preset is registered again from the
    truth with the screen off (:func:`diagnose_failure`), its diagnosis in
    the record and the counts in the settings.
    """
    import numpy as np

    from fusion import mrf
    from fusion.mrf.pyramid import build_pyramid
    from fusion.phantoms.slice_pairs import make_slice_pairs
    from fusion.slice_io import SUCCESS, succeeded

    if pairs < 1 or starts < 1:
        raise ValueError(f"benchmark: pairs and starts must be positive, got {pairs}, {starts}")
    for p in presets:
        if p not in mrf.PRESETS:
            raise ValueError(f"--presets: unknown preset {p!r} (have {sorted(mrf.PRESETS)})")
    say = progress or (lambda text: None)
    records: list[dict] = []
    sim_seconds = pyramid_seconds = 0.0
    n_anatomies = math.ceil(pairs / 3)
    total = pairs * starts
    if paper_registrations is None or paper_registrations >= total:
        paper_set = set(range(total))
    else:  # spread over the pairs
        paper_set = {int(round(i)) for i in np.linspace(0, total - 1, max(paper_registrations, 0))}
    index = 0
    for a in range(n_anatomies):
        t0 = time.perf_counter()
        made = make_slice_pairs(seed + 3 + a, poses=min(3, pairs - 3 * a), size=size,
                                breath_hold_s=0.5 * (a % 4), device=device)
        sim_seconds += time.perf_counter() - t0
        t0 = time.perf_counter()
        # One pyramid per distinct volume_axes, with every factor the presets need.
        by_axes: dict = {}
        for p in presets:
            by_axes.setdefault(mrf.PRESETS[p].volume_axes, set()).update(
                lv.factor for lv in mrf.PRESETS[p].levels)
        built = {axes: build_pyramid(made[0].us3d, tuple(sorted(f | {1}, reverse=True)),
                                     device, axes=axes) for axes, f in by_axes.items()}
        pyramids = {p: built[mrf.PRESETS[p].volume_axes] for p in presets}
        pyramid_seconds += time.perf_counter() - t0
        full = next(lv for lv in pyramids[presets[0]] if lv.factor == 1)
        for pair in made:
            fan_idx = np.flatnonzero(pair.fan.reshape(-1))
            cols = pair.fan.shape[1]
            v, u = np.divmod(fan_idx, cols)
            fan_points = np.column_stack([u * pair.spacing[0], v * pair.spacing[1]])
            rng = np.random.default_rng([seed, 6, pair.seed, pair.pose])
            for s in range(starts):
                init, tries = _start(rng, pair.params, full, fan_points[::7])
                rec = {"pair": index, "phantom_seed": pair.seed, "pose": pair.pose, "start": s,
                       "start_draws": tries, "truth": pair.params.tolist(),
                       "init": init.tolist()}
                for preset in presets:
                    if preset == "paper" and len(records) not in paper_set:
                        continue
                    res = mrf.register_slice(pyramids[preset], pair.us2d, pair.spacing, init,
                                             preset=preset, similarity=similarity,
                                             mask=pair.fan, seed=len(records), device=device)
                    rec[preset] = {
                        "params": res.params.tolist(),
                        "rot_before": float(np.linalg.norm(init[:3] - pair.params[:3])),
                        "trans_before": float(np.linalg.norm(init[3:] - pair.params[3:])),
                        "rot_after": float(np.linalg.norm(res.params[:3] - pair.params[:3])),
                        "trans_after": float(np.linalg.norm(res.params[3:] - pair.params[3:])),
                        "fan_tre_after": _fan_tre(fan_points, res.us2d_from_us3d,
                                                  pair.us2d_from_us3d),
                        "seconds": res.seconds, "iterations": res.iterations,
                        "slices": res.slices, "similarity_before": res.similarity_before,
                        "similarity_after": res.similarity_after}
                    r = rec[preset]
                    say(f"pair {index} start {s} {preset}: {r['rot_before']:.3f} rad "
                        f"{r['trans_before']:.1f} mm → {r['rot_after']:.4f} rad "
                        f"{r['trans_after']:.2f} mm in {r['seconds']:.2f} s")
                    if (diagnose and preset == "fast"
                            and not succeeded(r["rot_after"], r["trans_after"])):
                        r["diagnosis"] = diagnose_failure(
                            pyramids[preset], pair, preset, similarity, res.similarity_after,
                            len(records), device)
                        d = r["diagnosis"]
                        say(f"  from the truth, screen off: {d['from_truth']['rot_after']:.4f}"
                            f" rad {d['from_truth']['trans_after']:.2f} mm; cost failed "
                            f"{d['cost_failed']:.4f}, truth {d['cost_truth']:.4f}: {d['kind']}")
                records.append(rec)
            index += 1
    rows = []
    n_paper = len([r for r in records if "paper" in r])
    for preset in presets:
        runs = [r[preset] for r in records if preset in r]
        if not runs:
            continue
        note = ""
        if preset == "paper" and n_paper < len(records):
            note = f"{n_paper} of the {len(records)} registrations only (run time)"
        rows.append(_row(preset, runs, note))
    if "paper" in presets and "fast" in presets and 0 < n_paper < len(records):
        same = [r["fast"] for r in records if "paper" in r]
        rows.append(_row("fast", same, f"the paper preset's {n_paper} registrations"))
    speed = None
    both = [r for r in records if "paper" in r and "fast" in r]
    if both:
        speed = (np.mean([r["paper"]["seconds"] for r in both])
                 / np.mean([r["fast"]["seconds"] for r in both]))
    rows.append({"preset": "seed 003 (paper's figures)", "registrations": 45,
                 "rotation before mean / max (rad)": "0.526 / —",
                 "rotation after mean / max (rad)": "0.016 / —",
                 "translation before mean / max (mm)": "13.39 / —",
                 "translation after mean / max (mm)": "1.94 / —",
                 "fan TRE after mean (mm)": "—", "success": "—",
                 "s / registration": "≈120", "note": "CIRS 057A phantom, 8-core i7-9700K"})
    settings = {
        "protocol": "seed 003 §V-B: starts = truth + U(±0.6 rad) and U(±15 mm) per parameter, "
                    "redrawn while under a quarter of the fan falls in the volume",
        "pairs": pairs, "starts": starts, "size": size, "presets": list(presets),
        "paper_registrations": n_paper, "similarity": similarity, "device": str(device),
        "success": SUCCESS, "rotation_error": "Euclidean distance of (rx, ry, rz) (seed 003)",
        "translation_error": "Euclidean distance of (tx, ty, tz) (seed 003)",
        "fan_tre": "mean distance in us3d between true and registered fan pixel positions",
        "seconds": "per registration, with the 2D image's pyramid; the volume's pyramid is "
                   "built once per 3D US (before the breath-hold)",
        "speedup_paper_over_fast": speed, "simulation_seconds": sim_seconds,
        "volume_pyramid_seconds": pyramid_seconds,
    }
    if diagnose:
        kinds = [r["fast"]["diagnosis"]["kind"] for r in records
                 if "diagnosis" in r.get("fast", {})]
        settings["diagnosis"] = {"method": DIAGNOSIS_METHOD,
                                 "counts": {k: kinds.count(k) for k in DIAGNOSES}}
    return rows, settings, records


COLUMNS = ["preset", "registrations", "rotation before mean / max (rad)",
           "rotation after mean / max (rad)", "translation before mean / max (mm)",
           "translation after mean / max (mm)", "fan TRE after mean (mm)", "success",
           "s / registration", "note"]


def _bench(args: argparse.Namespace) -> int:
    import sys

    import torch

    from calib.bench.report import report

    if args.threads < 1:
        raise ValueError(f"--threads: expected a positive integer, got {args.threads}")
    if args.suite:
        from fusion.bench.slice_suite import suite_main

        return suite_main(args)
    torch.set_num_threads(args.threads)
    presets = tuple(p.strip() for p in args.presets.split(",") if p.strip())
    pairs = args.pairs if args.pairs is not None else (3 if args.quick else 15)
    starts = args.starts if args.starts is not None else (1 if args.quick else 3)
    size = args.size if args.size is not None else ("small" if args.quick else "paper")
    paper_n = args.paper_registrations
    if paper_n is None:
        paper_n = 1 if args.quick else 3
    rows, settings, records = run_slice_benchmark(
        pairs, starts, size, presets, paper_n if paper_n >= 0 else None, args.seed,
        args.device, args.similarity,
        progress=None if args.quiet else (lambda t: print(t, file=sys.stderr, flush=True)),
        diagnose=args.diagnose)
    settings["threads"] = args.threads
    numbers = [{k: v for k, v in r.items() if k != "_numbers"} | r.get("_numbers", {})
               for r in rows]
    table_rows = [{k: v for k, v in r.items() if k != "_numbers"} for r in rows]
    out = args.out
    report("slice-registration", table_rows, None, settings, COLUMNS)
    if settings["speedup_paper_over_fast"] is not None:
        print(f"\npaper preset / fast preset time on the same registrations: "
              f"{settings['speedup_paper_over_fast']:.0f}×")
    if "diagnosis" in settings:
        counts = settings["diagnosis"]["counts"]
        print(f"\nfast preset's {sum(counts.values())} failures: "
              + ", ".join(f"{counts[k]} {k}" for k in DIAGNOSES)
              + f" ({settings['diagnosis']['method']})")
    if out is not None:
        from calib.bench.report import write_benchmark_json

        target = Path(out)
        target = target / "slice-registration.json" if target.suffix != ".json" else target
        write_benchmark_json(target, "slice-registration", numbers,
                             settings | {"registrations": records})
        print(f"\nwrote {target}")
    return 0


def add_benchmarks(bench: argparse._SubParsersAction) -> None:
    """``usnav bench slice-registration``."""
    p = bench.add_parser(
        "slice-registration", help="2D US–3D US registration, seed 003 §V-B protocol",
        description="Seed 003 §V-B on the digital abdomen: 15 pairs of a 3D US (460×375×128 at "
        "0.34×0.34×0.66 mm) and a 2D US (600×500 at 0.25 mm) with independent speckle, 3 "
        "starts each within 15 mm and 0.6 rad; both presets in the same run, beside the "
        "paper's 0.526 → 0.016 rad, 13.39 → 1.94 mm, ≈120 s.")
    p.add_argument("--quick", action="store_true",
                   help="3 pairs, 1 start, the small phantom, 1 paper-preset registration "
                   "(with --suite: few frames per case, 1 start per range)")
    p.add_argument("--suite", action="store_true",
                   help="the evaluation suite: abdomen, real bone (PLUS L14), the independent "
                   "linear-probe generator at 3 geometries; a table per case beside "
                   "SimpleITK's registration framework")
    p.add_argument("--cases", help="with --suite: comma list of cases (all: abdomen,bone,"
                   "linear-seed003-f32,linear-fine-u8,linear-coarse-f32)")
    p.add_argument("--methods", help="with --suite: comma list (fast-ssd,fast-ncc,sitk; also "
                   "paper-ssd)")
    p.add_argument("--pairs", type=int, help="pairs (15; quick 3)")
    p.add_argument("--starts", type=int, help="starts per pair (3; quick 1; with --suite: "
                   "per frame and start range)")
    p.add_argument("--size", choices=("paper", "small"), help="phantom size (paper; quick small)")
    p.add_argument("--presets", default="fast,paper", help="comma list (fast,paper)")
    p.add_argument("--paper-registrations", type=int,
                   help="run the paper preset on the first N registrations only (3; quick 1; "
                   "-1 for all: hours on a CPU)")
    p.add_argument("--similarity", choices=SIMILARITIES, default="ssd")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (1)")
    p.add_argument("--device", default="cpu", help="cpu (default), cuda or auto")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--diagnose", action="store_true",
                   help="register each failure of the fast preset again from the truth with "
                   "the screen off and say whether the similarity, the search or the "
                   "pyramid's levels missed")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--out", metavar="DIR", help="folder (or .json file) for the JSON report")
    p.set_defaults(func=_bench)
