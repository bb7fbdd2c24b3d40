"""``usnav bench femur``: the femur job on the paper-size phantom, stage by stage, and baselines.

On the digital femur phantom (seed 002's acquisition: 297 slices of
720 × 576 pixels, 0.6061 mm apart; ``--quick``: 40 slices) it measures, in
one run:

- the whole job: seconds per stage, and the error of the rebuilt upper
  surface against the true bone mesh (mean, 95th percentile, max; coverage
  of the visible surface within 1 mm), with the NCC alignment, without it,
  and with the true probe poses (the bound the alignment aims at);
- denoising on sample slices at the job's working resolution: our MAP–TV
  Rayleigh denoiser against scikit-image's Chambolle TV and OpenCV's
  bilateral filter (PSNR and SSIM against the noise-free slice, ms/slice);
- segmentation on the same denoised slices, each method carried slice to
  slice from the same start: our eq. 4–5 contour against scikit-image's
  morphological Chan–Vese and geodesic active contour, scored by the Dice
  overlap with the true bone region (the bone surface and the shadowed bone
  below it), the distance of the region's top to the true surface, and the
  surface row that the same echo-ridge step finds in each region (mm), with
  seconds per slice beside seed 002's 23.9 s (300 iterations on a 720 × 576
  image); our contour is also timed on full-resolution slices.

``--real``: the real L14 bone sweep beside the phantoms, see
:mod:`fusion.bench.femur_real`.
"""

from __future__ import annotations

import argparse
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

__all__ = ["run_femur_benchmark", "add_benchmarks", "PAPER_SEGMENTATION_S"]

PAPER_SEGMENTATION_S = 23.9094  # seed 002 §IV: one slice, 300 iterations, Core 2 Duo 2.27 GHz


def _reduced_truth_rows(case, k: int, f: int, cols: int) -> np.ndarray:
    tr = case.true_surface_rows(k)
    if f == 1:
        return tr[:cols]
    return (tr[: cols * f].reshape(cols, f).mean(axis=1) - (f - 1) / 2.0) / f


def _region_scores(masks, truth_rows, pix_mm) -> dict:
    """Dice of each region against the true bone region (at and below the true surface row
    in the columns with bone), and the mean distance of the region's top to that row."""
    import numpy as np

    dice, top = [], []
    for m, t in zip(masks, truth_rows, strict=True):
        rows = np.arange(m.shape[0])[:, None]
        true = np.isfinite(t)[None, :] & (rows >= np.nan_to_num(t, nan=np.inf)[None, :])
        inter = np.count_nonzero(m & true)
        dice.append(2 * inter / max(np.count_nonzero(m) + np.count_nonzero(true), 1))
        has = m.any(axis=0) & np.isfinite(t)
        top.append(np.abs(np.argmax(m, axis=0)[has] - t[has]))
    top = np.concatenate(top) * pix_mm
    return {"dice": float(np.mean(dice)),
            "region_top_mm": float(top.mean()) if top.size else float("nan")}


def _row_error_mm(ridges, truth_rows, pix_mm) -> dict:
    import numpy as np

    errs = []
    for r, t in zip(ridges, truth_rows, strict=True):
        ok = np.isfinite(r) & np.isfinite(t)
        errs.append(np.abs(r[ok] - t[ok]))
    e = np.concatenate(errs) * pix_mm if errs else np.zeros(0)
    found = sum(int(np.isfinite(r).sum()) for r in ridges)
    true_cols = sum(int(np.isfinite(t).sum()) for t in truth_rows)
    if e.size == 0:
        return {"mean_mm": float("nan"), "p95_mm": float("nan"), "columns": 0.0}
    return {"mean_mm": float(e.mean()), "p95_mm": float(np.percentile(e, 95)),
            "columns": found / max(true_cols, 1)}


