"""Errors of a probe calibration, as PLUS and the papers report them.

All take ``probe_from_image`` (the 4×4 pixel→probe transform, see
:mod:`calib.probe_observations`) and, for most, the
:class:`~calib.probe_observations.WireObservations` it is checked on.

- PRE3D (:func:`pre3d_errors`, :func:`best_fraction_stats`, :func:`pre3d`):
  distance between a middle-wire point mapped by the calibration and its
  position from the phantom geometry, in the probe frame; PLUS reports the
  mean and population std of the best 95 %.
- IPE (:func:`reprojection_errors_2d`, :func:`ipe_per_wire`): segmented minus
  predicted wire position in pixels, per wire (PLUS's 2D reprojection error);
  the prediction is where each wire crosses the image plane
  (:func:`wire_crossings`).
- e_d, e_θ (:func:`wire_distance_errors`, :func:`wire_angle_errors`,
  :func:`seed004_wire_errors`): seed 004's distance of reconstructed points to
  their wire and the angle between the line fitted to them and the wire
  (Table 1).
- CR and PRA (:func:`calibration_reproducibility`,
  :func:`point_reconstruction_accuracy`): seed 003's Tables I and II
  (Carbajal et al.'s definitions): spread of the image centre and corners
  mapped by repeated calibrations, and each calibration's point
  reconstruction error on the next data set.
- :func:`compare_probe_calibrations`: rotation, translation and spacing
  between two calibrations, and the distance of the image corners they map.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from calib.phantom import PhantomDefinition
from calib.probe_observations import WireObservations, decompose_probe_from_image, wire_lines
from calib.transforms import as_transform, orthonormalize

__all__ = [
    "pre3d_errors",
    "best_fraction_stats",
    "pre3d",
    "wire_crossings",
    "reprojection_errors_2d",
    "ipe_per_wire",
    "wire_distance_errors",
    "wire_angle_errors",
    "seed004_wire_errors",
    "calibration_reproducibility",
    "point_reconstruction_accuracy",
    "compare_probe_calibrations",
]


def _uv1(uv: np.ndarray) -> np.ndarray:
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    return np.column_stack([uv, np.zeros(len(uv)), np.ones(len(uv))])


def pre3d_errors(probe_from_image, uv, probe_points) -> np.ndarray:
    """Per point ``|probe_from_image·(u, v, 0, 1) − probe point|`` (mm): PLUS's 3D error."""
    m = as_transform(probe_from_image, "probe_from_image")
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    pts = np.asarray(probe_points, dtype=np.float64).reshape(-1, 3)
    if len(uv) != len(pts):
        raise ValueError(f"image and probe points: counts differ ({len(uv)} vs {len(pts)})")
    return np.linalg.norm(_uv1(uv) @ m[:3].T - pts, axis=1)


def best_fraction_stats(errors, fraction: float = 0.95) -> dict:
    """``{"mean", "std", "n"}`` of the smallest ``round(fraction·n)`` errors (population std).

    PLUS's PRE3D statistic (DEFAULT_ERROR_CONFIDENCE_INTERVAL = 0.95).
    """
    e = np.sort(np.asarray(errors, dtype=np.float64).reshape(-1))
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    best = e[: max(1, int(round(fraction * e.size)))]
    return {"mean": float(best.mean()), "std": float(best.std()), "n": int(best.size)}


def pre3d(probe_from_image, obs: WireObservations, fraction: float = 0.95) -> dict:
    """PRE3D of ``obs``'s middle-wire points: ``{"mean", "std", "n"}`` (best ``fraction``)."""
    uv, probe, _, _ = obs.middle_points()
    return best_fraction_stats(pre3d_errors(probe_from_image, uv, probe), fraction)


def _image_from_phantom(probe_from_image, obs: WireObservations) -> np.ndarray:
    m = as_transform(probe_from_image, "probe_from_image")
    image_from_probe = np.linalg.inv(m)
    return np.einsum("ij,fjk->fik", image_from_probe, obs.probe_from_phantom)


