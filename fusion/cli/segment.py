"""``usnav segment vessels`` and ``usnav train vessels``: the learned vessel segmentation.

The command-line face of :mod:`fusion.unet` (seed 003 §IV-B): segment the
vessels of a CT or a 3D US with a U-Net model file (the one shipped in
``fusion/unet/models/`` unless ``--model`` names another), or train one on
the digital abdomen with seed 003's recipe
(:func:`fusion.phantoms.vessel_sets.train_phantom_model`). Outputs are
written atomically; bad input is a one-line error.
"""

from __future__ import annotations

import argparse
import sys
import time

__all__ = ["add_segment_commands", "add_train_commands"]


def add_segment_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "vessels", help="vessel mask of a CT or 3D US with the U-Net (or the vesselness filter)",
        description="Segment the liver vessels of a CT or a 3D US volume with a U-Net model "
        "(seed 003 §IV-B): sliding-window inference on the model's grid, the probability "
        "taken back to the volume's grid and thresholded. Writes a 0/1 mask on the volume's grid.")
    p.add_argument("--volume", required=True, help="CT or 3D US volume (NIfTI, NRRD, MHA, DICOM)")
    p.add_argument("--modality", required=True, choices=("ct", "us"))
    p.add_argument("--model", help="U-Net model file (.pt); default: the bundled one for the "
                   "modality")
    p.add_argument("--segmenter", choices=("unet", "vesselness"), default="unet",
                   help="unet (default) or the training-free vesselness filter")
    p.add_argument("--out", required=True, help="mask volume to write (e.g. mask.nrrd)")
    p.add_argument("--probability-out", metavar="P.nrrd",
                   help="also write the U-Net's vessel probability (float32)")
    p.add_argument("--reference-mask", help="a reference vessel mask: report Dice and "
                   "centreline recall")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_segment_vessels)


def add_train_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "vessels", help="train the vessel U-Net on the digital abdomen (seed 003's recipe)",
        description="Train a vessel U-Net on digital abdomen phantoms: CT on labelled phantom "
        "CTs; US pre-trained on US-style volumes simulated from labelled CTs, then fine-tuned on "
        "a few phantom 3D US volumes. Held-out seeds stay for usnav bench segmentation.")
    p.add_argument("--out", required=True, help="model file to write (.pt)")
    p.add_argument("--modality", choices=("ct", "us"), default="us", help="us (default) or ct")
    p.add_argument("--epochs", type=int,
                   help="epochs of CT training or of US pre-training (ct 240, us 80)")
    p.add_argument("--fine-tune-epochs", type=int,
                   help="US only: epochs of fine-tuning on phantom US (120)")
    p.add_argument("--steps-per-epoch", type=int, default=20,
                   help="optimiser steps per epoch (20)")
    p.add_argument("--batch", type=int, default=2, help="patches per step (2)")
    p.add_argument("--seed", type=int, default=0, help="seed of weights and patches (0)")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_train_vessels)


def _check_threads(threads) -> None:
    if threads is not None and threads < 1:
        raise ValueError(f"--threads: expected a positive integer, got {threads}")


def _segment_vessels(args: argparse.Namespace) -> int:
    import SimpleITK as sitk
    import torch

    from calib.io import about_flag, atomic_path, check_output
    from calib.io.images import read_image
    from fusion.unet import bundled_model, centreline_recall, load_model, vessel_probability
    from fusion.unet.infer import search_region
    from fusion.unet.model import check_volume
    from fusion.vessels import dice, load_mask, segment_ct_vessels, segment_us_vessels

    check_output(args.out, "--out")
    if args.probability_out:
        check_output(args.probability_out, "--probability-out")
    _check_threads(args.threads)
    if args.threads:
        torch.set_num_threads(args.threads)
    what = "CT" if args.modality == "ct" else "3D US"
    volume = read_image(args.volume, what)
    with about_flag("--volume"):
        check_volume(volume, f"{args.volume}")
    ref = (load_mask(args.reference_mask, volume, "reference mask")
           if args.reference_mask else None)
    prob = None
    start = time.perf_counter()
    if args.segmenter == "vesselness":
        if args.model:
            raise ValueError("--model: only with --segmenter unet")
        mask = (segment_ct_vessels if args.modality == "ct" else segment_us_vessels)(volume).mask
    else:
        if args.model:
            with about_flag("--model"):
                model = load_model(args.model)
        else:
            model = bundled_model(args.modality)
        with about_flag("--model"):
            model.check_modality(args.modality)
        prob = vessel_probability(volume, model, args.modality, args.device,
                                  progress=not args.quiet)
        mask = sitk.Cast(prob >= float(model.meta["threshold"]), sitk.sitkUInt8)
        mask.CopyInformation(volume)
        keep = search_region(volume, args.modality)  # a CT's liver
        if keep is not None:
            mask = sitk.Mask(mask, sitk.Cast(_image_like(keep, volume), sitk.sitkUInt8))
    seconds = time.perf_counter() - start
    with atomic_path(args.out) as tmp:
        sitk.WriteImage(mask, str(tmp), True)
    if prob is not None and args.probability_out:
        with atomic_path(args.probability_out) as tmp:
            sitk.WriteImage(prob, str(tmp), True)
    voxels = int(sitk.GetArrayViewFromImage(mask).astype(bool).sum())
    print(f"{args.segmenter} {what} vessel mask: {voxels} voxels, {seconds:.1f} s")
    if ref is not None:
        d = dice(mask, ref, "vessel mask", "reference mask")
        r = centreline_recall(mask, ref, "vessel mask", "reference mask")
        print(f"Dice against the reference {d:.3f}, centreline recall {r:.3f}")
    print(f"wrote {args.out}")
    return 0


def _image_like(array, like):
    import numpy as np
    import SimpleITK as sitk

    out = sitk.GetImageFromArray(np.asarray(array, dtype=np.uint8))
    out.CopyInformation(like)
    return out


def _train_vessels(args: argparse.Namespace) -> int:
    import torch

    from calib.io import check_output
    from fusion.phantoms.vessel_sets import train_phantom_model
    from fusion.unet import save_model

    check_output(args.out, "--out")
    _check_threads(args.threads)
    for flag in ("epochs", "steps_per_epoch", "batch"):
        if getattr(args, flag) is not None and getattr(args, flag) < 1:
            raise ValueError(f"--{flag.replace('_', '-')}: expected a positive integer, got "
                             f"{getattr(args, flag)}")
    if args.fine_tune_epochs is not None:
        if args.modality != "us":
            raise ValueError("--fine-tune-epochs: only with --modality us")
        if args.fine_tune_epochs < 0:
            raise ValueError(f"--fine-tune-epochs: expected 0 or more, got "
                             f"{args.fine_tune_epochs}")
    if args.threads:
        torch.set_num_threads(args.threads)

    def log(text: str) -> None:
        if not args.quiet:
            print(text, file=sys.stderr, flush=True)

    model = train_phantom_model(args.modality, epochs=args.epochs,
                                fine_tune_epochs=args.fine_tune_epochs,
                                steps_per_epoch=args.steps_per_epoch, batch=args.batch,
                                seed=args.seed, device=args.device, progress=not args.quiet,
                                log=log)
    save_model(model, args.out)
    t = model.meta["training"]
    last = t["stages"][-1]["loss_per_epoch"][-1]
    print(f"{args.modality.upper()} vessel U-Net trained in {t['seconds']:.0f} s "
          f"({', '.join(s['stage'] for s in t['stages'])}; last epoch loss {last:.3f})")
    print(f"wrote {args.out}")
    return 0