def run_femur_benchmark(quick: bool = False, seed: int = 2, out=None) -> list[dict]:
    import numpy as np

    from calib.bench.report import report
    from calib.io import TrackedSequence
    from fusion.phantoms.femur import make_femur_case
    from fusion.reconstruction import denoising as dn
    from fusion.reconstruction import segmentation as sg
    from fusion.reconstruction.alignment import align_sweep
    from fusion.reconstruction.pipeline import (
        FemurSettings,
        reconstruct_femur,
        settings_with,
        surface_errors,
    )

    n_slices = 40 if quick else 297
    t = time.perf_counter()
    case = make_femur_case(seed=seed, size="paper", n_slices=n_slices, keep_clean=True)
    t_phantom = time.perf_counter() - t
    truth = case.surface_mesh()
    visible = case.visible_surface_points()
    rows: list[dict] = []

    # -- the whole job -----------------------------------------------------------------------
    settings = FemurSettings()
    variants = [("ours (NCC alignment)", case.sequence, settings),
                ("ours, no alignment", case.sequence, settings_with(settings, align=False)),
                ("ours, true poses (bound)",
                 TrackedSequence(frames=case.sequence.frames,
                                 transforms={"ProbeToTrackerTransform": case.leg_from_probe}),
                 settings_with(settings, align=False))]
    for name, seq, st in variants:
        res = reconstruct_femur(seq, case.probe_from_image, "Tracker", st)
        err = surface_errors(res.upper, truth, visible)
        row = {"stage": "job", "method": name, "slices": res.frames_used,
               "mean_mm": err["mean"], "p95_mm": err["p95"], "max_mm": err["max"],
               "coverage_1mm": err.get("coverage_1mm", float("nan")),
               "total_s": res.timings["total"]}
        for k in ("denoise", "align", "segment", "compound", "mesh"):
            row[f"{k}_s"] = res.timings[k]
        rows.append(row)
        if name.startswith("ours (NCC"):
            job = res

    f = job.reduce
    frames = dn.multilook(case.sequence.frames, f)
    clean = dn.multilook(case.clean, f)
    pix_mm = case.pixel_mm * f
    cols = frames.shape[2]

    # -- denoising on sample slices ------------------------------------------------------------
    sample = np.linspace(0, n_slices - 1, 3 if quick else 10).round().astype(int)
    methods = {
        "MAP-TV Rayleigh (ours, warm start)": "warm",
        "MAP-TV Rayleigh (ours, cold start)": "cold",
        "TV Chambolle (scikit-image)": lambda y: dn.tv_baseline(y, 0.1),
        "bilateral (OpenCV)": lambda y: dn.bilateral_baseline(y, 9, 80.0, 3.0),
    }
    for name, fn in methods.items():
        ps, ss, ts, its = [], [], [], []
        for k in sample:
            y = frames[k]
            if isinstance(fn, str):
                den = dn.RayleighTVDenoiser(alpha=settings.alpha, tol=settings.denoise_tol,
                                            warm_start=fn == "warm")
                if k > 0:      # the previous slice first, as in the job
                    den(frames[k - 1])
                t = time.perf_counter()
                res = den(y)
                ts.append(time.perf_counter() - t)
                est = res.image
                its.append(res.iterations)
            else:
                t = time.perf_counter()
                est = fn(y)
                ts.append(time.perf_counter() - t)
            ps.append(dn.psnr(est, clean[k]))
            ss.append(dn.ssim(est, clean[k]))
        rows.append({"stage": "denoise", "method": name, "slices": len(sample),
                     "psnr_db": float(np.mean(ps)), "ssim": float(np.mean(ss)),
                     "ms_per_slice": 1000 * float(np.mean(ts)),
                     "iterations": float(np.mean(its)) if its else float("nan")})
    raw_ps = [dn.psnr(frames[k], clean[k]) for k in sample]
    rows.append({"stage": "denoise", "method": "none (raw slice)", "slices": len(sample),
                 "psnr_db": float(np.mean(raw_ps)),
                 "ssim": float(np.mean([dn.ssim(frames[k], clean[k]) for k in sample]))})

    # -- segmentation, carried slice to slice ---------------------------------------------------
    seg_n = min(n_slices, 20 if quick else 60)
    denoised = dn.RayleighTVDenoiser(alpha=settings.alpha, tol=settings.denoise_tol) \
        .denoise_stack(frames[:seg_n])
    shifts = align_sweep(denoised, max(2, int(np.ceil(settings.max_shift_mm / pix_mm))),
                         settings.trend_slices).consecutive_px
    truth_rows = [_reduced_truth_rows(case, k, f, cols) for k in range(seg_n)]
    start = sg.initial_region(denoised[0])
    t = time.perf_counter()
    masks, its = sg.segment_stack(denoised, start, shifts, settings.contour)
    ours_s = (time.perf_counter() - t) / seg_n
    ridges = [sg.echo_ridge(denoised[k], masks[k]) for k in range(seg_n)]
    rows.append({"stage": "segment", "method": "eq. 4-5 contour (ours)", "slices": seg_n,
                 **_row_error_mm(ridges, truth_rows, pix_mm),
                 **_region_scores(masks, truth_rows, pix_mm), "s_per_slice": ours_s,
                 "iterations": float(np.mean(its)), "paper_s_per_slice": PAPER_SEGMENTATION_S})
    for name, fn, n_it in (("morphological Chan-Vese (scikit-image)", sg.chan_vese_baseline, 30),
                           ("morphological GAC (scikit-image)", sg.gac_baseline, 30)):
        region = start.copy()
        ridges, regions = [], []
        t = time.perf_counter()
        for k in range(seg_n):
            region = fn(denoised[k], region, n_it if k else 3 * n_it)
            regions.append(region)
            ridges.append(sg.echo_ridge(denoised[k], region))
        rows.append({"stage": "segment", "method": name, "slices": seg_n,
                     **_row_error_mm(ridges, truth_rows, pix_mm),
                     **_region_scores(regions, truth_rows, pix_mm),
                     "s_per_slice": (time.perf_counter() - t) / seg_n,
                     "iterations": float(n_it), "paper_s_per_slice": PAPER_SEGMENTATION_S})
    # our contour on full-resolution slices (720 × 576), from the reduced result upscaled
    full = dn.RayleighTVDenoiser(alpha=settings.alpha, tol=settings.denoise_tol)
    fk = [0, 1] if quick else [0, 1, 2]
    t = time.perf_counter()
    full_den = np.stack([full(case.sequence.frames[k].astype(np.float32)).image for k in fk])
    t_den_full = (time.perf_counter() - t) / len(fk)
    t = time.perf_counter()
    fmasks, fits = sg.segment_stack(full_den, None, None, sg.ContourSettings(
        carry_margin=4.0, roi_margin=24.0, eps=1.5))
    t_seg_full = (time.perf_counter() - t) / len(fk)
    full_truth = [case.true_surface_rows(k) for k in fk]
    err_full = _row_error_mm([sg.echo_ridge(full_den[i], fmasks[i]) for i in range(len(fk))],
                             full_truth, case.pixel_mm)
    rows.append({"stage": "segment", "method": "eq. 4-5 contour (ours), full 720×576",
                 "slices": len(fk), **err_full,
                 **_region_scores(list(fmasks), full_truth, case.pixel_mm),
                 "s_per_slice": t_seg_full,
                 "iterations": float(np.mean(fits)), "paper_s_per_slice": PAPER_SEGMENTATION_S})
    rows.append({"stage": "denoise", "method": "MAP-TV Rayleigh (ours), full 720×576",
                 "slices": len(fk), "ms_per_slice": 1000 * t_den_full,
                 "iterations": float(np.mean(full.iterations))})

    settings_doc = {"quick": quick, "seed": seed, "slices": n_slices, "image": [720, 576],
                    "slice_spacing_mm": 0.6061, "reduce": f, "working_pixel_mm": pix_mm,
                    "phantom_seconds": t_phantom,
                    "paper_segmentation_s_per_slice": PAPER_SEGMENTATION_S}
    job_cols = ["stage", "method", "slices", "mean_mm", "p95_mm", "max_mm", "coverage_1mm",
                "total_s", "denoise_s", "align_s", "segment_s", "compound_s", "mesh_s"]
    report("femur", [r for r in rows if r["stage"] == "job"], None, settings_doc, job_cols)
    print()
    report("femur-denoise", [r for r in rows if r["stage"] == "denoise"], None, settings_doc,
           ["method", "slices", "psnr_db", "ssim", "ms_per_slice", "iterations"])
    print()
    report("femur-segment", [r for r in rows if r["stage"] == "segment"], None, settings_doc,
           ["method", "slices", "dice", "region_top_mm", "mean_mm", "p95_mm", "columns",
            "s_per_slice", "iterations", "paper_s_per_slice"])
    if out is not None:
        from pathlib import Path

        from calib.bench.report import write_benchmark_json

        out = Path(out)
        target = out / "femur.json" if out.suffix != ".json" else out
        write_benchmark_json(target, "femur", rows, settings_doc)
        print(f"\nwrote {target}")
    return rows


