"""``usnav bench segmentation``: the vessel U-Net beside the vesselness filter on held-out phantoms.

Issue 18's goals for seed 003's learned segmentation (§IV-B): on digital
abdomen seeds never used in training
(:data:`fusion.phantoms.vessel_sets.EVAL_SEEDS`), the U-Net's Dice and
centreline recall for CT and 3D US beside :mod:`fusion.vessels`'s
vesselness filter, measured in the same run (US Dice ≥ 0.80); its inference
time on a paper-size US volume (≤ 10 s on two cores); then the whole 3D
US–CT pipeline (:func:`fusion.vessel_registration.register_vessels`, the
robust multi-start, no initial guess) with each segmenter, scored by the
tumour-centroid TRE at several breath holds (the U-Net at least as good),
and on the partial-overlap protocol of the CPD benchmark run on volumes
(:mod:`fusion.bench.segmentation_partial`: the US cut to fields holding 30,
50 and 70 % of the CT tree, starts up to 20° / 20 mm, ``method="partial"``).

The models are the bundled ones unless ``--ct-model`` / ``--us-model`` name
others; ``--train-epochs N`` trains both from scratch first (seed 003's
recipe, :func:`fusion.phantoms.vessel_sets.train_phantom_model`) and
reports the training time.
"""

from __future__ import annotations

import argparse
import sys
import time

__all__ = ["add_benchmarks", "run_segmentation_benchmark"]

US_DICE_GOAL = 0.80
INFERENCE_GOAL_S = 10.0
COLUMNS = ("case", "segmenter", "Dice mean", "Dice min", "centreline recall",
           "seconds / volume", "TRE mm", "TRE mm max", "rotation ° mean", "success",
           "wrong flagged", "right flagged", "note")


def add_benchmarks(bench: argparse._SubParsersAction) -> None:
    p = bench.add_parser(
        "segmentation", help="vessel U-Net against the vesselness filter on held-out phantoms",
        description="Dice and centreline recall of the vessel U-Net and of the vesselness "
        "filter on held-out digital abdomen seeds (CT and 3D US, same run), the U-Net's "
        "inference time on a paper-size US volume, and the 3D US-CT pipeline's landmark TRE "
        "with each segmenter at several breath holds and on US fields that hold 30, 50 and "
        "70 percent of the CT vessel tree (starts up to 20 degrees / 20 mm off).")
    p.add_argument("--quick", action="store_true",
                   help="one held-out seed, two breath holds, no paper-size timing, the "
                   "partial-overlap rows at 50 percent from two starts")
    p.add_argument("--seeds", help="held-out phantom seeds, comma-separated (200,201,202)")
    p.add_argument("--breath-holds", default="0,0.5,1,1.5,2",
                   help="breath holds (s) of the pipeline rows; empty: skip them (0,0.5,1,1.5,2)")
    p.add_argument("--partial-starts", type=int, default=7,
                   help="starts per seed and US field of the partial-overlap pipeline rows; "
                   "0: skip them (7)")
    p.add_argument("--ct-model", help="CT model file (default: the bundled one)")
    p.add_argument("--us-model", help="US model file (default: the bundled one)")
    p.add_argument("--train-epochs", type=int,
                   help="train both models from scratch first with this many epochs")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (2)")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--out", help="JSON file or folder for the results")
    p.set_defaults(func=_run)


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _run(args: argparse.Namespace) -> int:
    from calib.bench.report import report
    from calib.io.numbers import parse_numbers

    seeds = None
    if args.seeds:
        seeds = tuple(int(s) for s in parse_numbers(args.seeds, "--seeds").tolist())
        if any(s < 0 for s in seeds):
            raise ValueError(f"--seeds: expected non-negative integers, got {args.seeds}")
    holds = tuple(parse_numbers(args.breath_holds, "--breath-holds").tolist()
                  ) if args.breath_holds.strip() else ()
    if args.quick and args.breath_holds == "0,0.5,1,1.5,2":
        holds = (0.0, 1.0)
    if args.partial_starts < 0:
        raise ValueError(f"--partial-starts: expected a non-negative integer, "
                         f"got {args.partial_starts}")
    if args.threads < 1:
        raise ValueError(f"--threads: expected a positive integer, got {args.threads}")
    if args.train_epochs is not None and args.train_epochs < 1:
        raise ValueError(f"--train-epochs: expected a positive integer, got {args.train_epochs}")
    rows, settings = run_segmentation_benchmark(
        quick=args.quick, seeds=seeds, breath_holds=holds, ct_model=args.ct_model,
        us_model=args.us_model, train_epochs=args.train_epochs, threads=args.threads,
        device=args.device, partial_starts=args.partial_starts)
    report("segmentation", rows, args.out, settings, COLUMNS)
    return 0


