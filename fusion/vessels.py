"""Intrahepatic vessel masks from CT and 3D ultrasound, and their agreement (Dice).

Seed 003 (§IV-B, Fig. 6) segments the liver vessels in the CT and in the 3D
US with U-Nets and registers points on their surfaces. Any mask will do for
that registration, so this module offers a classical, training-free
segmentation and accepts masks made elsewhere (:func:`load_mask`):

- **CT** (contrast-enhanced, vessels bright): a multiscale Hessian
  vesselness — Frangi et al., "Multiscale vessel enhancement filtering",
  MICCAI 1998, doi:10.1007/BFb0056195, generalised by L. Antiga,
  hdl.handle.net/1926/576, as SimpleITK's ``ObjectnessMeasure`` — on the
  σ²-normalised smoothed image (T. Lindeberg, IJCV 30(2), 1998) gives seeds;
  the mask is every connected region above a contrast threshold (halfway
  between the liver parenchyma and the enhanced vessels, so the boundary
  sits at half contrast) inside the liver that holds a seed.
- **3D US** (lumens anechoic, vessels dark in speckle): the same with
  ``brightObject=False`` on the speckle-smoothed image divided by the local
  tissue echo (a normalised convolution, H. Knutsson, C.-F. Westin, CVPR
  1993), restricted to the imaged tissue (coupling gel, acoustic shadows and
  dark regions wider than a vessel excluded); seeds must be anechoic as well
  as tubular, so hypoechoic tumours do not pass.

The hysteresis (tubular seeds, then the threshold region around them) keeps
the accurate boundary of a threshold while rejecting dark or bright blobs
(tumours, shadows, noise) that are not tubes. SimpleITK's filter is used
rather than scikit-image's ``frangi``/``sato`` because it is several times
faster on volumes of millions of voxels and honours anisotropic spacing.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from calib.io import FileFormatError

__all__ = [
    "VesselSegmentation",
    "check_same_geometry",
    "check_scalar_volume",
    "dice",
    "load_mask",
    "vesselness",
    "ct_liver_mask",
    "segment_ct_vessels",
    "us_tissue_mask",
    "segment_us_vessels",
]


@dataclass
class VesselSegmentation:
    """A vessel mask (uint8, on the input image's grid) and how it was made."""

    mask: sitk.Image
    region: sitk.Image
    threshold: float
    components: int
    seconds: float
    settings: dict = field(default_factory=dict)

    @property
    def voxels(self) -> int:
        return int(np.count_nonzero(sitk.GetArrayViewFromImage(self.mask)))


def _geometry(img: sitk.Image) -> tuple:
    return (img.GetSize(), np.round(img.GetSpacing(), 6).tolist(),
            np.round(img.GetOrigin(), 4).tolist(), np.round(img.GetDirection(), 6).tolist())


def check_same_geometry(a: sitk.Image, b: sitk.Image, name_a: str = "image",
                        name_b: str = "mask") -> None:
    """Raise a ValueError naming both inputs unless they share size, spacing, origin, direction."""
    ga, gb = _geometry(a), _geometry(b)
    labels = ("size", "spacing", "origin", "direction")
    for label, va, vb in zip(labels, ga, gb, strict=True):
        if tuple(np.ravel(va)) != tuple(np.ravel(vb)):
            raise ValueError(f"{name_b}: geometry does not match {name_a} ({label} {list(vb)} "
                             f"vs {list(va)}); resample it onto the image grid first")


def _binary(mask: sitk.Image, name: str) -> np.ndarray:
    if mask.GetDimension() != 3 or mask.GetNumberOfComponentsPerPixel() != 1:
        raise ValueError(f"{name}: expected a 3D scalar mask, got {mask.GetDimension()}D with "
                         f"{mask.GetNumberOfComponentsPerPixel()} components")
    arr = sitk.GetArrayViewFromImage(mask)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return arr > 0


def dice(a: sitk.Image, b: sitk.Image, name_a: str = "mask", name_b: str = "reference") -> float:
    """Dice overlap ``2|A∩B| / (|A| + |B|)`` of two masks on the same grid (1 when both empty)."""
    check_same_geometry(a, b, name_a, name_b)
    x, y = _binary(a, name_a), _binary(b, name_b)
    total = int(x.sum()) + int(y.sum())
    return 1.0 if total == 0 else 2.0 * float(np.count_nonzero(x & y)) / total


def load_mask(path, reference: sitk.Image | None = None, name: str = "mask") -> sitk.Image:
    """Read a mask volume (any SimpleITK format), binarise it (> 0), check it against ``reference``.

    Raises a ValueError if the file is unreadable, the mask is empty or its
    geometry differs from the reference image's.
    """
    try:
        img = sitk.ReadImage(str(path))
    except RuntimeError as exc:
        raise FileFormatError(path, f"cannot read as an image ({str(exc).splitlines()[0]})"
                              ) from None
    arr = _binary(img, f"{name} {path}")
    if not arr.any():
        raise ValueError(f"{name} {path}: has no foreground voxels (no vessels)")
    if reference is not None:
        check_same_geometry(reference, img, "the image", f"{name} {path}")
    out = sitk.GetImageFromArray(arr.astype(np.uint8))
    out.CopyInformation(img)
    return out


def check_scalar_volume(image, name: str) -> sitk.Image:
    """``image`` as float32 if it is a finite 3D scalar volume of at least 3 voxels a side,
    else a one-line ValueError naming ``name``."""
    if not isinstance(image, sitk.Image):
        raise ValueError(f"{name}: expected a SimpleITK image, got {type(image).__name__}")
    if image.GetDimension() != 3 or image.GetNumberOfComponentsPerPixel() != 1:
        raise ValueError(f"{name}: expected a 3D scalar volume, got {image.GetDimension()}D "
                         f"with {image.GetNumberOfComponentsPerPixel()} components")
    if min(image.GetSize()) < 3:
        raise ValueError(f"{name}: volume of size {image.GetSize()} is too small")
    out = sitk.Cast(image, sitk.sitkFloat32)
    if not np.all(np.isfinite(sitk.GetArrayViewFromImage(out))):
        raise ValueError(f"{name}: contains NaN or infinite voxels")
    return out


def _region_image(arr: np.ndarray, like: sitk.Image) -> sitk.Image:
    img = sitk.GetImageFromArray(arr.astype(np.uint8))
    img.CopyInformation(like)
    return img


def vesselness(image: sitk.Image, sigmas_mm=(1.0, 2.0, 3.5), bright: bool = True,
               alpha: float = 0.5, beta: float = 0.5, gamma: float | None = None) -> np.ndarray:
    """Multiscale Frangi vesselness (max over scales) of a volume; returns a (z, y, x) array.

    The smoothed image is multiplied by σ² so the Hessian is scale-normalised.
    ``gamma`` (Frangi's structure-strength constant) defaults to a tenth of
    the image's robust intensity range (0.5th to 99.5th percentile).
    """
    img = check_scalar_volume(image, "image")
    sigmas = [float(s) for s in np.atleast_1d(sigmas_mm)]
    if not sigmas or min(sigmas) <= 0:
        raise ValueError(f"sigmas_mm: expected positive scales in mm, got {sigmas}")
    if gamma is None:
        arr = sitk.GetArrayViewFromImage(img)
        lo, hi = np.percentile(arr, [0.5, 99.5])
        gamma = max(0.1 * float(hi - lo), 1e-6)
    out = None
    for s in sigmas:
        smoothed = sitk.SmoothingRecursiveGaussian(img, s) * (s * s)
        f = sitk.ObjectnessMeasureImageFilter()
        f.SetObjectDimension(1)
        f.SetBrightObject(bool(bright))
        f.SetAlpha(alpha)
        f.SetBeta(beta)
        f.SetGamma(gamma)
        v = sitk.GetArrayFromImage(f.Execute(smoothed))
        out = v if out is None else np.maximum(out, v)
    return out


def _hysteresis(candidate: np.ndarray, seeds: np.ndarray,
                min_voxels: int) -> tuple[np.ndarray, int]:
    """Connected regions of ``candidate`` (26-connected) that contain a seed voxel."""
    lab, n = ndimage.label(candidate, structure=np.ones((3, 3, 3), bool))
    if n == 0:
        return np.zeros_like(candidate), 0
    hit = np.zeros(n + 1, bool)
    hit[np.unique(lab[seeds & candidate])] = True
    hit[0] = False
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    hit &= sizes >= min_voxels
    return hit[lab], int(hit.sum())


def _robust_max(values: np.ndarray) -> float:
    """99th percentile: a few very strong responses (a rib, an artefact) do not set the scale."""
    return max(float(np.percentile(values, 99.0)), 1e-12) if values.size else 1e-12


def _voxel_mm3(img: sitk.Image) -> float:
    return float(np.prod(img.GetSpacing()))


def _crop_box(region: np.ndarray, pad: int = 3):
    idx = np.nonzero(region.any(axis=(1, 2)))[0], np.nonzero(region.any(axis=(0, 2)))[0], \
        np.nonzero(region.any(axis=(0, 1)))[0]
    return tuple(slice(max(int(i[0]) - pad, 0), int(i[-1]) + pad + 1) for i in idx)


def _crop_image(img: sitk.Image, box) -> sitk.Image:
    kz, jy, ix = box
    return img[ix.start:ix.stop, jy.start:jy.stop, kz.start:kz.stop]


def _morphology(mask: np.ndarray, like: sitk.Image, operation: str, mm: float) -> np.ndarray:
    """Binary erode/dilate/open/close by a ball of ``mm`` (SimpleITK, multithreaded)."""
    radius = [max(int(round(mm / s)), 1) for s in like.GetSpacing()]
    img = _region_image(mask, like)
    ops = {"erode": sitk.BinaryErode, "dilate": sitk.BinaryDilate,
           "open": sitk.BinaryMorphologicalOpening, "close": sitk.BinaryMorphologicalClosing}
    out = ops[operation](img, radius, sitk.sitkBall, 0, 1) if operation in ("erode", "dilate") \
        else ops[operation](img, radius, sitk.sitkBall, 1)
    return sitk.GetArrayFromImage(out) > 0


def _largest_component(mask: np.ndarray) -> np.ndarray:
    lab, n = ndimage.label(mask)
    if n == 0:
        return mask
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab == int(np.argmax(sizes))


def ct_liver_mask(ct: sitk.Image, low_hu: float = 80.0, high_hu: float = 400.0,
                  smooth_mm: float = 2.0, work_spacing_mm: float = 3.0) -> sitk.Image:
    """Automatic liver region of a portal-venous CT: the largest enhancing soft-tissue body.

    On a grid of about ``work_spacing_mm``: smoothed HU in ``[low_hu,
    high_hu]`` opened by a 3 mm ball (so a rib's rim touching the liver does
    not join), the largest component, a 3 mm closing, holes (tumours,
    vessels) filled, bone (above ``high_hu``, dilated 3 mm) taken out; then
    back on the CT grid. Good enough to restrict the vesselness to the liver
    on the phantom; pass a real liver mask for patient data.
    """
    img = check_scalar_volume(ct, "ct")
    factor = [int(f) for f in np.maximum(np.round(work_spacing_mm / np.array(img.GetSpacing())),
                                         1)]
    small = sitk.BinShrink(img, factor) if any(f > 1 for f in factor) else img
    smooth = sitk.SmoothingRecursiveGaussian(small, smooth_mm)
    arr = sitk.GetArrayFromImage(smooth)
    band = _morphology((arr >= low_hu) & (arr <= high_hu), smooth, "open", 3.0)
    if not band.any():
        raise ValueError(f"ct: no voxels between {low_hu} and {high_hu} HU after smoothing; "
                         "is it a contrast-enhanced CT in Hounsfield units?")
    liver = _morphology(_largest_component(band), smooth, "close", 3.0)
    liver = ndimage.binary_fill_holes(liver)
    liver &= ~_morphology(arr > high_hu, smooth, "dilate", 3.0)
    coarse = _region_image(liver, smooth)
    full = sitk.Resample(coarse, img, sitk.Transform(), sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
    return full


def _region_from(mask: sitk.Image | None, image: sitk.Image, name: str) -> np.ndarray | None:
    if mask is None:
        return None
    check_same_geometry(image, mask, "the image", name)
    region = _binary(mask, name)
    if not region.any():
        raise ValueError(f"{name}: is empty (no voxels to search for vessels)")
    return region


def segment_ct_vessels(ct: sitk.Image, liver_mask: sitk.Image | None = None,
                       contrast_hu: float | None = None, sigmas_mm=(1.0, 2.0, 3.5),
                       seed_vesselness: float = 0.15, min_volume_mm3: float = 15.0,
                       work_spacing_mm: float = 1.5) -> VesselSegmentation:
    """Contrast-enhanced vessels inside the liver of a CT (HU); see the module docstring.

    ``contrast_hu`` defaults to halfway between the liver's median HU and its
    99.5th percentile (the enhanced vessels).
    """
    start = time.perf_counter()
    img = check_scalar_volume(ct, "ct")
    region = _region_from(liver_mask, img, "liver mask")
    if region is None:
        region = _binary(ct_liver_mask(img), "liver mask")
    box = _crop_box(region)
    sub = _crop_image(img, box)
    reg = region[box]
    arr = sitk.GetArrayFromImage(sitk.SmoothingRecursiveGaussian(sub, 0.5 * min(sub.GetSpacing())))
    inside = arr[reg]
    liver_hu = float(np.median(inside))
    if contrast_hu is None:
        # Enhanced vessels: clearly above the parenchyma's noise, below bone.
        noise = 1.4826 * float(np.median(np.abs(inside - liver_hu)))
        bright = inside[(inside > liver_hu + 4.0 * noise) & (inside < 400.0)]
        if bright.size == 0:
            raise ValueError(f"ct: nothing inside the liver is brighter than the parenchyma "
                             f"({liver_hu:.0f} HU) by 4 noise SD (no enhanced vessels)")
        contrast_hu = 0.5 * (liver_hu + float(np.median(bright)))
    if not np.isfinite(contrast_hu):
        raise ValueError(f"contrast_hu: must be a finite HU value, got {contrast_hu}")
    candidate = reg & (arr > contrast_hu)
    if not candidate.any():
        raise ValueError(f"ct: no voxels inside the liver above {contrast_hu:.0f} HU "
                         "(no enhanced vessels found)")
    v = _vesselness_on_grid(sub, sigmas_mm, True, 0.25 * (contrast_hu - liver_hu),
                            work_spacing_mm)
    seeds = candidate & (v > seed_vesselness * _robust_max(v[candidate]))
    min_vox = max(int(min_volume_mm3 / _voxel_mm3(img)), 1)
    vessels, n = _hysteresis(candidate, seeds, min_vox)
    if n == 0:
        raise ValueError("ct: no tubular structures found inside the liver (no vessels)")
    full = np.zeros(region.shape, bool)
    full[box] = vessels
    return VesselSegmentation(_region_image(full, ct), _region_image(region, ct),
                              float(contrast_hu), n, time.perf_counter() - start,
                              {"liver_hu": liver_hu, "sigmas_mm": list(sigmas_mm),
                               "seed_vesselness": seed_vesselness})


def us_tissue_mask(us: sitk.Image, beam_axis: int = 1, smooth_mm: float = 2.0,
                   fraction: float = 0.5, erode_mm: float = 1.5, gel_margin_mm: float = 3.0,
                   max_vessel_radius_mm: float = 9.0, work_spacing_mm: float = 1.5
                   ) -> sitk.Image:
    """Where a 3D US volume images tissue: below the coupling gel, outside acoustic shadows.

    Beams run along image axis ``beam_axis`` (0 x, 1 y, 2 z; index 0 at the
    probe). On the speckle-smoothed echo (on a grid of about
    ``work_spacing_mm``), a voxel is tissue when

    - it lies below the first voxel of its beam that echoes (above
      ``fraction`` of the median echo), and more than ``gel_margin_mm`` from
      any voxel that does not: it is below the coupling gel;
    - the mean echo of the rest of its beam is above that level: it is not in
      a shadow, which darkens everything behind a bone;
    - it is not in a dark region wider than a vessel (one holding a ball of
      radius ``max_vessel_radius_mm``): shadows' and attenuated corners;

    then back on the image grid, eroded by ``erode_mm``. A vessel lumen is
    dark, but the beam goes on echoing below it and it is narrow, so vessels
    stay inside the mask.
    """
    img = check_scalar_volume(us, "us3d")
    if beam_axis not in (0, 1, 2):
        raise ValueError(f"beam_axis: expected 0, 1 or 2, got {beam_axis!r}")
    factor = [int(f) for f in np.maximum(np.round(work_spacing_mm / np.array(img.GetSpacing())),
                                         1)]
    small = sitk.BinShrink(img, factor) if any(f > 1 for f in factor) else img
    small = sitk.SmoothingRecursiveGaussian(small, smooth_mm)
    sm = sitk.GetArrayFromImage(small)
    axis = 2 - beam_axis  # numpy arrays are (z, y, x)
    nonzero = sm[sm > 1e-3]
    if nonzero.size == 0:
        raise ValueError("us3d: the volume is blank (all zero)")
    level = fraction * float(np.median(nonzero))
    echoing = sm > level
    below_gel = np.maximum.accumulate(echoing, axis=axis)
    sampling = np.array(small.GetSpacing())[::-1]
    if gel_margin_mm > 0 and not below_gel.all():
        # Keep clear of the gel in every direction: where the skin is steep, the
        # smoothed skin echo reaches sideways over the gel.
        below_gel = ndimage.distance_transform_edt(below_gel, sampling=sampling) > gel_margin_mm
    rest = np.flip(np.cumsum(np.flip(sm, axis), axis=axis, dtype=np.float64), axis)
    count = np.flip(np.cumsum(np.ones_like(np.flip(sm, axis)), axis=axis), axis)
    tissue = below_gel & (rest / count > level)
    dark = ~echoing
    cores = ndimage.distance_transform_edt(dark, sampling=sampling) > max_vessel_radius_mm
    if cores.any():
        wide = ndimage.distance_transform_edt(~cores, sampling=sampling) <= max_vessel_radius_mm
        tissue &= ~(wide & dark)
    if not tissue.any():
        raise ValueError("us3d: no imaged tissue found (all dark)")
    coarse = _region_image(tissue, small)
    tissue = sitk.GetArrayFromImage(sitk.Resample(coarse, img, sitk.Transform(),
                                                  sitk.sitkNearestNeighbor, 0)) > 0
    if erode_mm > 0:
        tissue = _morphology(tissue, us, "erode", erode_mm)
    return _region_image(tissue, us)


def _vesselness_on_grid(image: sitk.Image, sigmas_mm, bright: bool, gamma: float,
                        work_spacing_mm: float) -> np.ndarray:
    """:func:`vesselness` on a grid shrunk to about ``work_spacing_mm``, resampled back."""
    factor = [int(f) for f in np.maximum(np.round(work_spacing_mm /
                                                  np.array(image.GetSpacing())), 1)]
    work = sitk.BinShrink(image, factor) if any(f > 1 for f in factor) else image
    v = sitk.GetImageFromArray(vesselness(work, sigmas_mm, bright=bright, gamma=gamma))
    v.CopyInformation(work)
    return sitk.GetArrayFromImage(sitk.Resample(v, image, sitk.Transform(), sitk.sitkLinear, 0.0,
                                                sitk.sitkFloat32))


def _smooth_on_grid(arr: np.ndarray, like: sitk.Image, sigma_mm: float,
                    factor: list[int]) -> np.ndarray:
    """Gaussian smoothing of a large-scale field, done on a shrunken grid and resampled back."""
    img = sitk.GetImageFromArray(arr.astype(np.float32))
    img.CopyInformation(like)
    small = sitk.BinShrink(img, factor) if any(f > 1 for f in factor) else img
    small = sitk.SmoothingRecursiveGaussian(small, sigma_mm)
    return sitk.GetArrayFromImage(sitk.Resample(small, like, sitk.Transform(), sitk.sitkLinear,
                                                0.0, sitk.sitkFloat32))


def segment_us_vessels(us: sitk.Image, region_mask: sitk.Image | None = None,
                       dark_fraction: float = 0.6, smooth_mm: float = 0.8,
                       background_mm: float = 6.0, sigmas_mm=(1.0, 2.0, 3.5),
                       seed_vesselness: float = 0.15, min_volume_mm3: float = 15.0,
                       work_spacing_mm: float = 1.4, beam_axis: int = 1,
                       seed_dark_fraction: float = 0.3) -> VesselSegmentation:
    """Dark tubular structures (anechoic vessel lumens) in a 3D US B-mode volume.

    The speckle is smoothed by ``smooth_mm`` and divided by the local tissue
    echo (a normalised convolution over ``background_mm`` of the voxels that
    are not dark, so depth attenuation and shadow edges do not look like
    lumens); a voxel is a lumen candidate below ``dark_fraction`` of it.
    Seeds are candidates that are anechoic (below ``seed_dark_fraction``)
    and tubular (the dark-object vesselness of the ratio, computed on a grid
    of about ``work_spacing_mm`` for speed). ``region_mask`` (a liver
    mask, say) replaces the automatic :func:`us_tissue_mask`.
    """
    start = time.perf_counter()
    img = check_scalar_volume(us, "us3d")
    if not 0.0 < dark_fraction < 1.0:
        raise ValueError(f"dark_fraction: expected a value in (0, 1), got {dark_fraction}")
    region = _region_from(region_mask, img, "region mask")
    if region is None:
        region = _binary(us_tissue_mask(img, beam_axis), "tissue mask")
    box = _crop_box(region)
    sub = _crop_image(img, box)
    reg = region[box]
    arr = sitk.GetArrayFromImage(sitk.SmoothingRecursiveGaussian(sub, smooth_mm))
    tissue_level = float(np.median(arr[reg]))
    if tissue_level <= 0:
        raise ValueError("us3d: the imaged tissue has no echo (median 0)")
    sp = np.array(sub.GetSpacing())
    factor = [int(f) for f in np.maximum(np.round(work_spacing_mm / sp), 1)]
    weight = (reg & (arr > dark_fraction * tissue_level)).astype(np.float32)
    num = _smooth_on_grid(arr * weight, sub, background_mm, factor)
    den = _smooth_on_grid(weight, sub, background_mm, factor)
    background = np.where(den > 0.05, num / np.maximum(den, 1e-6), tissue_level)
    ratio = (arr / np.maximum(background, 1e-6)).astype(np.float32)
    candidate = reg & (ratio < dark_fraction)
    if not candidate.any():
        raise ValueError(f"us3d: no voxels darker than {dark_fraction:.2f} of the local tissue "
                         "echo inside the imaged tissue (no vessels found)")
    work = sitk.GetImageFromArray(np.where(reg, ratio, 1.0).astype(np.float32))
    work.CopyInformation(sub)
    v_full = _vesselness_on_grid(work, sigmas_mm, False, 0.25 * (1.0 - dark_fraction),
                                 work_spacing_mm)
    # Seeds must be tubular and anechoic (a lumen), not merely hypoechoic (a tumour, fat).
    seeds = candidate & (ratio < seed_dark_fraction) & \
        (v_full > seed_vesselness * _robust_max(v_full[candidate]))
    min_vox = max(int(min_volume_mm3 / _voxel_mm3(img)), 1)
    vessels, n = _hysteresis(candidate, seeds, min_vox)
    if n == 0:
        raise ValueError("us3d: no dark tubular structures found in the imaged tissue "
                         "(no vessels)")
    full = np.zeros(region.shape, bool)
    full[box] = vessels
    return VesselSegmentation(_region_image(full, us), _region_image(region, us),
                              float(dark_fraction), n, time.perf_counter() - start,
                              {"tissue_level": tissue_level, "sigmas_mm": list(sigmas_mm),
                               "seed_vesselness": seed_vesselness, "smooth_mm": smooth_mm,
                               "background_mm": background_mm,
                               "threshold": "fraction of the local tissue echo"})