def _bench(args: argparse.Namespace) -> int:
    if args.real:
        from fusion.bench.femur_real import run_real_benchmark

        run_real_benchmark(quick=args.quick, seed=args.seed, data=args.data, out=args.out)
        return 0
    run_femur_benchmark(quick=args.quick, seed=args.seed, out=args.out)
    return 0


def add_benchmarks(bench: argparse._SubParsersAction) -> None:
    """Register ``usnav bench femur``."""
    p = bench.add_parser("femur", help="femur job on the 297-slice phantom: stage times, "
                         "surface error, denoising and segmentation baselines",
                         description="Seed 002's femur reconstruction on the digital phantom: "
                         "per-stage seconds, upper-surface error against the true mesh, and the "
                         "denoising/segmentation steps against scikit-image and OpenCV.")
    p.add_argument("--quick", action="store_true", help="40 slices instead of 297 (a minute)")
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--out", metavar="DIR", help="folder (or .json file) for the JSON report")
    p.add_argument("--real", action="store_true",
                   help="the real L14 bone sweep (no true mesh: mesh against each frame's echo "
                   "ridge, split-half surfaces) beside the digital and fascia phantoms")
    p.add_argument("--data", metavar="DIR", help="folder holding plus-bone-l14/ (default "
                   "../shared/data)")
    p.set_defaults(func=_bench)