def _models(ct_model, us_model, train_epochs, device):
    from calib.io import about_flag
    from fusion.unet import bundled_model, load_model

    models, trained = {}, {}
    for modality, path in (("ct", ct_model), ("us", us_model)):
        flag = f"--{modality}-model"
        if train_epochs:
            from fusion.phantoms.vessel_sets import train_phantom_model

            _say(f"training the {modality.upper()} U-Net from scratch ({train_epochs} epochs)")
            models[modality] = train_phantom_model(modality, epochs=train_epochs, device=device,
                                                   log=_say)
            trained[modality] = models[modality].meta["training"]["seconds"]
            continue
        with about_flag(flag):
            models[modality] = load_model(path) if path else bundled_model(modality)
            models[modality].check_modality(modality)
    return models, trained


def _segment(image, modality: str, segmenter: str, model, device):
    from fusion.unet import segment_vessels
    from fusion.vessels import segment_ct_vessels, segment_us_vessels

    t = time.perf_counter()
    if segmenter == "unet":
        mask = segment_vessels(image, model, modality, device, progress=False).mask
    else:
        mask = (segment_ct_vessels if modality == "ct" else segment_us_vessels)(image).mask
    return mask, time.perf_counter() - t


def _segmentation_rows(seeds, models, device) -> list[dict]:
    import numpy as np

    from fusion.phantoms.abdomen import make_abdomen_case
    from fusion.unet import centreline_recall
    from fusion.vessels import dice

    scores = {}
    for seed in seeds:
        _say(f"held-out seed {seed}: phantom (US at breath hold 1 s), four segmentations")
        case = make_abdomen_case(int(seed), 1.0, "small")
        for modality, image, ref in (("ct", case.ct, case.ct_vessel_mask()),
                                     ("us", case.us3d, case.us3d_vessel_mask())):
            for segmenter in ("vesselness", "unet"):
                mask, seconds = _segment(image, modality, segmenter, models[modality], device)
                scores.setdefault((modality, segmenter), []).append(
                    (dice(mask, ref), centreline_recall(mask, ref), seconds))
    rows = []
    for (modality, segmenter), vals in scores.items():
        v = np.array(vals)
        goal = f"US Dice goal {US_DICE_GOAL}" if modality == "us" else ""
        rows.append({"case": f"{modality.upper()} held-out seeds {','.join(map(str, seeds))}",
                     "segmenter": segmenter, "Dice mean": float(v[:, 0].mean()),
                     "Dice min": float(v[:, 0].min()),
                     "centreline recall": float(v[:, 1].mean()),
                     "seconds / volume": float(v[:, 2].mean()), "note": goal})
    return rows


def _paper_timing_row(seed: int, model, device, threads: int) -> dict:
    from fusion.phantoms.abdomen import make_abdomen_case
    from fusion.unet import segment_vessels
    from fusion.vessels import dice

    _say(f"paper-size phantom seed {seed}: U-Net inference time on its 3D US")
    case = make_abdomen_case(int(seed), 1.0, "paper")
    t = time.perf_counter()
    seg = segment_vessels(case.us3d, model, "us", device, progress=False)
    seconds = time.perf_counter() - t
    d = dice(seg.mask, case.us3d_vessel_mask())
    size = "x".join(map(str, case.us3d.GetSize()))
    return {"case": f"US paper size {size}, seed {seed}", "segmenter": "unet",
            "Dice mean": d, "Dice min": d, "seconds / volume": seconds,
            "note": f"inference goal {INFERENCE_GOAL_S:g} s ({threads} torch threads)"}


