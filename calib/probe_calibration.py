"""Probe calibration from tracked wire points: the solvers for the pixel→probe transform.

Every solver returns ``probe_from_image``, the 4×4 pixel→probe transform with
the pixel spacing in its first two columns (PLUS's Image→Probe; see
:mod:`calib.probe_observations` for the convention and for
:class:`~calib.probe_observations.WireObservations`, the input).

Solvers (:func:`calibrate_probe` picks one by name):

1. ``"svd"`` — seed 003, eq. 3: pixel spacing known, middle-wire points
   paired with their positions in the probe frame, closed-form rigid fit by
   SVD (Arun/Umeyama, :func:`calib.registration.paired_point_registration`).
   The spacing is given or estimated from the phantom itself by
   :func:`pixel_spacing_from_phantom`.
2. ``"linear"`` — PLUS's linear least squares: each row of the 3×3 affine map
   ``(u, v, 1) → probe`` fitted to the middle-wire points, with PLUS's
   iterative rejection of equations more than 3σ from the mean residual
   (PlusMath::LSQRMinimize / RemoveOutliersFromLSQR).
3. ``"lm"`` — seed 001, eq. 21–34: six rigid parameters and the two scale
   factors ``Sx, Sy`` by nonlinear least squares (scipy's
   ``least_squares``), started from solver 2. Its residual is the distance of
   every reconstructed wire point to its wire (seed 001 eq. 25–31 measures
   the offset from the N-line at equal z; the orthogonal offset used here has
   no division by the wire's z extent), optionally only the middle-wire
   points. The rotation is a rotation-vector increment on the start value,
   which has no gimbal lock.
4. ``"five-wire"`` — seed 004, eq. 10–16: every wire point ``P`` gives
   ``ʷM · ʷT_p · M_a(u, v) · α = 0`` with ``α = (r_u, r_v, t)`` (9 unknowns),
   solved by linear least squares; the two axes are then made orthogonal
   (polar decomposition) keeping their lengths as the pixel spacing and
   ``r_z = r_u × r_v`` (eq. 8). Works on any phantom whose wires are known,
   N-wire or not.

:class:`ProbeCalibrationResult` reports the calibration's PRE3D; that and the
other error statistics (IPE, seed 004's e_d/e_θ, seed 003's CR and PRA,
comparisons) are in :mod:`calib.probe_errors`.

Phantom registration from divots (seed 003, Fig. 3c) is
:func:`register_phantom`, the foundation's paired-point registration.

Written here rather than taken from a library: no Python package implements
wire-phantom probe calibration (PLUS is C++/VTK); the pieces are a few lines of
numpy and scipy on top of :mod:`calib.registration`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calib.choices import PROBE_METHODS as METHODS
from calib.nwire import middle_wire_points, nwire_triples
from calib.phantom import PhantomDefinition
from calib.probe_errors import pre3d
from calib.probe_observations import (
    WireObservations,
    complete_probe_from_image,
    compose_probe_from_image,
    decompose_probe_from_image,
    wire_lines,
)
from calib.registration import PointRegistration, paired_point_registration

__all__ = [
    "METHODS",
    "MIN_FRAMES",
    "ProbeCalibrationResult",
    "probe_from_image_svd",
    "probe_from_image_linear",
    "probe_from_image_lm",
    "probe_from_image_five_wire",
    "pixel_spacing_from_phantom",
    "calibrate_probe",
    "register_phantom",
]

MIN_FRAMES = 10  # PLUS's MIN_NUMBER_OF_VALID_CALIBRATION_FRAMES


def _line_normals(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit normals (N, 3) to unit directions (N, 3), orthogonal to each other."""
    e = np.eye(3)[np.argmin(np.abs(d), axis=1)]
    n1 = np.cross(d, e)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    return n1, np.cross(d, n1)


# ---- solvers --------------------------------------------------------------------------------


def _check_pairs(uv, points, what="probe points"):
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(uv) != len(pts):
        raise ValueError(f"image points and {what}: counts differ ({len(uv)} vs {len(pts)})")
    if len(uv) < 3:
        raise ValueError(f"image points: need at least 3 for a calibration, got {len(uv)}")
    if not (np.all(np.isfinite(uv)) and np.all(np.isfinite(pts))):
        raise ValueError(f"image points or {what}: contain NaN or infinite values")
    return uv, pts