def wire_crossings(phantom: PhantomDefinition, image_from_phantom
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Where each wire's line crosses each image plane: ``(uv (F, W, 2), s (F, W))``.

    ``image_from_phantom`` (F, 4, 4) maps phantom mm to image coordinates whose
    third one is 0 on the image plane; ``s`` is the crossing's position along
    the wire (0 at its front end, 1 at its back end). NaN where a wire is
    parallel to the plane.
    """
    t = np.asarray(image_from_phantom, dtype=np.float64).reshape(-1, 4, 4)
    front = np.array([w.front for w in phantom.wires], dtype=np.float64)
    back = np.array([w.back for w in phantom.wires], dtype=np.float64)
    f_img = np.einsum("fij,wj->fwi", t[:, :3, :3], front) + t[:, None, :3, 3]
    b_img = np.einsum("fij,wj->fwi", t[:, :3, :3], back) + t[:, None, :3, 3]
    dz = b_img[..., 2] - f_img[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(np.abs(dz) > 1e-12, -f_img[..., 2] / dz, np.nan)
    return f_img[..., :2] + s[..., None] * (b_img[..., :2] - f_img[..., :2]), s


def reprojection_errors_2d(probe_from_image, obs: WireObservations) -> np.ndarray:
    """(F, W, 2) segmented minus predicted wire position (pixels), PLUS's IPE.

    The prediction is where each wire crosses the image plane under the
    calibration; NaN where the wire was not segmented or lies in the plane.
    """
    predicted, _ = wire_crossings(obs.phantom, _image_from_phantom(probe_from_image, obs))
    return obs.points_px - predicted


def ipe_per_wire(probe_from_image, obs: WireObservations) -> dict:
    """Per wire name: ``{"mean_px": (2,), "std_px": (2,), "mean_norm_px"}`` of the 2D error."""
    err = reprojection_errors_2d(probe_from_image, obs)
    out = {}
    for w, wire in enumerate(obs.phantom.wires):
        e = err[:, w]
        e = e[np.all(np.isfinite(e), axis=1)]
        if len(e) == 0:
            continue
        out[wire.name] = {"mean_px": e.mean(axis=0).tolist(), "std_px": e.std(axis=0).tolist(),
                          "mean_norm_px": float(np.linalg.norm(e, axis=1).mean()), "n": len(e)}
    return out


def _reconstruct_in_phantom(probe_from_image, obs: WireObservations) -> np.ndarray:
    """(F, W, 3) every segmented point mapped into the phantom frame (NaN where missing)."""
    m = as_transform(probe_from_image, "probe_from_image")
    phantom_from_image = np.einsum("fij,jk->fik", obs.phantom_from_probe, m)
    p = obs.points_px
    return (np.einsum("fij,fwj->fwi", phantom_from_image[:, :3, :2], p)
            + phantom_from_image[:, None, :3, 3])


def wire_distance_errors(probe_from_image, obs: WireObservations) -> np.ndarray:
    """(F, W) seed 004's e_d: distance (mm) of each reconstructed point to its wire."""
    x = _reconstruct_in_phantom(probe_from_image, obs)
    a, d = wire_lines(obs.phantom)
    v = x - a[None]
    perp = v - np.einsum("fwi,wi->fw", v, d)[..., None] * d[None]
    return np.linalg.norm(perp, axis=2)


def wire_angle_errors(probe_from_image, obs: WireObservations) -> np.ndarray:
    """(W,) seed 004's e_θ (degrees): line fitted to each wire's reconstructed points vs the wire.

    NaN for a wire with fewer than 3 points or whose points do not spread
    along it (the fitted direction is then undefined).
    """
    x = _reconstruct_in_phantom(probe_from_image, obs)
    _, d = wire_lines(obs.phantom)
    out = np.full(len(d), np.nan)
    for w in range(len(d)):
        p = x[:, w]
        p = p[np.all(np.isfinite(p), axis=1)]
        if len(p) < 3:
            continue
        _, s, vt = np.linalg.svd(p - p.mean(axis=0), full_matrices=False)
        if s[0] < 1e-6 or (len(s) > 1 and s[1] > 0.5 * s[0]):
            continue
        out[w] = float(np.degrees(np.arccos(np.clip(abs(vt[0] @ d[w]), 0.0, 1.0))))
    return out


def seed004_wire_errors(probe_from_image, obs: WireObservations) -> list[dict]:
    """Seed 004's Table 1, one dict per wire: e_d max/min/mean (mm) and e_θ (degrees)."""
    ed = wire_distance_errors(probe_from_image, obs)
    eth = wire_angle_errors(probe_from_image, obs)
    rows = []
    for w, wire in enumerate(obs.phantom.wires):
        e = ed[:, w][np.isfinite(ed[:, w])]
        if len(e) == 0:
            continue
        rows.append({"wire": wire.name, "e_d_max": float(e.max()), "e_d_min": float(e.min()),
                     "e_d_mean": float(e.mean()), "e_theta_deg": float(eth[w]), "n": len(e)})
    return rows


def calibration_reproducibility(transforms, image_points_px) -> np.ndarray:
    """Seed 003 Table I (Carbajal's CR): per image point, mean distance of its mapping by each
    calibration from the mean mapping (mm).

    ``transforms``: (K, 4, 4) calibrations of the same probe; ``image_points_px``:
    (P, 2) pixels (the image centre and corners in Table I).
    """
    ms = np.asarray(transforms, dtype=np.float64)
    if ms.ndim != 3 or ms.shape[1:] != (4, 4) or len(ms) < 2:
        raise ValueError(f"transforms: expected (K >= 2, 4, 4), got shape {ms.shape}")
    p = _uv1(image_points_px)
    mapped = np.einsum("kij,pj->kpi", ms[:, :3], p)             # (K, P, 3)
    return np.linalg.norm(mapped - mapped.mean(axis=0), axis=2).mean(axis=0)


def point_reconstruction_accuracy(probe_from_image, obs: WireObservations) -> float:
    """Seed 003 Table II (PRA): mean distance (mm) of ``obs``'s middle-wire points reconstructed
    by the calibration from their phantom positions (all points, no trimming)."""
    uv, probe, _, _ = obs.middle_points()
    if len(uv) == 0:
        return float("nan")
    return float(pre3d_errors(probe_from_image, uv, probe).mean())


def compare_probe_calibrations(a, b, image_size=None) -> dict:
    """How far two pixel→probe transforms are apart.

    ``rotation_deg``: angle between their nearest rotations; ``translation_mm``:
    distance between the images of pixel (0, 0); ``spacing_diff``: difference of
    the pixel sizes; with ``image_size = (cols, rows)`` also ``max_point_mm`` and
    ``mean_point_mm`` over the image's corners and centre.
    """
    ra, ta, sxa, sya = decompose_probe_from_image(a)
    rb, tb, sxb, syb = decompose_probe_from_image(b)
    rel = orthonormalize(ra @ rb.T)
    out = {"rotation_deg": float(np.degrees(np.linalg.norm(Rotation.from_matrix(rel).as_rotvec()))),
           "translation_mm": float(np.linalg.norm(ta - tb)),
           "spacing_diff_mm": [sxa - sxb, sya - syb]}
    if image_size is not None:
        w, h = image_size
        pts = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1], [(w - 1) / 2, (h - 1) / 2]])
        pa = _uv1(pts) @ as_transform(a)[:3].T
        pb = _uv1(pts) @ as_transform(b)[:3].T
        dist = np.linalg.norm(pa - pb, axis=1)
        out["max_point_mm"] = float(dist.max())
        out["centre_mm"] = float(dist[-1])
    return out
