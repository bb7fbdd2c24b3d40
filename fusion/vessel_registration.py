"""3D US – CT registration from the intrahepatic vessels (seed 003 §IV-B, Fig. 6).

The pipeline of the paper's preoperative stage: vessel masks in the CT and in
the 3D US (segmented here by :mod:`fusion.vessels`, or given), evenly spread
points on their surfaces (:mod:`fusion.pointsets`), and rigid CPD
(:mod:`fusion.cpd`) with the US points as the data and the CT points as the
mixture centroids, so the result is ``us3d_from_ct`` directly. CT vessels
outside the US field of view are harmless as centroids (no data claims
them); false US detections are absorbed by the outlier weight ``w``.
Method ``"partial"`` (the command's default) runs the other way round, the
US points onto the CT ones, because its confidence asks whether the moving
points lie on the fixed surface, which holds only for the US set.
Seed 003 scores the result by the mean distance between tumour centroids
(landmarks) in the US and mapped from the CT: :func:`landmark_tre`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import SimpleITK as sitk

from calib import transforms as tf
from fusion.cpd import CPDResult, rigid_cpd
from fusion.pointsets import vessel_points
from fusion.vessels import segment_ct_vessels, segment_us_vessels

__all__ = ["VesselRegistration", "register_vessels", "landmark_tre"]


@dataclass
class VesselRegistration:
    """``us3d_from_ct`` and everything that produced it."""

    us3d_from_ct: np.ndarray
    cpd: CPDResult
    ct_points: np.ndarray
    us_points: np.ndarray
    ct_mask: sitk.Image
    us_mask: sitk.Image
    ct_mask_source: str
    us_mask_source: str
    seconds: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {
            "us3d_from_ct": self.us3d_from_ct.tolist(),
            "ct_points": int(len(self.ct_points)), "us_points": int(len(self.us_points)),
            "ct_mask": self.ct_mask_source, "us_mask": self.us_mask_source,
            "ct_vessel_voxels": int(np.count_nonzero(sitk.GetArrayViewFromImage(self.ct_mask))),
            "us_vessel_voxels": int(np.count_nonzero(sitk.GetArrayViewFromImage(self.us_mask))),
            "cpd": {k: v for k, v in self.cpd.to_dict().items() if k != "fixed_from_moving"},
            "seconds": self.seconds,
        }


def landmark_tre(us3d_from_ct, landmarks_ct, landmarks_us3d) -> np.ndarray:
    """Distance (mm) between each US landmark and its CT landmark mapped by ``us3d_from_ct``."""
    ct = tf.as_points(landmarks_ct, "landmarks_ct")
    us = tf.as_points(landmarks_us3d, "landmarks_us3d")
    if ct.shape != us.shape:
        raise ValueError(f"landmarks: CT has {len(ct)} and US {len(us)}; they must pair up")
    return np.linalg.norm(tf.apply(us3d_from_ct, ct) - us, axis=1)


def register_vessels(ct: sitk.Image, us3d: sitk.Image, ct_mask: sitk.Image | None = None,
                     us_mask: sitk.Image | None = None, points: int = 5000, w: float = 0.1,
                     method: str = "torch", init=None, seed: int = 0, device="auto",
                     callback=None, ct_liver_mask: sitk.Image | None = None,
                     segmenter: str = "vesselness", models: dict | None = None,
                     engine: str = "auto", **cpd_options) -> VesselRegistration:
    """Segment (unless masks are given), sample ``points`` per surface, and run rigid CPD.

    ``segmenter``: ``"vesselness"`` (:mod:`fusion.vessels`) or ``"unet"``
    (:mod:`fusion.unet`, with ``models["ct"]`` / ``models["us"]`` or the
    bundled models).

    ``init`` is an optional start ``us3d_from_ct``; without it the robust
    multi-start of :func:`fusion.cpd.rigid_cpd` runs (its starts align the
    centroids). ``method``: ``"torch"`` (plain CPD), ``"pycpd"`` or
    ``"partial"`` (:func:`fusion.cpd.partial.register_partial`: for partly
    overlapping sets, with a confidence in ``cpd.confidence``; it registers
    the US points onto the CT ones, so ``cpd.fixed_from_moving`` is then
    ``ct_from_us3d``, while ``us3d_from_ct`` is always the answer). ``engine``
    is the partial method's EM engine (``"auto"``, ``"sparse"`` or ``"dense"``,
    see :func:`~fusion.cpd.partial.register_partial`); the other methods have none.
    """
    from fusion.cpd.partial import check_engine, register_partial

    times = {}
    t = time.perf_counter()
    if segmenter not in ("vesselness", "unet"):
        raise ValueError(f"segmenter: expected vesselness or unet, got {segmenter!r}")
    if check_engine(engine) != "auto" and method != "partial":
        raise ValueError(f"engine: {engine!r} is an engine of method 'partial'; method "
                         f"{method!r} has none")
    if ct_mask is None and segmenter == "unet":
        ct_mask = _unet_mask(ct, "ct", models, device, ct_liver_mask)
        ct_source = "segmented (U-Net)"
    elif ct_mask is None:
        ct_mask = segment_ct_vessels(ct, liver_mask=ct_liver_mask).mask
        ct_source = "segmented (vesselness + contrast threshold)"
    else:
        ct_source = "given"
    times["ct_segmentation"] = time.perf_counter() - t
    t = time.perf_counter()
    if us_mask is None and segmenter == "unet":
        us_mask = _unet_mask(us3d, "us", models, device)
        us_source = "segmented (U-Net)"
    elif us_mask is None:
        us_mask = segment_us_vessels(us3d).mask
        us_source = "segmented (dark vesselness + local threshold)"
    else:
        us_source = "given"
    times["us_segmentation"] = time.perf_counter() - t
    t = time.perf_counter()
    rng = np.random.default_rng(seed)
    ct_pts = vessel_points(ct_mask, points, rng, name="CT vessel mask")
    us_pts = vessel_points(us_mask, points, rng, name="US vessel mask")
    times["points"] = time.perf_counter() - t
    t = time.perf_counter()
    if method == "partial":  # no sliding on partly overlapping sets, and a confidence
        # The US points onto the CT ones, the direction its settings and confidence were
        # measured in: the inlier share it checks is the moving set's, and only the US set
        # lies wholly on the other (most CT vessels are outside the US field).
        start = None if init is None else tf.invert(tf.as_transform(init, "init"))
        result = register_partial(ct_pts, us_pts, start, w=w, seed=rng, device=device,
                                  engine=engine, callback=callback, **cpd_options)
        us3d_from_ct = tf.invert(result.fixed_from_moving)
    else:
        result = rigid_cpd(us_pts, ct_pts, w=w, method=method, init=init, seed=rng,
                           device=device, callback=callback, **cpd_options)
        us3d_from_ct = result.fixed_from_moving
    times["cpd"] = time.perf_counter() - t
    return VesselRegistration(us3d_from_ct, result, ct_pts, us_pts, ct_mask,
                              us_mask, ct_source, us_source, times)


def _unet_mask(image: sitk.Image, modality: str, models: dict | None, device,
               region: sitk.Image | None = None) -> sitk.Image:
    """The U-Net's vessel mask (``models[modality]`` or the bundled model), inside ``region``
    (default: :func:`fusion.unet.infer.search_region`, a CT's liver)."""
    from fusion.unet import bundled_model, segment_vessels

    model = (models or {}).get(modality) or bundled_model(modality)
    return segment_vessels(image, model, modality, device, progress=False,
                           region="auto" if region is None else region).mask
