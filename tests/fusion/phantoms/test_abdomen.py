"""The digital abdomen: geometry, truth, imaging physics, determinism, files."""

import json

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage

from calib import transforms as tf
from calib.io import read_markups, read_transform
from fusion.phantoms import abdomen as ab
from fusion.phantoms.abdomen.case import _check_size
from fusion.phantoms.abdomen.grids import _us_grid
from fusion.phantoms.abdomen.us import _tissue_texture

L = ab.LABELS


@pytest.fixture(scope="module")
def case():
    return ab.make_abdomen_case(seed=3, breath_hold_s=1.0, size="small", keep_envelope=True)


def _centroid_mm(labels: sitk.Image, mask: np.ndarray) -> np.ndarray:
    idx = np.argwhere(mask)[:, ::-1].astype(float)  # (x, y, z) indices
    return np.array(labels.GetOrigin()) + idx.mean(axis=0) * np.array(labels.GetSpacing())


def test_breathing_follows_seed003_eq7():
    a = np.array(ab.BREATHING_AMPLITUDE_MM)
    # P(t) = a cos²(πt/T − π/2): 0 at t = 0, a at T/2, 0.5a at T/4 (the paper's t = 1 s).
    assert np.allclose(ab.breathing_displacement(0.0), 0.0)
    assert np.allclose(np.linalg.norm(ab.breathing_displacement(2.0)), np.linalg.norm(a))
    assert np.allclose(ab.breathing_displacement(2.0) @ ab.BREATHING_AXES_LPS.T, a)
    assert np.allclose(ab.breathing_displacement(1.0), 0.5 * ab.breathing_displacement(2.0))
    assert np.allclose(ab.breathing_displacement(0.5), 0.1464466 * ab.breathing_displacement(2.0))
    with pytest.raises(ValueError, match="breath_hold_s"):
        ab.breathing_displacement(float("nan"))


def test_truth_transform_maps_tumours_and_vessels(case):
    # The landmarks are the tumour centroids; their rasterised centroids agree in both images.
    assert len(case.landmarks_ct) == 6
    assert np.allclose(tf.apply(case.us3d_from_ct, case.landmarks_ct), case.landmarks_us3d)
    assert tf.is_rigid(case.us3d_from_ct)
    ct_lab = sitk.GetArrayFromImage(case.ct_labels)
    us_lab = sitk.GetArrayFromImage(case.us3d_labels)
    comps, n = ndimage.label(us_lab == L["tumour"])
    assert n == 6
    for k, (p_ct, p_us) in enumerate(zip(case.landmarks_ct, case.landmarks_us3d, strict=True)):
        lab_ct, _ = ndimage.label(ct_lab == L["tumour"])
        i_ct = np.round((p_ct - case.ct.GetOrigin()) / case.ct.GetSpacing()).astype(int)
        i_us = np.round((p_us - case.us3d.GetOrigin()) / case.us3d.GetSpacing()).astype(int)
        c_ct = _centroid_mm(case.ct_labels, lab_ct == lab_ct[i_ct[2], i_ct[1], i_ct[0]])
        c_us = _centroid_mm(case.us3d_labels, comps == comps[i_us[2], i_us[1], i_us[0]])
        assert np.linalg.norm(c_ct - p_ct) < 0.7, k
        assert np.linalg.norm(c_us - p_us) < 0.5, k
    # Tumours are 5-20 mm across.
    assert np.all((case.tumour_radii_mm > 2.2) & (case.tumour_radii_mm < 11.5))
    # Vessel voxels of the US map, by the truth, onto vessel voxels of the CT.
    vessel_us = np.argwhere(np.isin(us_lab, ab.VESSEL_LABELS))[::37, ::-1]
    pts = np.array(case.us3d.GetOrigin()) + vessel_us * np.array(case.us3d.GetSpacing())
    idx = np.round((tf.apply(tf.invert(case.us3d_from_ct), pts) - case.ct.GetOrigin())
                   / case.ct.GetSpacing()).astype(int)
    hit = np.isin(ct_lab[idx[:, 2], idx[:, 1], idx[:, 0]], ab.VESSEL_LABELS)
    assert hit.mean() > 0.85


