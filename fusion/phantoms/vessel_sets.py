"""Vessel-segmentation training and evaluation sets from the digital abdomen, and seed 003's recipe.

Seed 003 (§IV-B, its reference [29]) trains the CT U-Net on labelled CT and
the US U-Net in two stages: pre-training on a *transition set* of US-style
images simulated from labelled CT, then fine-tuning on a few real US
volumes. On the digital abdomen (:mod:`fusion.phantoms.abdomen`):

- **CT set**: the phantom CTs of :data:`CT_SEEDS` with their vessel labels
  (every seed is another liver, vessel tree, tumours and probe pose);
- **transition set**: :func:`us_style_from_ct` takes a box of a CT's *label*
  volume under the anterior abdominal wall, resamples it (nearest label) to
  the US voxel grid and runs the abdomen's B-mode model on it (speckle,
  specular echoes, attenuation, log compression) with the beam going
  posterior: US-style images whose truth is the CT's vessel labels, the
  staircase of the CT's coarser voxels included;
- **fine-tuning set**: the phantom's own 3D US of :data:`US_SEEDS` (other
  anatomies than the CT set's), at several breath holds;
- **held-out** :data:`EVAL_SEEDS`: used only by ``usnav bench segmentation``.

:func:`train_phantom_model` runs the recipe; ``usnav train vessels`` is its
command.
"""

from __future__ import annotations

import time

import numpy as np
import SimpleITK as sitk

from fusion.phantoms.abdomen import VESSEL_LABELS, make_abdomen_case
from fusion.phantoms.abdomen.anatomy import LABELS
from fusion.phantoms.abdomen.grids import SIZES, _Grid
from fusion.phantoms.abdomen.us import _simulate_us
from fusion.unet import (
    TrainingVolume,
    VesselUNet,
    default_meta,
    new_model,
    prepare_volume,
    train_model,
)

__all__ = ["CT_SEEDS", "US_SEEDS", "EVAL_SEEDS", "EPOCHS", "us_style_from_ct",
           "train_phantom_model"]

CT_SEEDS = (100, 101, 102, 103, 104, 105)
US_SEEDS = (110, 111, 112)
US_BREATH_HOLDS = (0.0, 1.0, 2.0)
EVAL_SEEDS = (200, 201, 202)
TRANSITION_PER_CT = 2
# Epochs of 20 steps: CT training, or US pre-training; then US fine-tuning. The CT model's
# held-out Dice rose with training (0.81 at 40 epochs, 0.89 at 120, 0.92 at 240); the US
# model's from 0.80 (40 + 60) to 0.83 (80 + 120). About 7 and 6 minutes on one core.
EPOCHS = {"ct": 240, "us": 80}
FINE_TUNE_EPOCHS = 120


def us_style_from_ct(case, rng: np.random.Generator, size: str = "small"
                     ) -> tuple[sitk.Image, sitk.Image]:
    """A US-style B-mode (uint8) and its vessel mask, simulated from ``case``'s CT labels.

    The box has the US grid of ``size``; it is centred laterally and in
    elevation near the liver's centroid (± 20 / 15 mm at random) and starts 2
    mm above the skin, the beam along the CT's +y (posterior).
    """
    params = SIZES[size]
    shape, spacing = params["us_shape"], params["us_spacing"]
    labels = case.ct_labels
    arr = sitk.GetArrayViewFromImage(labels)
    kk, _, ii = np.nonzero(np.isin(arr, (LABELS["liver"], *VESSEL_LABELS)))
    ci, ck = int(np.mean(ii)), int(np.mean(kk))
    column = np.nonzero(arr[ck, :, ci])[0]
    sp, org = np.array(labels.GetSpacing()), np.array(labels.GetOrigin())
    skin_y = org[1] + sp[1] * (column[0] if len(column) else 0)
    extent = (np.array(shape) - 1) * np.array(spacing)
    centre_x = org[0] + sp[0] * ci + rng.uniform(-20.0, 20.0)
    centre_z = org[2] + sp[2] * ck + rng.uniform(-15.0, 15.0)
    origin = (centre_x - extent[0] / 2, skin_y - 2.0, centre_z - extent[2] / 2)
    box = sitk.Resample(labels, [int(s) for s in shape], sitk.Transform(),
                        sitk.sitkNearestNeighbor, origin, [float(s) for s in spacing],
                        labels.GetDirection(), 0, labels.GetPixelID())
    lab = sitk.GetArrayFromImage(box)
    texture = rng.standard_normal(lab.shape).astype(np.float32)
    from scipy import ndimage

    ndimage.gaussian_filter(texture, 4.0, output=texture)
    texture *= np.float32(0.06 / max(float(texture.std()), 1e-6))
    bmode, _ = _simulate_us(lab, _Grid(tuple(shape), tuple(spacing), origin), None, rng, texture)
    img = sitk.GetImageFromArray(bmode)
    img.CopyInformation(box)
    mask = sitk.GetImageFromArray(np.isin(lab, VESSEL_LABELS).astype(np.uint8))
    mask.CopyInformation(box)
    return img, mask