def _pipeline_rows(seed: int, holds, models, device) -> list[dict]:
    from fusion.phantoms.abdomen import make_abdomen_case
    from fusion.vessel_registration import landmark_tre, register_vessels

    rows = []
    for hold in holds:
        _say(f"pipeline, seed {seed}, breath hold {hold:g} s: both segmenters, points, CPD")
        case = make_abdomen_case(int(seed), float(hold), "small")
        for segmenter in ("vesselness", "unet"):
            t = time.perf_counter()
            reg = register_vessels(case.ct, case.us3d, points=5000, seed=0, device=device,
                                   segmenter=segmenter, models=models)
            tre = landmark_tre(reg.us3d_from_ct, case.landmarks_ct, case.landmarks_us3d)
            rows.append({"case": f"pipeline seed {seed}, breath hold {hold:g} s",
                         "segmenter": segmenter, "seconds / volume": time.perf_counter() - t,
                         "TRE mm": float(tre.mean()),
                         "note": f"max {tre.max():.2f} mm; seed 003: 1.32 mm"})
    return rows


def run_segmentation_benchmark(quick: bool = False, seeds=None, breath_holds=(0.0, 1.0),
                               ct_model=None, us_model=None, train_epochs=None,
                               threads: int = 2, device="auto", partial_starts: int = 7
                               ) -> tuple[list[dict], dict]:
    """Rows of the benchmark (see the module docstring) and its settings.

    ``partial_starts``: starts per seed and field of the partial-overlap
    pipeline rows (0: none; ``quick``: two, on the 50 % field only).
    """
    import torch

    from fusion.phantoms.vessel_sets import EVAL_SEEDS

    torch.set_num_threads(int(threads))
    seeds = tuple(seeds) if seeds else (EVAL_SEEDS[:1] if quick else EVAL_SEEDS)
    models, trained = _models(ct_model, us_model, train_epochs, device)
    rows = []
    for modality, seconds in trained.items():
        rows.append({"case": f"{modality.upper()} training from scratch", "segmenter": "unet",
                     "seconds / volume": seconds,
                     "note": f"{train_epochs} epochs; goal: both in 30 min"})
    rows += _segmentation_rows(seeds, models, device)
    if not quick:
        rows.append(_paper_timing_row(seeds[0], models["us"], device, threads))
    if breath_holds:
        rows += _pipeline_rows(seeds[0], breath_holds, models, device)
    partial_runs = []
    if partial_starts:
        from fusion.bench.segmentation_partial import OVERLAPS, partial_pipeline_rows

        more, partial_runs = partial_pipeline_rows(
            seeds, _segment, models, device, overlaps=(0.5,) if quick else OVERLAPS,
            starts=min(partial_starts, 2) if quick else partial_starts)
        rows += more
    settings = {
        "held_out_seeds": list(seeds), "breath_holds_s": list(breath_holds),
        "phantom_size": "small (paper size for the timing row)", "threads": threads,
        "device": device,
        "models": {m: {"source": v.source, "training": v.meta.get("training", {})}
                   for m, v in models.items()},
        "segmentation rows": "US at breath hold 1 s; Dice and centreline recall (skeleton of "
                             "the truth inside the mask) against the phantom's vessel labels",
        "pipeline rows": "register_vessels (5000 points, robust multi-start, no init) with "
                         "each segmenter's masks; TRE = mean tumour-centroid distance",
        "partial-overlap rows": "fusion.bench.segmentation_partial: the held-out seeds' 3D US "
                                "(breath hold 1 s) cut to a box holding 30/50/70 % of the CT "
                                "vessel surface points, both volumes segmented by each "
                                "segmenter, register_vessels(method='partial', 2500 points) "
                                "from starts up to 20 degrees / 20 mm; TRE over the tumours "
                                "in the field; wrong = > 3 degrees or > 3 mm",
        "partial-overlap runs": partial_runs,
    }
    return rows, settings