def test_vessel_radii_and_tapering(case):
    segs = case.vessel_segments_ct
    r = segs[:, 6:8]
    assert r.max() <= 8.0 and r.min() >= 0.9
    assert np.all(segs[:, 7] <= segs[:, 6] + 1e-9)  # radii never grow along a branch
    assert len(segs) > 200


def test_ct_hounsfield_units(case):
    hu = sitk.GetArrayFromImage(case.ct).astype(float)
    lab = sitk.GetArrayFromImage(case.ct_labels)
    assert case.ct.GetSpacing() == pytest.approx(ab.SIZES["small"]["ct_spacing"])
    for name in ("fat", "muscle", "liver", "portal_vein"):
        core = ndimage.binary_erosion(lab == L[name], iterations=2)
        assert np.median(hu[core]) == pytest.approx(ab.CT_HU[name], abs=15), name
    core = ndimage.binary_erosion(lab == L["liver"], iterations=3)
    assert np.std(hu[core]) == pytest.approx(ab.CT_NOISE_HU, rel=0.35)


def test_ultrasound_physics(case):
    """Rayleigh speckle, anechoic lumens, depth fall-off, shadow behind the ribs."""
    us = sitk.GetArrayFromImage(case.us3d).astype(float)
    lab = sitk.GetArrayFromImage(case.us3d_labels)
    env = case.us_envelope
    assert us.shape == tuple(ab.SIZES["small"]["us_shape"][::-1])
    # Rayleigh envelope: mean/std = sqrt(pi/(4-pi)) = 1.91 in uniform liver. Beams differ in
    # the tissue they crossed (attenuation), so measure in small patches wholly in the liver.
    liver = ndimage.binary_erosion(lab == L["liver"], iterations=3)
    clear = liver & (np.cumsum(lab == L["bone"], axis=1) == 0)
    snr = []
    for k in range(4, us.shape[0] - 4, 8):
        for j in range(60, us.shape[1] - 12, 12):
            for i in range(0, us.shape[2] - 12, 12):
                if clear[k - 3:k + 3, j:j + 12, i:i + 12].all():
                    p = env[k - 3:k + 3, j:j + 12, i:i + 12]
                    snr.append(p.mean() / p.std())
    assert len(snr) > 30
    assert np.median(snr) == pytest.approx(1.913, rel=0.06)
    # Vessel lumens are anechoic: far darker than liver.
    lumen = ndimage.binary_erosion(np.isin(lab, ab.VESSEL_LABELS), iterations=1)
    assert np.median(us[lumen]) < 0.3 * np.median(us[liver])
    # Depth attenuation (under-compensated TGC): deep liver darker than shallow liver.
    unshadowed = liver & (np.cumsum(lab == L["bone"], axis=1) == 0)
    shallow = unshadowed.copy()
    shallow[:, 90:, :] = False
    deep = unshadowed.copy()
    deep[:, :140, :] = False
    assert np.mean(env[deep]) < 0.85 * np.mean(env[shallow])
    # Shadow: liver behind bone is much darker than liver elsewhere at the same depths.
    behind = np.cumsum(lab == L["bone"], axis=1) > 0
    shadowed = (lab == L["liver"]) & behind
    assert shadowed.sum() > 500
    assert np.median(us[shadowed]) < 0.2 * np.median(us[liver & ~behind])
    # Bright boundaries: the bone's top surface is among the brightest voxels.
    top = (lab == L["bone"]) & ~np.roll(lab == L["bone"], 2, axis=1)
    assert np.median(us[top]) > np.percentile(us[liver], 95)


def test_same_seed_same_case_other_breath_hold_moves_only_the_liver(case):
    again = ab.make_abdomen_case(seed=3, breath_hold_s=1.0, size="small")
    assert np.array_equal(sitk.GetArrayViewFromImage(again.ct),
                          sitk.GetArrayViewFromImage(case.ct))
    assert np.array_equal(sitk.GetArrayViewFromImage(again.us3d),
                          sitk.GetArrayViewFromImage(case.us3d))
    other = ab.make_abdomen_case(seed=3, breath_hold_s=2.0, size="small")
    assert np.allclose(other.landmarks_ct, case.landmarks_ct)  # same anatomy
    assert np.allclose(other.us3d_from_patient, case.us3d_from_patient)  # probe did not move
    shift = other.us3d_from_ct @ tf.invert(case.us3d_from_ct)
    assert np.allclose(shift[:3, :3], np.eye(3))
    assert np.linalg.norm(shift[:3, 3]) == pytest.approx(
        np.linalg.norm(ab.breathing_displacement(2.0) - ab.breathing_displacement(1.0)))
    different = ab.make_abdomen_case(seed=4, breath_hold_s=1.0, size="small")
    assert not np.allclose(different.landmarks_ct, case.landmarks_ct)


