"""Denoising, alignment and segmentation steps of the femur job, against known truth."""

import cv2
import numpy as np
import pytest
from scipy.linalg import solve_sylvester

from fusion.phantoms.femur import make_femur_case
from fusion.reconstruction import alignment as al
from fusion.reconstruction import denoising as dn
from fusion.reconstruction import segmentation as sg


@pytest.fixture(scope="module")
def sweep():
    case = make_femur_case(seed=7, size="small", n_slices=30, keep_clean=True)
    frames = case.sequence.frames.astype(np.float32)
    den = dn.RayleighTVDenoiser()
    return case, frames, den.denoise_stack(frames), den.iterations


# -- denoising -------------------------------------------------------------------------------


def test_dct_sylvester_solver_matches_bartels_stewart(rng):
    c = rng.normal(size=(9, 13))
    gamma, a_v, a_h = 0.7, 1.3, 0.4

    def theta(n):
        d = np.diff(np.eye(n), axis=0)   # (n-1) × n forward difference
        return d.T @ d

    x = dn.solve_sylvester_dct(c, gamma, a_v, a_h)
    ref = solve_sylvester(gamma / 2 * np.eye(9) + a_v * theta(9),
                          gamma / 2 * np.eye(13) + a_h * theta(13), c)
    assert np.allclose(x, ref, atol=1e-10)


def test_map_tv_reaches_the_minimum_of_its_energy(rng):
    clean = np.full((40, 50), 20.0)
    clean[10:30, 15:35] = 60.0
    y = clean / np.sqrt(np.pi / 2) * np.sqrt(-2 * np.log(rng.uniform(size=clean.shape)))
    res = dn.map_tv_rayleigh(y, alpha=1.0, tol=1e-5, max_iter=2000)
    e = res.energy
    for _ in range(5):   # any perturbation raises the (convex) energy
        x = res.log_sigma2 + 0.05 * rng.normal(size=y.shape)
        assert dn.tv_rayleigh_energy(x, y, 1.0) > e
    # the Rayleigh mean is recovered far better than by the noisy image itself
    assert dn.psnr(res.image, clean, 80) > dn.psnr(y, clean, 80) + 8


def test_denoising_beats_the_raw_slice_and_warm_start_agrees(sweep):
    case, frames, den, iterations = sweep
    for k in (0, 15, 29):
        assert dn.psnr(den[k], case.clean[k]) > dn.psnr(frames[k], case.clean[k]) + 3
        assert dn.ssim(den[k], case.clean[k]) > dn.ssim(frames[k], case.clean[k]) + 0.1
    cold = dn.RayleighTVDenoiser(warm_start=False)
    for k in (14, 15):
        img = cold(frames[k]).image
    assert np.abs(np.log(img) - np.log(den[15])).mean() < 0.02    # same MAP estimate
    assert max(iterations) < 60


def test_baselines_run_on_the_same_slice(sweep):
    case, frames, den, _ = sweep
    tv = dn.tv_baseline(frames[3], 0.1)
    bil = dn.bilateral_baseline(frames[3])
    assert tv.shape == bil.shape == frames[3].shape
    assert dn.psnr(tv, case.clean[3]) > dn.psnr(frames[3], case.clean[3])


def test_multilook_keeps_the_rayleigh_scale(rng):
    y = np.sqrt(-2 * 9.0 * np.log(rng.uniform(size=(3, 64, 64))))   # σ² = 9: E[y²] = 18
    red = dn.multilook(y, 4)
    assert red.shape == (3, 16, 16)
    assert np.mean(red ** 2) == pytest.approx(18.0, rel=0.03)
    with pytest.raises(ValueError, match="factor"):
        dn.multilook(y, 0)


# -- alignment -------------------------------------------------------------------------------


def test_ncc_recovers_known_subpixel_shifts(rng):
    base = cv2.GaussianBlur(rng.uniform(0, 255, size=(120, 140)).astype(np.float32), (0, 0), 2)
    for du, dv in ((2.3, -1.6), (-4.0, 3.25), (0.4, 0.0)):
        m = np.float32([[1, 0, du], [0, 1, dv]])
        moved = cv2.warpAffine(base, m, (140, 120), flags=cv2.INTER_CUBIC,
                               borderMode=cv2.BORDER_REFLECT)
        d, score = al.ncc_shift(base, moved, 6)
        assert np.allclose(d, [du, dv], atol=0.12) and score > 0.95


