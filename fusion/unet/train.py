"""Patch-based training of the vessel U-Net (seed 003 §IV-B: U-Nets trained on labelled volumes).

Volumes are resampled to the model's grid and intensity window
(:func:`prepare_volume`); each step draws a batch of patches, half of them
centred on a vessel voxel (vessels fill well under 1 % of a CT, so uniform
patches alone would teach "no vessel"), the rest anywhere; patches are
flipped along the lateral and elevation axes (never along the beam, whose
attenuation has a direction) and given a random gain and offset (:data:`JITTER`,
small for CT, whose numbers are calibrated). The loss is
MONAI's ``DiceCELoss`` on the one sigmoid channel. The patch sampler is a few
lines of numpy rather than MONAI's dictionary transforms so that one seeded
generator fixes every draw: the same seed gives the same weights.

:func:`train_model` both trains from scratch and fine-tunes (pass a trained
model; seed 003 pre-trains its US network on US-style images simulated from
labelled CT, then fine-tunes it on a few real US volumes).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk
import torch

from fusion.unet.model import VesselUNet, check_volume, select_device

__all__ = ["TrainingVolume", "prepare_volume", "resample_to_spacing", "normalise",
           "train_model", "JITTER"]

# Random gain and offset of a patch's 0..1 intensities: US gain differs between machines and
# settings; CT numbers are calibrated (HU), so a CT patch is only nudged (±2 %, ±10 HU).
JITTER = {"ct": (0.02, 0.02), "us": (0.15, 0.08)}


@dataclass
class TrainingVolume:
    """A training pair on the model's grid: intensities in 0..1, a 0/1 vessel mask (z, y, x)."""

    image: np.ndarray
    mask: np.ndarray
    name: str = ""


def resample_to_spacing(image: sitk.Image, spacing, interpolator=sitk.sitkLinear,
                        default: float = 0.0) -> sitk.Image:
    """``image`` on a grid of ``spacing`` (x, y, z mm) covering the same extent, same origin."""
    spacing = [float(s) for s in spacing]
    old = np.array(image.GetSpacing())
    if np.allclose(old, spacing, rtol=1e-3):
        return image
    size = [max(int(round((n - 1) * s / t)) + 1, 1)
            for n, s, t in zip(image.GetSize(), old, spacing, strict=True)]
    return sitk.Resample(image, size, sitk.Transform(), interpolator, image.GetOrigin(), spacing,
                         image.GetDirection(), float(default), image.GetPixelID())


def normalise(array: np.ndarray, window) -> np.ndarray:
    """Intensities clipped to ``window`` (low, high) and mapped to 0..1 (float32)."""
    lo, hi = float(window[0]), float(window[1])
    out = (np.asarray(array, dtype=np.float32) - lo) / (hi - lo)
    return np.clip(out, 0.0, 1.0, out=out)


def prepare_volume(image: sitk.Image, mask: sitk.Image, meta: dict,
                   name: str = "volume") -> TrainingVolume:
    """A labelled volume on the model's grid (``meta["spacing_mm"]``) and intensity window."""
    img = check_volume(image, name)
    if tuple(mask.GetSize()) != tuple(image.GetSize()):
        raise ValueError(f"{name}: mask size {mask.GetSize()} differs from the volume's "
                         f"{image.GetSize()}")
    m = sitk.Cast(mask > 0, sitk.sitkFloat32)
    m.CopyInformation(image)
    low = float(meta["intensity_window"][0])
    arr = sitk.GetArrayFromImage(resample_to_spacing(img, meta["spacing_mm"], default=low))
    lab = sitk.GetArrayFromImage(resample_to_spacing(m, meta["spacing_mm"])) >= 0.5
    arr = normalise(arr, meta["intensity_window"])
    patch = meta["patch"]
    pad = [(0, max(p - n, 0)) for p, n in zip(patch, arr.shape, strict=True)]
    if any(p[1] for p in pad):
        arr = np.pad(arr, pad)
        lab = np.pad(lab, pad)
    return TrainingVolume(arr, lab.astype(np.uint8), name)


