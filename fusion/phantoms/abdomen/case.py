"""The digital abdomen case: simulation of one CT / 3D US pair, its ground truth and writer."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from calib import transforms as tf
from calib.io import (
    atomic_path,
    atomic_write,
    write_itk_transform,
    write_markups,
    write_transforms_json,
)
from fusion.breathing import (
    BREATHING_AMPLITUDE_MM,
    BREATHING_AXES_LPS,
    BREATHING_PERIOD_S,
    breathing_displacement,
)
from fusion.phantoms.abdomen.anatomy import LABELS, VESSEL_LABELS, _make_anatomy
from fusion.phantoms.abdomen.ct import CT_HU, _simulate_ct
from fusion.phantoms.abdomen.grids import SIZES, _ct_grid, _label_volume, _us_grid
from fusion.phantoms.abdomen.us import _simulate_us, _tissue_texture, _tumour_echo_map


@dataclass
class AbdomenCase:
    """One digital abdomen case: CT and 3D US images with their ground truth.

    ``ct`` (HU, int16) and ``us3d`` (8-bit B-mode) are SimpleITK images, each
    in its own physical frame (``ct``: patient LPS at breath hold 0;
    ``us3d``: x lateral, y depth, z elevation from the probe face centre).
    ``us3d_from_ct`` maps CT points of the liver and its contents to where
    they are in the US volume at ``breath_hold_s``. Landmarks are the tumour
    centroids in both frames (``landmarks_us3d = us3d_from_ct · landmarks_ct``).
    """

    seed: int
    breath_hold_s: float
    size: str
    ct: sitk.Image
    ct_labels: sitk.Image
    us3d: sitk.Image
    us3d_labels: sitk.Image
    us3d_from_ct: np.ndarray
    us3d_from_patient: np.ndarray
    displacement_mm: np.ndarray
    landmarks_ct: np.ndarray
    landmarks_us3d: np.ndarray
    landmark_names: list[str]
    tumour_radii_mm: np.ndarray
    vessel_segments_ct: np.ndarray
    us_envelope: np.ndarray | None = None
    seconds: float = 0.0

    def _mask(self, labels: sitk.Image, values) -> sitk.Image:
        arr = np.isin(sitk.GetArrayViewFromImage(labels), values).astype(np.uint8)
        img = sitk.GetImageFromArray(arr)
        img.CopyInformation(labels)
        return img

    def ct_vessel_mask(self) -> sitk.Image:
        return self._mask(self.ct_labels, VESSEL_LABELS)

    def us3d_vessel_mask(self) -> sitk.Image:
        return self._mask(self.us3d_labels, VESSEL_LABELS)

    def ct_liver_mask(self) -> sitk.Image:
        """Liver with everything inside it (vessels, tumours)."""
        return self._mask(self.ct_labels, (LABELS["liver"], LABELS["tumour"], *VESSEL_LABELS))

    def us3d_liver_mask(self) -> sitk.Image:
        return self._mask(self.us3d_labels, (LABELS["liver"], LABELS["tumour"], *VESSEL_LABELS))

    def truth_dict(self) -> dict:
        return {
            "seed": self.seed,
            "breath_hold_s": self.breath_hold_s,
            "size": self.size,
            "us3d_from_ct": self.us3d_from_ct.tolist(),
            "ct_from_us3d": tf.invert(self.us3d_from_ct).tolist(),
            "us3d_from_patient": self.us3d_from_patient.tolist(),
            "breathing": {"equation": "seed 003 eq. 7: P(t) = a cos^2(pi t / T - pi / 2)",
                          "amplitude_mm": list(BREATHING_AMPLITUDE_MM),
                          "period_s": BREATHING_PERIOD_S,
                          "axes_lps": BREATHING_AXES_LPS.tolist(),
                          "displacement_mm": self.displacement_mm.tolist()},
            "landmarks": [{"name": n, "ct": c.tolist(), "us3d": u.tolist(), "radius_mm": float(r)}
                          for n, c, u, r in zip(self.landmark_names, self.landmarks_ct,
                                                self.landmarks_us3d, self.tumour_radii_mm,
                                                strict=True)],
            "labels": LABELS,
            "ct_hu": CT_HU,
            "vessel_segments": int(len(self.vessel_segments_ct)),
        }


def _check_size(size: str) -> dict:
    if size not in SIZES:
        raise ValueError(f"size: expected one of {sorted(SIZES)}, got {size!r}")
    return SIZES[size]


def make_abdomen_case(seed: int = 3, breath_hold_s: float = 0.0, size: str = "small",
                      ribs: bool = True, n_tumours: int = 6,
                      keep_envelope: bool = False) -> AbdomenCase:
    """Simulate one case; the same ``seed`` gives the same anatomy at every size and breath hold.

    ``size="paper"`` uses a clinical CT voxel (0.78 × 0.78 × 1.25 mm) and
    seed 003's US volume (460 × 375 × 128 at 0.34 × 0.34 × 0.66 mm);
    ``"small"`` keeps the same fields of view at coarser voxels for tests.
    ``keep_envelope`` keeps the US envelope before log compression (float32).
    """
    start = time.perf_counter()
    if not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    params = _check_size(size)
    if not (isinstance(n_tumours, int | np.integer) and 1 <= n_tumours <= 12):
        raise ValueError(f"n_tumours: expected 1 to 12, got {n_tumours!r}")
    d = breathing_displacement(breath_hold_s)
    us_grid = _us_grid(params["us_shape"], params["us_spacing"])
    ext = np.array([[us_grid.origin[k], us_grid.origin[k] + us_grid.spacing[k] *
                     (us_grid.shape[k] - 1)] for k in range(3)])
    anatomy = _make_anatomy(int(seed), ribs, ext, ext[2, 1], int(n_tumours))
    us3d_from_ct = anatomy.us3d_from_patient @ tf.make_transform(translation=d)

    noise = np.random.SeedSequence([int(seed), 2, int(round(float(breath_hold_s) * 1000))])
    ct_rng, us_rng = (np.random.default_rng(s) for s in noise.spawn(2))
    ct_grid = _ct_grid(params["ct_spacing"])
    ct_labels = _label_volume(ct_grid, anatomy, np.eye(4), np.eye(4))
    ct = _simulate_ct(ct_labels, ct_grid.spacing, ct_rng)

    patient_from_us = tf.invert(anatomy.us3d_from_patient)
    us_labels = _label_volume(us_grid, anatomy, patient_from_us, tf.invert(us3d_from_ct))
    tumour_map = _tumour_echo_map(us_labels, us_grid, anatomy, us3d_from_ct)
    texture = _tissue_texture(int(seed), us_grid, us_labels, patient_from_us,
                              tf.invert(us3d_from_ct))
    bmode, env = _simulate_us(us_labels, us_grid, tumour_map, us_rng, texture)

    landmarks_ct = anatomy.tumour_centres.copy()
    return AbdomenCase(
        seed=int(seed), breath_hold_s=float(breath_hold_s), size=size,
        ct=ct_grid.image(ct), ct_labels=ct_grid.image(ct_labels),
        us3d=us_grid.image(bmode), us3d_labels=us_grid.image(us_labels),
        us3d_from_ct=us3d_from_ct, us3d_from_patient=anatomy.us3d_from_patient,
        displacement_mm=d, landmarks_ct=landmarks_ct,
        landmarks_us3d=tf.apply(us3d_from_ct, landmarks_ct),
        landmark_names=[f"tumour_{i + 1}" for i in range(len(landmarks_ct))],
        tumour_radii_mm=np.linalg.norm(anatomy.tumour_axes, axis=1).mean(axis=1),
        vessel_segments_ct=anatomy.segments,
        us_envelope=env if keep_envelope else None,
        seconds=time.perf_counter() - start,
    )


def _write_image(path: Path, image: sitk.Image) -> None:
    with atomic_path(path) as tmp:
        sitk.WriteImage(image, str(tmp), True)


def write_abdomen_case(case: AbdomenCase, out_dir) -> dict[str, Path]:
    """Write a case's volumes (NRRD, LPS), masks, truth transform and landmarks into ``out_dir``.

    Files: ``ct.nrrd`` (HU), ``ct_labels.nrrd``, ``ct_vessels.nrrd``,
    ``ct_liver.nrrd``, ``us3d.nrrd`` (B-mode), ``us3d_labels.nrrd``,
    ``us3d_vessels.nrrd``, ``us3d_from_ct.json`` and ``.tfm`` (the truth, as
    :mod:`calib.io.transform_files` writes it), ``landmarks_ct.mrk.json`` and
    ``landmarks_us3d.mrk.json`` (tumour centroids, Slicer point lists), and
    ``case.json`` with everything else. Each file is written atomically.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "ct": out / "ct.nrrd", "ct_labels": out / "ct_labels.nrrd",
        "ct_vessels": out / "ct_vessels.nrrd", "ct_liver": out / "ct_liver.nrrd",
        "us3d": out / "us3d.nrrd", "us3d_labels": out / "us3d_labels.nrrd",
        "us3d_vessels": out / "us3d_vessels.nrrd",
        "us3d_from_ct_json": out / "us3d_from_ct.json",
        "us3d_from_ct_tfm": out / "us3d_from_ct.tfm",
        "landmarks_ct": out / "landmarks_ct.mrk.json",
        "landmarks_us3d": out / "landmarks_us3d.mrk.json", "case": out / "case.json",
    }
    for key, image in (("ct", case.ct), ("ct_labels", case.ct_labels),
                       ("ct_vessels", case.ct_vessel_mask()), ("ct_liver", case.ct_liver_mask()),
                       ("us3d", case.us3d), ("us3d_labels", case.us3d_labels),
                       ("us3d_vessels", case.us3d_vessel_mask())):
        _write_image(files[key], image)
    meta = {"seed": case.seed, "breath_hold_s": case.breath_hold_s,
            "displacement_mm": case.displacement_mm.tolist(), "source": "usnav phantom abdomen"}
    write_transforms_json(files["us3d_from_ct_json"], {"us3d_from_ct": case.us3d_from_ct}, meta)
    write_itk_transform(files["us3d_from_ct_tfm"], case.us3d_from_ct, rigid=True)
    write_markups(files["landmarks_ct"], case.landmarks_ct, case.landmark_names, name="tumours")
    write_markups(files["landmarks_us3d"], case.landmarks_us3d, case.landmark_names,
                  name="tumours")
    doc = case.truth_dict()
    doc["files"] = {k: v.name for k, v in files.items()}
    doc["seconds_to_simulate"] = case.seconds
    with atomic_write(files["case"]) as f:
        f.write(json.dumps(doc, indent=2) + "\n")
    return files