def test_detrending_keeps_the_trend_and_bounds_the_drift(rng):
    n = 200
    k = np.arange(n)
    anatomy = np.stack([0.02 * k + 1e-4 * k ** 2, 3 * np.sin(k / 60)], axis=1)
    jitter = rng.normal(0, 0.5, size=(n, 2))
    offsets = anatomy + jitter
    consecutive = np.vstack([[0, 0], np.diff(offsets, axis=0)])
    consecutive[1:] += rng.normal(0, 0.05, size=(n - 1, 2))      # NCC error: a random walk
    est, trend = al.detrended_offsets(consecutive, 20)
    err = est - (jitter - jitter.mean(axis=0))
    assert np.sqrt(np.mean(err ** 2)) < 0.25            # most of the jitter is found
    assert np.abs(est).max() < 3.0                        # and nothing drifts away


def test_sweep_alignment_recovers_the_phantom_shifts(sweep):
    case, frames, den, _ = sweep
    res = al.align_sweep(den, 9, 20)
    truth = case.shift_px
    # compare detrended quantities: the trend window cannot tell slow sway from anatomy
    true_det, _ = al.detrended_offsets(np.vstack([[0, 0], np.diff(truth, axis=0)]), 20)
    err = res.offsets_px - true_det
    assert np.sqrt(np.mean(err ** 2)) < 0.35 * np.sqrt(np.mean(true_det ** 2))
    assert res.scores[1:].min() > 0.5


# -- segmentation ----------------------------------------------------------------------------


def test_region_force_pushes_tissue_out_and_echo_in():
    levels = np.zeros((60, 60), np.intp)
    levels[:] = 30                        # tissue
    levels[30:33, 10:50] = 60             # echo
    levels[33:, 10:50] = 2                # shadow
    inside = np.zeros_like(levels, bool)
    inside[28:, 8:52] = True              # bone region, a little too large
    g, energy = sg.llr_speed(levels, inside, 64, sg._kernel(1.5))
    assert energy > 0 and g[60] > 0 and g[30] < 0


def test_contour_finds_the_bone_surface_in_every_slice(sweep):
    case, frames, den, _ = sweep
    shifts = al.align_sweep(den, 9, 20).consecutive_px
    masks, its = sg.segment_stack(den, None, shifts)
    errs, found = [], []
    for k in range(len(den)):
        ridge = sg.echo_ridge(den[k], masks[k])
        true = case.true_surface_rows(k)
        ok = np.isfinite(ridge) & np.isfinite(true)
        errs.append(ridge[ok] - true[ok])
        found.append(ok.sum() / np.isfinite(true).sum())
    e = np.concatenate(errs) * case.pixel_mm
    assert abs(e.mean()) < 0.1 and np.sqrt(np.mean(e ** 2)) < 0.25     # mm
    assert min(found) > 0.5
    assert np.mean(its[1:]) < 30


def test_segmentation_baselines_and_bad_starts(sweep):
    case, frames, den, _ = sweep
    start = sg.initial_region(den[0])
    for fn in (sg.chan_vese_baseline, sg.gac_baseline):
        out = fn(den[0], start, 10)
        assert out.shape == den[0].shape and out.dtype == bool
    with pytest.raises(ValueError, match="no bone echo"):
        sg.initial_region(np.full((50, 60), 40.0))
    with pytest.raises(ValueError, match="init box"):
        sg.box_region((50, 60), (10, 10, 11, 11))


def test_bone_mask_is_partial_volume_below_the_ridge():
    ridge = np.array([np.nan, 2.25, 3.0])
    m = sg.bone_mask_from_ridge(ridge, (8, 3), 2.0)
    assert m[:, 0].sum() == 0
    assert m[2, 1] == pytest.approx(0.25) and m[3, 1] == 1.0 and m[4, 1] == pytest.approx(0.75)
    assert m[:, 2].sum() == pytest.approx(2.0)