def _say(log, text: str) -> None:
    if log is not None:
        log(text)


def train_phantom_model(modality: str, epochs: int | None = None,
                        fine_tune_epochs: int | None = None,
                        steps_per_epoch: int = 20, batch: int = 2, channels=(8, 16, 32, 64),
                        patch=(48, 48, 48), size: str = "small", seed: int = 0, device="auto",
                        progress: bool = True, log=print, ct_seeds=CT_SEEDS,
                        us_seeds=US_SEEDS, lr: float = 3e-3) -> VesselUNet:
    """Seed 003's recipe on the digital abdomen: a CT model, or a pre-trained, fine-tuned US one.

    ``epochs``: CT training, or US pre-training on the transition set
    (default :data:`EPOCHS` of the modality); ``fine_tune_epochs`` (US
    only; default :data:`FINE_TUNE_EPOCHS`) on the phantom US of
    ``us_seeds`` at a third of the learning rate.
    """
    start = time.perf_counter()
    meta = default_meta(modality, channels=channels, patch=patch)
    epochs = EPOCHS[modality] if epochs is None else epochs
    model = new_model(meta, seed)
    rng = np.random.default_rng([int(seed), 3])
    cases = []
    for s in ct_seeds:
        _say(log, f"phantom seed {s}: simulating the CT")
        cases.append(make_abdomen_case(int(s), 0.0, size))
    if modality == "ct":
        volumes = [prepare_volume(c.ct, c.ct_vessel_mask(), meta, f"ct seed {c.seed}")
                   for c in cases]
        train_model(model, volumes, epochs, steps_per_epoch, batch, lr, seed=seed, device=device,
                    progress=progress, stage="train on phantom CT")
    else:
        transition: list[TrainingVolume] = []
        for c in cases:
            for j in range(TRANSITION_PER_CT):
                img, mask = us_style_from_ct(c, rng, size)
                transition.append(prepare_volume(img, mask, meta,
                                                 f"US-style from ct seed {c.seed} #{j}"))
        train_model(model, transition, epochs, steps_per_epoch, batch, lr, seed=seed,
                    device=device, progress=progress, stage="pre-train on CT-simulated US")
        fine = []
        for s, hold in zip(us_seeds, US_BREATH_HOLDS * len(us_seeds), strict=False):
            _say(log, f"phantom seed {s}: simulating the 3D US at breath hold {hold:g} s")
            c = make_abdomen_case(int(s), hold, size)
            fine.append(prepare_volume(c.us3d, c.us3d_vessel_mask(), meta,
                                       f"us seed {s} hold {hold:g}"))
        ft = FINE_TUNE_EPOCHS if fine_tune_epochs is None else fine_tune_epochs
        if ft > 0:
            train_model(model, fine, ft, steps_per_epoch, batch, lr / 3, seed=seed + 1,
                        device=device, progress=progress, stage="fine-tune on phantom US")
    model.meta["training"].update({
        "recipe": "seed 003 §IV-B on the digital abdomen (fusion.phantoms.vessel_sets)",
        "phantom_size": size, "ct_seeds": list(map(int, ct_seeds)),
        "us_seeds": list(map(int, us_seeds)) if modality == "us" else [],
        "held_out_seeds": list(EVAL_SEEDS), "seed": int(seed),
        "seconds": time.perf_counter() - start,
    })
    return model
