"""Sliding-window vessel segmentation with a trained U-Net, and the centreline recall metric.

:func:`segment_vessels` resamples a CT or 3D US volume to the model's grid
and intensity window, runs MONAI's ``sliding_window_inference`` (Gaussian
blending of overlapping patches, a tqdm bar), takes the vessel probability
back to the input grid and thresholds it; in a CT only inside the liver (:func:`search_region`).
The result is a
:class:`fusion.vessels.VesselSegmentation`, so the vessel registration takes
it as it takes the vesselness filter's.

:func:`centreline_recall` scores how much of the vessel tree a mask finds
independently of the vessels' widths (Dice is dominated by the wide ones):
the fraction of the reference mask's skeleton (scikit-image's 3D
``skeletonize``, T.-C. Lee et al., CVGIP 56(6), 1994) inside the mask.
"""

from __future__ import annotations

import time

import numpy as np
import SimpleITK as sitk
import torch

from fusion.unet.model import VesselUNet, check_volume, select_device
from fusion.unet.train import normalise, resample_to_spacing
from fusion.vessels import VesselSegmentation, check_same_geometry

__all__ = ["vessel_probability", "search_region", "segment_vessels", "centreline_recall"]


def vessel_probability(image: sitk.Image, model: VesselUNet, modality: str, device="auto",
                       progress: bool = True, overlap: float = 0.25,
                       threads: int | None = None) -> sitk.Image:
    """Vessel probability (float32, 0..1) on the input's grid."""
    from monai.inferers import sliding_window_inference

    model.check_modality(modality)
    img = check_volume(image, f"{modality.upper()} volume")
    meta = model.meta
    low = float(meta["intensity_window"][0])
    small = resample_to_spacing(img, meta["spacing_mm"], default=low)
    arr = normalise(sitk.GetArrayViewFromImage(small), meta["intensity_window"])
    dev = select_device(device)
    net = model.network.to(dev)
    net.eval()
    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(int(threads))
    try:
        with torch.inference_mode():
            x = torch.from_numpy(arr[None, None]).to(dev)
            logits = sliding_window_inference(x, tuple(meta["patch"]), 2, net, overlap=overlap,
                                              mode="gaussian", padding_mode="replicate",
                                              progress=progress)
            prob = torch.sigmoid(logits)[0, 0].float().cpu().numpy()
    finally:
        if threads:
            torch.set_num_threads(before)
    out = sitk.GetImageFromArray(prob)
    out.CopyInformation(small)
    if out.GetSize() != img.GetSize() or not np.allclose(out.GetSpacing(), img.GetSpacing()):
        out = sitk.Resample(out, img, sitk.Transform(), sitk.sitkLinear, 0.0, sitk.sitkFloat32)
    return out


def search_region(image: sitk.Image, modality: str, region="auto") -> np.ndarray | None:
    """Where vessels are kept (z, y, x bool), or None for everywhere.

    ``region="auto"``: in a CT the liver (:func:`fusion.vessels.ct_liver_mask`,
    as the vesselness pipeline does: seed 003 registers the intrahepatic
    vessels, and bright tubes elsewhere, rib edges above all, are not
    them); in a US the whole volume. ``None``: everywhere; an image: that mask.
    """
    if region is None:
        return None
    if isinstance(region, str):
        if region != "auto":
            raise ValueError(f"region: expected 'auto', None or a mask image, got {region!r}")
        if modality != "ct":
            return None
        from fusion.vessels import ct_liver_mask

        region = ct_liver_mask(image)
    check_same_geometry(image, region, f"{modality.upper()} volume", "region mask")
    return sitk.GetArrayViewFromImage(region) > 0


def segment_vessels(image: sitk.Image, model: VesselUNet, modality: str, device="auto",
                    progress: bool = True, threads: int | None = None,
                    region="auto") -> VesselSegmentation:
    """Vessel mask (uint8) on the input's grid: the probability above the model's threshold,
    inside :func:`search_region`."""
    start = time.perf_counter()
    prob = vessel_probability(image, model, modality, device, progress, threads=threads)
    threshold = float(model.meta.get("threshold", 0.5))
    keep = search_region(image, modality, region)
    mask_arr = (sitk.GetArrayViewFromImage(prob) >= threshold).astype(np.uint8)
    if keep is not None:
        mask_arr &= keep
    mask = sitk.GetImageFromArray(mask_arr)
    mask.CopyInformation(image)
    region = sitk.GetImageFromArray(np.ones_like(mask_arr) if keep is None
                                    else keep.astype(np.uint8))
    region.CopyInformation(image)
    _, components = _label_count(mask_arr)
    return VesselSegmentation(mask, region, threshold, components, time.perf_counter() - start,
                              {"segmenter": "unet", "model": model.source, "modality": modality,
                               "spacing_mm": model.meta["spacing_mm"]})


def _label_count(arr: np.ndarray):
    from scipy import ndimage

    return ndimage.label(arr)


def centreline_recall(mask: sitk.Image, reference: sitk.Image, name: str = "mask",
                      reference_name: str = "reference") -> float:
    """Fraction of the reference's centreline (3D skeleton) voxels inside ``mask`` (1 if none)."""
    from skimage.morphology import skeletonize

    check_same_geometry(mask, reference, name, reference_name)
    ref = sitk.GetArrayViewFromImage(reference) > 0
    skeleton = skeletonize(ref) > 0
    n = int(skeleton.sum())
    if n == 0:
        return 1.0
    return float(np.count_nonzero(skeleton & (sitk.GetArrayViewFromImage(mask) > 0))) / n
