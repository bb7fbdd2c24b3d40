import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calib.instrument_plane import (
    instrument_plane_calibration,
    instrument_plane_errors,
    predict_blobs,
)
from calib.sim.tracking import simulate_instrument_plane
from calib.transforms import make_transform, rotation_error, translation_error


def test_noise_free_recovers_the_eight_parameters():
    s = simulate_instrument_plane(12, seed=1)
    res = instrument_plane_calibration(s.base_from_flange, s.blobs)
    assert res.converged
    assert translation_error(res.us2d_from_base, s.us2d_from_base) < 1e-6
    assert rotation_error(res.us2d_from_base, s.us2d_from_base) < 1e-9
    assert np.allclose(res.pixels_per_mm, s.pixels_per_mm, atol=1e-9)
    assert res.errors["max_distance_mm"] < 1e-6
    # base_from_img carries the pixel spacing: a blob maps onto its instrument axis
    px = np.array([*s.blobs[0], 0.0, 1.0])
    on_axis = (res.base_from_img @ px)[:3]
    flange = s.base_from_flange[0]
    off = np.cross(on_axis - flange[:3, 3], flange[:3, 2])
    assert np.linalg.norm(off) < 1e-6


def test_gauss_newton_reaches_the_least_squares_optimum():
    # the analytic Jacobian (seed 000 eq. 9-14) must lead to the same minimum scipy finds
    s = simulate_instrument_plane(20, blob_noise_px=1.0, seed=4)
    res = instrument_plane_calibration(s.base_from_flange, s.blobs)

    def residual(p):
        u = make_transform(Rotation.from_rotvec(p[3:6]).as_matrix(), p[:3])
        return (predict_blobs(s.base_from_flange, u, p[6:]) - s.blobs).reshape(-1)

    r0 = Rotation.from_matrix(res.us2d_from_base[:3, :3]).as_rotvec()
    start = np.r_[res.us2d_from_base[:3, 3] + 2.0, r0 + 0.01, res.pixels_per_mm * 1.02]
    ref = least_squares(residual, start, method="lm", xtol=1e-14, ftol=1e-14)
    assert np.allclose(ref.x[:3], res.us2d_from_base[:3, 3], atol=1e-5)
    assert np.allclose(ref.x[6:], res.pixels_per_mm, atol=1e-8)
    assert res.iterations < 15


def test_held_out_error_near_the_blob_noise():
    s = simulate_instrument_plane(25, blob_noise_px=1.0, seed=2)
    res = instrument_plane_calibration(s.base_from_flange[:20], s.blobs[:20])
    val = instrument_plane_errors(s.base_from_flange[20:], s.blobs[20:], res.us2d_from_base,
                                  res.pixels_per_mm)
    # 1 px at ~1.8 px/mm: ≈ 0.55 mm/axis, mean 2D distance ≈ 0.7 mm (seed 000: ≈ 0.6 mm)
    assert 0.3 < val["mean_distance_mm"] < 1.2
    assert val["max_distance_mm"] < 2.0
    assert translation_error(res.us2d_from_base, s.us2d_from_base) < 5.0
    assert np.allclose(res.pixels_per_mm, s.pixels_per_mm, rtol=0.02)


def test_refusals():
    s = simulate_instrument_plane(10, seed=3)
    with pytest.raises(ValueError, match=r"counts differ \(9 blobs, 10 robot poses\)"):
        instrument_plane_calibration(s.base_from_flange, s.blobs[:9])
    with pytest.raises(ValueError, match="at least 5 poses"):
        instrument_plane_calibration(s.base_from_flange[:4], s.blobs[:4])
    blobs = s.blobs.copy()
    blobs[6, 1] = np.nan
    with pytest.raises(ValueError, match="blobs: row 6 contains NaN"):
        instrument_plane_calibration(s.base_from_flange, blobs)
    same = np.tile(s.base_from_flange[0], (10, 1, 1))
    same[:, :3, 3] += np.linspace(0, 30, 10)[:, None]
    with pytest.raises(ValueError, match="direction varies only 0.00°"):
        instrument_plane_calibration(same, s.blobs)