def test_bad_arguments():
    with pytest.raises(ValueError, match="size"):
        ab.make_abdomen_case(3, 0.0, "huge")
    with pytest.raises(ValueError, match="seed"):
        ab.make_abdomen_case(-1, 0.0, "small")
    with pytest.raises(ValueError, match="n_tumours"):
        ab.make_abdomen_case(3, 0.0, "small", n_tumours=0)


def test_written_case_round_trips(case, tmp_path):
    files = ab.write_abdomen_case(case, tmp_path / "case")
    assert all(p.is_file() for p in files.values())
    assert not list((tmp_path / "case").glob(".*tmp*"))  # nothing half-written left behind
    truth = read_transform(files["us3d_from_ct_tfm"])
    assert np.allclose(truth, case.us3d_from_ct, atol=1e-9)
    assert np.allclose(read_transform(files["us3d_from_ct_json"]), case.us3d_from_ct)
    ct = sitk.ReadImage(str(files["ct"]))
    assert ct.GetSpacing() == pytest.approx(case.ct.GetSpacing())
    assert ct.GetOrigin() == pytest.approx(case.ct.GetOrigin())
    assert np.array_equal(sitk.GetArrayViewFromImage(ct), sitk.GetArrayViewFromImage(case.ct))
    pts, names = read_markups(files["landmarks_us3d"])
    assert np.allclose(pts, case.landmarks_us3d) and names[0] == "tumour_1"
    doc = json.loads(files["case"].read_text())
    assert doc["breathing"]["amplitude_mm"] == [15.0, 7.5, 10.0]
    assert np.allclose(doc["us3d_from_ct"], case.us3d_from_ct)
    vessels = sitk.ReadImage(str(files["us3d_vessels"]))
    assert sitk.GetArrayViewFromImage(vessels).sum() == np.isin(
        sitk.GetArrayViewFromImage(case.us3d_labels), ab.VESSEL_LABELS).sum()


def _texture_of(c: ab.AbdomenCase) -> np.ndarray:
    size = _check_size(c.size)
    grid = _us_grid(size["us_shape"], size["us_spacing"])
    return _tissue_texture(c.seed, grid, sitk.GetArrayFromImage(c.us3d_labels),
                           tf.invert(c.us3d_from_patient), tf.invert(c.us3d_from_ct))


def test_tissue_texture_is_shared_by_scans_of_the_anatomy_but_speckle_is_not(case):
    """Two scans of the same liver position (one breathing period apart) share the texture."""
    later = ab.make_abdomen_case(seed=3, breath_hold_s=1.0 + ab.BREATHING_PERIOD_S,
                                 size="small")
    tex = _texture_of(case)
    assert np.array_equal(tex, _texture_of(later))
    liver = sitk.GetArrayFromImage(case.us3d_labels) == L["liver"]
    assert 0.3 * ab.TEXTURE_STD < tex[liver].std() < ab.TEXTURE_STD  # smoothed by the grid
    # The speckle is drawn anew: what is left after removing the smooth part is unrelated...
    a = sitk.GetArrayFromImage(case.us3d).astype(float)
    b = sitk.GetArrayFromImage(later.us3d).astype(float)
    inner = ndimage.binary_erosion(liver, iterations=6)
    fine_a, fine_b = (v - ndimage.gaussian_filter(v, 1.0) for v in (a, b))
    assert abs(np.corrcoef(fine_a[inner], fine_b[inner])[0, 1]) < 0.25  # shared: about 1
    sa, sb = (ndimage.gaussian_filter(v, 4.0) for v in (a, b))
    # ...while the smooth part, the liver's echo pattern, is the same in both.
    assert np.corrcoef(sa[inner], sb[inner])[0, 1] > 0.8
    other = ab.make_abdomen_case(seed=4, breath_hold_s=1.0, size="small")
    assert not np.allclose(_texture_of(other), tex)
