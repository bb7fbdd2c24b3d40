"""``usnav register vessels`` and ``usnav register points``: 3D US – CT through the vessels.

The command-line face of seed 003's vessel-based 3D US – CT registration
(§IV-B): register a CT to a 3D US through their vessels
(:mod:`fusion.vessel_registration`), or register two point files with rigid
CPD (:mod:`fusion.cpd`). Results are JSON (and ITK transform files that 3D
Slicer loads), written atomically; bad input is a one-line error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fusion.choices import PARTIAL_ENGINES

__all__ = ["add_register_commands"]


METHODS = ("partial", "torch", "pycpd")
METHOD_HELP = ("partial (default): rigid CPD for partly overlapping sets: from the "
               "start, sigma from 10 mm down to 0.85 x the fixed points' spacing, and a "
               "confidence check from 4 perturbed starts; torch: plain rigid CPD (sigma from "
               "the mean pair distance); pycpd: the reference")

CHECKS_HELP = ("--method partial: check runs from perturbed starts (10 degrees / 10 mm) for "
               "the confidence (4; 0: none)")
ENGINE_HELP = ("--method partial: its EM engine. auto (default): sparse on the CPU, dense on a "
               "GPU; sparse: the CPU k-d tree E-step (truncated to the pairs within a few "
               "sigma, scipy); dense: the torch engine, exact E-step on all the pairs, on "
               "--device (also on the CPU). Only with --method partial: the others have none")


def add_register_commands(sub: argparse._SubParsersAction) -> None:
    v = sub.add_parser(
        "vessels", help="3D US to CT by their vessels (segmentation, surface points, rigid CPD)",
        description="Register a CT to a 3D US through the liver vessels (seed 003 §IV-B): "
        "segment them (or take masks), take evenly spread surface points, align with rigid "
        "CPD; writes us3d_from_ct.")
    v.add_argument("--ct", required=True, help="CT volume (NIfTI, NRRD, MHA, DICOM folder)")
    v.add_argument("--us3d", required=True, help="3D US volume")
    v.add_argument("--ct-mask", help="CT vessel mask on the CT grid (instead of segmenting)")
    v.add_argument("--us-mask", help="US vessel mask on the US grid (instead of segmenting)")
    v.add_argument("--ct-liver-mask", help="CT liver mask to search for vessels in")
    v.add_argument("--segmenter", choices=("vesselness", "unet"), default="vesselness",
                   help="vessel segmentation without a mask: vesselness filter (default) or U-Net")
    v.add_argument("--ct-model", help="--segmenter unet: CT model file (default: bundled)")
    v.add_argument("--us-model", help="--segmenter unet: US model file (default: bundled)")
    v.add_argument("--points", type=int, default=5000, help="points per surface (5000)")
    v.add_argument("--w", type=float, default=0.1, help="CPD outlier weight (0.1)")
    v.add_argument("--method", choices=METHODS, default="partial", help=METHOD_HELP)
    v.add_argument("--checks", type=int, default=4, help=CHECKS_HELP)
    v.add_argument("--engine", choices=PARTIAL_ENGINES, default="auto", help=ENGINE_HELP)
    v.add_argument("--init", help="start transform us3d_from_ct (.json, .tfm, .txt). Without "
                   "it the robust multi-start runs: 48 rotations with the centroids of the two "
                   "point sets aligned, which is wrong for sets that overlap only partly (the "
                   "output says so); give a start for those")
    v.add_argument("--ct-reference-mask", help="a reference CT vessel mask: report Dice")
    v.add_argument("--us-reference-mask", help="a reference US vessel mask: report Dice")
    v.add_argument("--ct-landmarks", help="CT landmarks (.mrk.json or point file) to score TRE")
    v.add_argument("--us-landmarks", help="the same landmarks in the US")
    v.add_argument("--device", default="auto", help="auto, cpu or cuda")
    v.add_argument("--seed", type=int, default=0, help="seed of the point thinning (0)")
    v.add_argument("--out", default="us3d_from_ct.json", help="result JSON (us3d_from_ct.json)")
    v.add_argument("--transform-out", metavar="T.tfm", help="also write an ITK transform file")
    v.add_argument("--points-out", metavar="DIR", help="also write the two point sets (.xyz)")
    v.set_defaults(func=_register_vessels)

    p = sub.add_parser(
        "points", help="rigid CPD between two point files",
        description="Rigid (or similarity) Coherent Point Drift of --moving onto --fixed. Point "
        "files: whitespace or comma separated x y z text, CSV, Slicer .mrk.json, VTK/PLY/STL.")
    p.add_argument("--fixed", required=True, help="fixed (target) points")
    p.add_argument("--moving", required=True, help="moving points, mapped onto the fixed ones")
    p.add_argument("--method", choices=METHODS, default="partial", help=METHOD_HELP)
    p.add_argument("--checks", type=int, default=4, help=CHECKS_HELP)
    p.add_argument("--engine", choices=PARTIAL_ENGINES, default="auto", help=ENGINE_HELP)
    p.add_argument("--scale", action="store_true", help="also estimate an isotropic scale")
    p.add_argument("--w", type=float, default=0.1, help="outlier weight in [0, 1) (0.1)")
    p.add_argument("--init", help="start transform fixed_from_moving (.json, .tfm, .txt)")
    p.add_argument("--starts", default="auto", choices=("auto", "centroid", "axes", "robust"),
                   help="start search when there is no --init (auto: --init if given, else "
                   "robust). centroid: the centroids aligned, no rotation; axes: plus the 4 "
                   "principal-axes alignments; robust: plus 24 cube rotations in that frame "
                   "and 23 of the identity (48 starts, compared on 400-point subsets). All "
                   "align the centroids, which is wrong for sets that overlap only partly (the "
                   "output says so): give --init for those")
    p.add_argument("--max-iterations", type=int, default=200)
    p.add_argument("--tolerance", type=float, default=1e-8,
                   help="stop when the log-likelihood changes by less than this, relatively")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--seed", type=int, default=0, help="seed of the random subsets (0)")
    p.add_argument("--out", default="result.json", help="result JSON (result.json)")
    p.add_argument("--transform-out", metavar="T.tfm", help="also write an ITK transform file")
    p.add_argument("--moved-out", metavar="FILE", help="also write the moved points")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_register_points)


def _read_volume(path: str, what: str):
    from calib.io.images import read_image

    return read_image(path, what)


def _write_json(path: str | Path, doc: dict) -> Path:
    from calib.io import atomic_write

    path = Path(path)
    text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    with atomic_write(path) as f:
        f.write(text)
    return path


def _check_outputs(args: argparse.Namespace, files: tuple[str, ...], folders=()) -> None:
    """Refuse unusable output names (``files``, ``folders``: flags) before any work is done."""
    from calib.io import check_output

    for flag in files + tuple(folders):
        path = getattr(args, flag.lstrip("-").replace("-", "_"))
        if path:
            check_output(path, flag, folder=flag in folders)


def _check_engine(args: argparse.Namespace) -> None:
    """``--engine`` other than auto only with ``--method partial``: the others have none."""
    if args.engine != "auto" and args.method != "partial":
        raise ValueError(f"--engine {args.engine}: only with --method partial; --method "
                         f"{args.method} has no engines")


def _engine_used(args: argparse.Namespace) -> str | None:
    """The engine ``register_partial`` ran for ``--engine`` on ``--device`` (None: not partial)."""
    from fusion.cpd.partial import resolve_engine

    return resolve_engine(args.engine, args.device) if args.method == "partial" else None


def _progress(quiet: bool):
    if quiet:
        return None

    def show(p):
        if p.iteration % 10 == 0:
            print(f"  {p.stage}: iteration {p.iteration}, sigma2 {p.sigma2:.4g} mm², "
                  f"change {p.relative_change:.2e}", file=sys.stderr, flush=True)

    return show


def _register_vessels(args: argparse.Namespace) -> int:
    from calib.io import about_flag, read_transform, write_itk_transform, write_transforms_json
    from calib.io.json_text import jsonable
    from fusion.pointsets import read_points, write_points
    from fusion.vessel_registration import landmark_tre, register_vessels
    from fusion.vessels import dice, load_mask

    _check_outputs(args, ("--out", "--transform-out"), ("--points-out",))
    _check_engine(args)
    ct = _read_volume(args.ct, "CT")
    us = _read_volume(args.us3d, "3D US")
    ct_mask = load_mask(args.ct_mask, ct, "CT vessel mask") if args.ct_mask else None
    us_mask = load_mask(args.us_mask, us, "US vessel mask") if args.us_mask else None
    liver = load_mask(args.ct_liver_mask, ct, "CT liver mask") if args.ct_liver_mask else None
    if (args.ct_landmarks is None) != (args.us_landmarks is None):
        raise ValueError("--ct-landmarks and --us-landmarks: give both or neither")
    refs = {"ct": load_mask(args.ct_reference_mask, ct, "CT reference mask")
            if args.ct_reference_mask else None,
            "us": load_mask(args.us_reference_mask, us, "US reference mask")
            if args.us_reference_mask else None}
    init = None
    if args.init:
        with about_flag("--init"):
            init = read_transform(args.init)
    if args.points < 3:
        raise ValueError(f"--points: need at least 3 points per surface, got {args.points}")
    if args.checks < 0:
        raise ValueError(f"--checks: expected a non-negative integer, got {args.checks}")
    models = _unet_models(args)
    from calib.progress import heartbeat

    with heartbeat("register vessels"):  # segmentation, surface points and CPD: a line every 5 s
        reg = register_vessels(ct, us, ct_mask, us_mask, points=args.points, w=args.w,
                               method=args.method, init=init, seed=args.seed,
                               device=args.device, ct_liver_mask=liver,
                               segmenter=args.segmenter, models=models, engine=args.engine,
                               **({"checks": args.checks} if args.method == "partial" else {}))
    summary = reg.summary()
    summary["cpd"]["engine"] = _engine_used(args)
    summary["ct"] = str(args.ct)
    summary["us3d"] = str(args.us3d)
    for key, mask in (("ct", reg.ct_mask), ("us", reg.us_mask)):
        if refs[key] is not None:
            summary[f"{key}_dice"] = dice(mask, refs[key], f"{key.upper()} vessel mask",
                                          f"{key.upper()} reference mask")
            print(f"{key.upper()} vessel mask Dice against the reference: "
                  f"{summary[f'{key}_dice']:.3f}")
    if args.ct_landmarks:
        tre = landmark_tre(reg.us3d_from_ct, read_points(args.ct_landmarks),
                           read_points(args.us_landmarks))
        summary["landmark_tre_mm"] = {"mean": float(tre.mean()), "max": float(tre.max()),
                                      "each": tre.tolist()}
    write_transforms_json(args.out, {"us3d_from_ct": reg.us3d_from_ct}, jsonable(summary))
    if args.transform_out:
        write_itk_transform(args.transform_out, reg.us3d_from_ct, rigid=True)
    if args.points_out:
        folder = Path(args.points_out)
        folder.mkdir(parents=True, exist_ok=True)
        write_points(folder / "ct_vessel_points.xyz", reg.ct_points)
        write_points(folder / "us_vessel_points.xyz", reg.us_points)
    c = reg.cpd
    print(f"us3d_from_ct from {len(reg.ct_points)} CT and {len(reg.us_points)} US vessel points: "
          f"{c.iterations} iterations, sigma2 {c.sigma2:.3g} mm², start {c.start}, "
          f"{sum(reg.seconds.values()):.1f} s")
    _say_confidence(c, init is None)
    if "landmark_tre_mm" in summary:
        t = summary["landmark_tre_mm"]
        print(f"landmark TRE mean {t['mean']:.2f} mm, max {t['max']:.2f} mm")
    print(f"wrote {args.out}")
    return 0


def _unet_models(args: argparse.Namespace) -> dict:
    """The U-Net models that ``--ct-model`` / ``--us-model`` name, checked before any work."""
    from calib.io import about_flag

    models = {}
    for modality in ("ct", "us"):
        path = getattr(args, f"{modality}_model")
        if path and args.segmenter != "unet":
            raise ValueError(f"--{modality}-model: only with --segmenter unet")
        if path:
            from fusion.unet import load_model

            with about_flag(f"--{modality}-model"):
                models[modality] = load_model(path)
                models[modality].check_modality(modality)
    return models


def _say_confidence(result, no_start: bool) -> None:
    """The confidence line (method partial) and the warning about centroid-aligned starts."""
    conf = result.confidence
    if no_start:
        print("note: no start given: the multi-start aligned the centroids of the two point "
              "sets, which is wrong for sets that overlap only partly (give --init)",
              file=sys.stderr)
    if conf is None:
        return
    if conf["trustworthy"]:
        print(f"confidence: trustworthy (check runs agree within {conf['check_spread_deg']:.1f}° "
              f"/ {conf['check_spread_mm']:.1f} mm, {conf['inlier_fraction']:.0%} of the moving "
              f"points on the fixed surface)")
    else:
        print("confidence: DOUBTFUL: " + "; ".join(conf["reasons"]))


def _register_points(args: argparse.Namespace) -> int:
    from calib.io import about_flag, read_transform, write_itk_transform
    from calib.io.json_text import jsonable
    from calib.transforms import apply
    from fusion.cpd import rigid_cpd
    from fusion.pointsets import read_points, write_points

    _check_outputs(args, ("--out", "--transform-out", "--moved-out"))
    _check_engine(args)
    with about_flag("--fixed"):
        fixed = read_points(args.fixed)
    with about_flag("--moving"):
        moving = read_points(args.moving)
    init = None
    if args.init:
        with about_flag("--init"):
            init = read_transform(args.init)
    if args.method == "partial":
        if args.scale:
            raise ValueError("--scale: not with --method partial (rigid); use --method torch")
        from fusion.cpd.partial import register_partial

        result = register_partial(fixed, moving, init, w=args.w, starts=args.starts,
                                  checks=args.checks, engine=args.engine,
                                  max_iterations=args.max_iterations, tolerance=args.tolerance,
                                  device=args.device, seed=args.seed,
                                  callback=_progress(args.quiet))
    else:
        result = rigid_cpd(fixed, moving, scale=args.scale, w=args.w, method=args.method,
                           init=init, starts=args.starts, max_iterations=args.max_iterations,
                           tolerance=args.tolerance, device=args.device, seed=args.seed,
                           callback=_progress(args.quiet))
    doc = result.to_dict()
    doc["engine"] = _engine_used(args)
    doc["fixed"] = str(args.fixed)
    doc["moving"] = str(args.moving)
    doc["transforms"] = {"fixed_from_moving": {"matrix": result.fixed_from_moving.tolist(),
                                               "units": "mm"}}
    _write_json(args.out, jsonable(doc))
    if args.transform_out:
        write_itk_transform(args.transform_out, result.fixed_from_moving,
                            rigid=not args.scale)
    if args.moved_out:
        write_points(args.moved_out, apply(result.fixed_from_moving, moving))
    engine = f" ({doc['engine']} engine)" if doc["engine"] else ""
    print(f"fixed_from_moving by {result.method} CPD{engine}: {result.iterations} iterations, "
          f"sigma2 {result.sigma2:.4g} mm², scale {result.scale:.6g}, start {result.start}, "
          f"{result.seconds:.2f} s{'' if result.converged else ' (not converged)'}")
    _say_confidence(result, init is None)
    print(f"wrote {args.out}")
    return 0