def probe_from_image_svd(uv, probe_points, pixel_spacing) -> np.ndarray:
    """Seed 003 eq. 3: rigid SVD fit of ``(u·sx, v·sy, 0)`` to the probe points, spacing known."""
    uv, pts = _check_pairs(uv, probe_points)
    sx, sy = (float(s) for s in np.broadcast_to(np.asarray(pixel_spacing, float), (2,)))
    if not (sx > 0 and sy > 0):
        raise ValueError(f"pixel_spacing: must be positive, got ({sx}, {sy})")
    image_mm = np.column_stack([uv[:, 0] * sx, uv[:, 1] * sy, np.zeros(len(uv))])
    reg = paired_point_registration(image_mm, pts)
    r = reg.transform[:3, :3]
    return compose_probe_from_image(r, reg.transform[:3, 3], sx, sy)


def probe_from_image_linear(uv, probe_points, reject_sigma: float | None = 3.0,
                            max_iterations: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """PLUS's linear least squares with iterative 3σ rejection; returns ``(matrix, inliers)``.

    Each probe coordinate is fitted separately as ``a·u + b·v + c``; equations
    whose residual is ``reject_sigma`` population standard deviations or more
    from the mean residual are dropped and the fit repeated until none is, as
    PLUS does (it stops when 8 equations or fewer would remain). ``inliers``
    marks the points kept by all three rows.
    """
    uv, pts = _check_pairs(uv, probe_points)
    a = np.column_stack([uv, np.ones(len(uv))])
    rows = np.zeros((3, 3))
    inliers = np.ones(len(uv), dtype=bool)
    for row in range(3):
        keep = np.ones(len(uv), dtype=bool)
        for _ in range(max_iterations):
            x, *_ = np.linalg.lstsq(a[keep], pts[keep, row], rcond=None)
            if reject_sigma is None:
                break
            r = a[keep] @ x - pts[keep, row]
            if r.std() < 1e-9:  # exact data: nothing to reject (rounding is not an outlier)
                break
            bad = np.abs(r - r.mean()) >= reject_sigma * r.std()
            if not bad.any() or keep.sum() - bad.sum() <= 8:
                break
            idx = np.flatnonzero(keep)
            keep[idx[bad]] = False
        rows[row] = x
        inliers &= keep
    if np.linalg.matrix_rank(a[inliers]) < 3:
        raise ValueError("image points: all on one line; the pixel axes are undetermined")
    return complete_probe_from_image(rows[:, 0], rows[:, 1], rows[:, 2]), inliers


def probe_from_image_five_wire(uv, phantom_from_probe, wire_points, wire_directions
                               ) -> np.ndarray:
    """Seed 004 eq. 10–16: linear least squares on ``α = (r_u, r_v, t)`` from points on wires.

    Parameters
    ----------
    uv : (N, 2) image points; point ``i`` lies on the wire through
        ``wire_points[i]`` along ``wire_directions[i]`` (phantom frame).
    phantom_from_probe : (N, 4, 4) pose of the probe for each point.

    Each point gives two equations ``n_kᵀ(R (u r_u + v r_v + t) + t_p − a) = 0``
    (``n_k`` the wire's two normals, seed 004's ``ʷM``). The solution is then
    orthonormalised (eq. 8): axis lengths kept as the pixel spacing, the axes
    made orthogonal, ``r_z = r_u × r_v``.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    poses = np.asarray(phantom_from_probe, dtype=np.float64).reshape(-1, 4, 4)
    a = np.asarray(wire_points, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(wire_directions, dtype=np.float64).reshape(-1, 3)
    if not (len(uv) == len(poses) == len(a) == len(d)):
        raise ValueError("five-wire: image points, poses and wires must have the same count")
    if len(uv) < 5:
        raise ValueError(f"image points: need at least 5 wire points, got {len(uv)}")
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    n1, n2 = _line_normals(d)
    r, t = poses[:, :3, :3], poses[:, :3, 3]
    rows, rhs = [], []
    for n in (n1, n2):
        g = np.einsum("nji,nj->ni", r, n)                # Rᵀ n, the normal in the probe frame
        rows.append(np.hstack([uv[:, :1] * g, uv[:, 1:] * g, g]))
        rhs.append(np.einsum("ni,ni->n", n, a - t))
    mat, b = np.vstack(rows), np.concatenate(rhs)
    if np.linalg.matrix_rank(mat) < 9:
        raise ValueError("five-wire: the wire points do not determine the calibration "
                         "(too few wires or poses)")
    alpha, *_ = np.linalg.lstsq(mat, b, rcond=None)
    raw = complete_probe_from_image(alpha[0:3], alpha[3:6], alpha[6:9])
    rot, trans, sx, sy = decompose_probe_from_image(raw)
    return compose_probe_from_image(rot, trans, sx, sy)


def probe_from_image_lm(initial, uv, *, probe_points=None, phantom_from_probe=None,
                        wire_points=None, wire_directions=None, loss: str = "linear",
                        f_scale: float = 1.0) -> tuple[np.ndarray, dict]:
    """Seed 001: 6 rigid parameters + ``Sx, Sy`` by nonlinear least squares from ``initial``.

    Give either ``probe_points`` (N, 3) — residual: mapped middle-wire point
    minus its probe position — or ``phantom_from_probe`` (N, 4, 4),
    ``wire_points`` and ``wire_directions`` (N, 3) — residual: the two
    components of the reconstructed point's offset from its wire. ``loss`` and
    ``f_scale`` go to :func:`scipy.optimize.least_squares` (``"soft_l1"``,
    ``"huber"`` for robustness). Returns ``(matrix, info)`` with the cost and
    the number of function evaluations.
    """
    rot0, t0, sx0, sy0 = decompose_probe_from_image(initial)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if probe_points is not None:
        uv, target = _check_pairs(uv, probe_points)

        def mapped(params):
            rot = rot0 @ Rotation.from_rotvec(params[:3]).as_matrix()
            return uv[:, :1] * (rot[:, 0] * params[6]) + uv[:, 1:] * (rot[:, 1] * params[7]) \
                + params[3:6]

        def residual(params):
            return (mapped(params) - target).ravel()
    else:
        if phantom_from_probe is None or wire_points is None or wire_directions is None:
            raise ValueError("lm: give probe_points, or phantom_from_probe with wire_points "
                             "and wire_directions")
        poses = np.asarray(phantom_from_probe, dtype=np.float64).reshape(-1, 4, 4)
        a = np.asarray(wire_points, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(wire_directions, dtype=np.float64).reshape(-1, 3)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        n1, n2 = _line_normals(d)
        # n_kᵀ (R_p x + t_p − a): fold the pose into the normals once
        g1 = np.einsum("nji,nj->ni", poses[:, :3, :3], n1)
        g2 = np.einsum("nji,nj->ni", poses[:, :3, :3], n2)
        c1 = np.einsum("ni,ni->n", n1, poses[:, :3, 3] - a)
        c2 = np.einsum("ni,ni->n", n2, poses[:, :3, 3] - a)

        def residual(params):
            rot = rot0 @ Rotation.from_rotvec(params[:3]).as_matrix()
            x = uv[:, :1] * (rot[:, 0] * params[6]) + uv[:, 1:] * (rot[:, 1] * params[7]) \
                + params[3:6]
            return np.concatenate([np.einsum("ni,ni->n", g1, x) + c1,
                                   np.einsum("ni,ni->n", g2, x) + c2])

    p0 = np.array([0.0, 0.0, 0.0, *t0, sx0, sy0])
    sol = least_squares(residual, p0, method="trf" if loss != "linear" else "lm",
                        loss=loss, f_scale=f_scale, x_scale="jac", xtol=1e-12, ftol=1e-12,
                        gtol=1e-12, max_nfev=2000)
    p = sol.x
    rot = rot0 @ Rotation.from_rotvec(p[:3]).as_matrix()
    if not (p[6] > 0 and p[7] > 0):
        raise ValueError("lm: the fit gave a non-positive pixel spacing; check the start value")
    out = compose_probe_from_image(rot, p[3:6], p[6], p[7])
    return out, {"cost": float(sol.cost), "nfev": int(sol.nfev), "status": int(sol.status)}


def pixel_spacing_from_phantom(obs: WireObservations) -> tuple[float, float]:
    """Pixel spacing ``(sx, sy)`` (mm) from the phantom's own geometry, no tracking needed.

    Between two middle-wire points of one frame the phantom distance ``d``
    (from the similar triangles) and the pixel offsets ``(Δu, Δv)`` satisfy
    ``d² = sx²Δu² + sy²Δv²`` (orthogonal pixel axes), linear in
    ``(sx², sy²)``; solved by least squares over every pair of every frame.
    Needs at least two N's whose middle points differ in both u and v.
    """
    image, phantom_pts = middle_wire_points(obs.phantom, obs.points_px)
    t = image.shape[1]
    if t < 2:
        raise ValueError(f"phantom {obs.phantom.name!r}: needs at least two N-wires to measure "
                         "the pixel spacing; give it instead")
    i, j = np.triu_indices(t, 1)
    duv = image[:, i] - image[:, j]                      # (F, P, 2)
    d2 = np.sum((phantom_pts[:, i] - phantom_pts[:, j]) ** 2, axis=2)
    ok = np.all(np.isfinite(duv), axis=2) & np.isfinite(d2)
    a = duv[ok] ** 2
    if len(a) < 2 or np.linalg.matrix_rank(a) < 2:
        raise ValueError("pixel spacing: the middle-wire points do not spread in both image "
                         "directions; give the pixel spacing instead")
    s2, *_ = np.linalg.lstsq(a, d2[ok], rcond=None)
    if np.any(s2 <= 0):
        raise ValueError("pixel spacing: the phantom distances do not fit the image; give the "
                         "pixel spacing instead")
    return float(np.sqrt(s2[0])), float(np.sqrt(s2[1]))


# ---- high level -----------------------------------------------------------------------------


@dataclass(eq=False)
class ProbeCalibrationResult:
    """What :func:`calibrate_probe` found.

    Attributes:
        probe_from_image: the 4×4 pixel→probe transform (spacing included).
        method: solver name (:data:`METHODS`).
        pixel_spacing: ``(sx, sy)`` mm per pixel, the lengths of its first two columns.
        frames_used: frames that contributed points.
        points_used / points_rejected: calibration points kept / dropped as outliers.
        pre3d_mm: ``{"mean", "std"}`` over the calibration frames (best 95 %).
        info: solver details (iterations, cost, the spacing the SVD assumed...).
    """

    probe_from_image: np.ndarray
    method: str
    pixel_spacing: tuple[float, float]
    frames_used: int
    points_used: int
    points_rejected: int
    pre3d_mm: dict
    info: dict = field(default_factory=dict)


def calibrate_probe(obs: WireObservations, method: str = "lm", *,
                    pixel_spacing=None, reject_sigma: float | None = 3.0,
                    lm_residual: str = "wires", lm_loss: str = "linear",
                    min_frames: int = MIN_FRAMES) -> ProbeCalibrationResult:
    """Calibrate with ``method`` (``"svd"``, ``"linear"``, ``"lm"``, ``"five-wire"``).

    ``pixel_spacing`` is used by ``"svd"`` (estimated by
    :func:`pixel_spacing_from_phantom` when not given). ``reject_sigma``
    drives PLUS's outlier rejection in ``"linear"`` (and so the start and the
    point set of ``"lm"``); ``None`` keeps every point. Raises ``ValueError``
    when fewer than ``min_frames`` frames hold points.
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    has_n = bool(nwire_triples(obs.phantom))
    if method in ("svd", "linear") and not has_n:
        raise ValueError(f"method {method!r}: phantom {obs.phantom.name!r} has no N-wire "
                         "pattern (use 'five-wire' or 'lm')")
    if method == "five-wire" or not has_n:
        uv_w, wire, frame_w = obs.wire_points()
        n_frames = len(np.unique(frame_w))
    else:
        uv, probe, frame, _ = obs.middle_points()
        n_frames = len(np.unique(frame))
    if n_frames < min_frames:
        raise ValueError(f"calibration: only {n_frames} frame(s) with a segmented pattern, "
                         f"need at least {min_frames}")
    info: dict = {}
    rejected = 0
    if method == "svd":
        if pixel_spacing is None:
            pixel_spacing = pixel_spacing_from_phantom(obs)
            info["pixel_spacing_source"] = "phantom geometry"
        else:
            info["pixel_spacing_source"] = "given"
        m = probe_from_image_svd(uv, probe, pixel_spacing)
        used = len(uv)
    elif method == "linear":
        m, keep = probe_from_image_linear(uv, probe, reject_sigma)
        used, rejected = int(keep.sum()), int((~keep).sum())
    elif method == "lm" and not has_n:
        # free wires only: start from seed 004's linear solution, fit the wire distances
        a, d = wire_lines(obs.phantom)
        poses = obs.phantom_from_probe[frame_w]
        m0 = probe_from_image_five_wire(uv_w, poses, a[wire], d[wire])
        m, info = probe_from_image_lm(m0, uv_w, phantom_from_probe=poses, wire_points=a[wire],
                                      wire_directions=d[wire], loss=lm_loss)
        info["residual"] = "wires"
        used = len(uv_w)
    elif method == "lm":
        m0, keep = probe_from_image_linear(uv, probe, reject_sigma)
        if lm_residual == "middle":
            m, info = probe_from_image_lm(m0, uv[keep], probe_points=probe[keep], loss=lm_loss)
            used, rejected = int(keep.sum()), int((~keep).sum())
        elif lm_residual == "wires":
            # drop the frames whose middle points PLUS's rejection flagged
            bad_frames = np.unique(frame[~keep])
            uv_w, wire, frame_w = obs.wire_points()
            sel = ~np.isin(frame_w, bad_frames)
            a, d = wire_lines(obs.phantom)
            m, info = probe_from_image_lm(
                m0, uv_w[sel], phantom_from_probe=obs.phantom_from_probe[frame_w[sel]],
                wire_points=a[wire[sel]], wire_directions=d[wire[sel]], loss=lm_loss)
            used, rejected = int(sel.sum()), int((~sel).sum())
        else:
            raise ValueError(f"lm_residual: expected 'wires' or 'middle', got {lm_residual!r}")
        info["residual"] = lm_residual
    else:  # five-wire
        a, d = wire_lines(obs.phantom)
        m = probe_from_image_five_wire(uv_w, obs.phantom_from_probe[frame_w], a[wire], d[wire])
        used = len(uv_w)
    stats = pre3d(m, obs) if has_n else {"mean": np.nan, "std": np.nan, "n": 0}
    _, _, sx, sy = decompose_probe_from_image(m)
    return ProbeCalibrationResult(m, method, (sx, sy), n_frames, used, rejected, stats, info)


# ---- phantom registration -------------------------------------------------------------------


def register_phantom(phantom: PhantomDefinition, measured, names=None) -> PointRegistration:
    """Seed 003 Fig. 3c: ``measured_frame_from_phantom`` from stylus-touched divots.

    ``measured``: (N, 3) divot positions in the measuring frame (robot base or
    tracker reference), in the order of ``names`` (default: the phantom's
    landmarks in order). Needs at least 3 divots not on one line.
    """
    if names is None:
        names = [lm.name for lm in phantom.landmarks]
    by_name = {lm.name: lm.position for lm in phantom.landmarks}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise ValueError(f"phantom {phantom.name!r}: no landmark named {missing[0]!r} "
                         f"(has {', '.join(by_name) or 'none'})")
    model = np.array([by_name[n] for n in names], dtype=np.float64)
    measured = np.asarray(measured, dtype=np.float64)
    if measured.shape != model.shape:
        raise ValueError(f"measured divots: expected shape {model.shape}, got {measured.shape}")
    return paired_point_registration(model, measured)