def _patch(vol: TrainingVolume, fg: np.ndarray, patch, rng: np.random.Generator,
           positive: bool, jitter=(0.15, 0.08)) -> tuple[np.ndarray, np.ndarray]:
    shape = np.array(vol.image.shape)
    p = np.array(patch)
    if positive and len(fg):
        centre = np.array(np.unravel_index(fg[rng.integers(len(fg))], vol.image.shape))
        start = np.clip(centre - p // 2 + rng.integers(-(p // 4), p // 4 + 1), 0, shape - p)
    else:
        start = np.array([rng.integers(0, n - q + 1) for n, q in zip(shape, p, strict=True)])
    sl = tuple(slice(int(a), int(a + q)) for a, q in zip(start, p, strict=True))
    x, y = vol.image[sl], vol.mask[sl]
    for axis in (0, 2):  # elevation and lateral; never the beam (axis 1)
        if rng.random() < 0.5:
            x, y = np.flip(x, axis), np.flip(y, axis)
    gain, offset = jitter
    x = x * np.float32(rng.uniform(1 - gain, 1 + gain)) + np.float32(rng.uniform(-offset, offset))
    return np.ascontiguousarray(x, dtype=np.float32), np.ascontiguousarray(y, dtype=np.float32)


def train_model(model: VesselUNet, volumes: list[TrainingVolume], epochs: int,
                steps_per_epoch: int = 20, batch: int = 2, lr: float = 2e-3,
                positive_fraction: float = 0.5, seed: int = 0, device="auto",
                progress: bool = True, stage: str = "train", jitter=None) -> dict:
    """Train ``model`` in place on random patches of ``volumes``; returns the training record.

    An epoch is ``steps_per_epoch`` Adam steps of ``batch`` patches; the
    learning rate falls by cosine annealing to a tenth over all epochs. The
    same ``seed``, volumes and settings give the same weights on the CPU.
    ``jitter`` (gain, offset) bounds the random intensity change of each
    patch; default :data:`JITTER` of the model's modality.
    """
    from monai.losses import DiceCELoss
    from tqdm import tqdm

    if not volumes:
        raise ValueError("training: no volumes given")
    for name, v in (("epochs", epochs), ("steps_per_epoch", steps_per_epoch), ("batch", batch)):
        if not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"{name}: expected a positive integer, got {v!r}")
    dev = select_device(device)
    jitter = JITTER[model.modality] if jitter is None else tuple(float(j) for j in jitter)
    patch = tuple(model.meta["patch"])
    for v in volumes:
        if v.image.ndim != 3 or any(n < q for n, q in zip(v.image.shape, patch, strict=True)):
            raise ValueError(f"{v.name or 'volume'}: shape {v.image.shape} is smaller than the "
                             f"patch {patch}; use prepare_volume")
    fgs = [np.flatnonzero(v.mask) for v in volumes]
    rng = np.random.default_rng(seed)
    net = model.network.to(dev)
    net.train()
    loss_fn = DiceCELoss(sigmoid=True, batch=True)
    total = epochs * steps_per_epoch
    start = time.perf_counter()
    losses = []
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        opt = torch.optim.Adam(net.parameters(), lr=lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total, eta_min=lr / 10)
        bar = tqdm(total=total, desc=f"{stage} ({model.modality})", unit="step",
                   disable=not progress, leave=False)
        for _ in range(epochs):
            epoch_loss = 0.0
            for _ in range(steps_per_epoch):
                xs, ys = [], []
                for _ in range(batch):
                    k = int(rng.integers(len(volumes)))
                    x, y = _patch(volumes[k], fgs[k], patch, rng,
                                  rng.random() < positive_fraction, jitter)
                    xs.append(x)
                    ys.append(y)
                x = torch.from_numpy(np.stack(xs)[:, None]).to(dev)
                y = torch.from_numpy(np.stack(ys)[:, None]).to(dev)
                opt.zero_grad(set_to_none=True)
                loss = loss_fn(net(x), y)
                loss.backward()
                opt.step()
                sched.step()
                epoch_loss += float(loss.detach())
                bar.update(1)
                bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
            losses.append(epoch_loss / steps_per_epoch)
        bar.close()
    net.eval()
    record = {"stage": stage, "epochs": int(epochs), "steps_per_epoch": int(steps_per_epoch),
              "batch": int(batch), "lr": float(lr), "seed": int(seed), "device": str(dev),
              "jitter": list(jitter),
              "volumes": [v.name for v in volumes], "loss_per_epoch": losses,
              "seconds": time.perf_counter() - start}
    model.meta.setdefault("training", {}).setdefault("stages", []).append(record)
    return record
