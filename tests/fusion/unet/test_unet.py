"""The vessel U-Net (fusion.unet): training learns, deterministically; files and errors; the CLI.

A tiny network trained for a few hundred steps on a synthetic volume of
bright tubes in noise (its own truth) must segment another such volume well:
a broken sampler, loss, normalisation or sliding window would not.
"""

import numpy as np
import pytest
import SimpleITK as sitk
import torch

from fusion.unet import (
    centreline_recall,
    default_meta,
    load_model,
    new_model,
    prepare_volume,
    save_model,
    segment_vessels,
    train_model,
)
from fusion.vessels import dice
from planning.cli import main

SPACING = (1.0, 1.0, 1.2)


def tubes(seed: int, shape=(40, 40, 40), spacing=SPACING, bright=True):
    """A noisy volume (z, y, x) with random tubes (radius 1.5-3 mm) and their mask."""
    rng = np.random.default_rng(seed)
    zz, yy, xx = np.meshgrid(*[np.arange(n) * s for n, s in zip(shape, spacing[::-1],
                                                                 strict=True)], indexing="ij")
    pts = np.stack([xx, yy, zz], axis=-1)
    mask = np.zeros(shape, bool)
    extent = np.array(shape[::-1]) * np.array(spacing)
    for _ in range(4):
        a = rng.uniform(0, 1, 3) * extent
        d = rng.standard_normal(3)
        d /= np.linalg.norm(d)
        r = rng.uniform(1.5, 3.0)
        rel = pts - a
        dist = np.linalg.norm(rel - (rel @ d)[..., None] * d, axis=-1)
        mask |= dist < r
    base, vessel = (100.0, 200.0) if bright else (120.0, 20.0)
    arr = np.where(mask, vessel, base) + rng.normal(0, 20.0, shape)
    img = sitk.GetImageFromArray(arr.astype(np.float32))
    img.SetSpacing(spacing)
    m = sitk.GetImageFromArray(mask.astype(np.uint8))
    m.CopyInformation(img)
    return img, m


def tiny_meta(modality="us"):
    return default_meta(modality, channels=(4, 8), patch=(16, 16, 16), spacing_mm=SPACING,
                        intensity_window=(0.0, 255.0))


@pytest.fixture(scope="module")
def trained():
    torch.set_num_threads(1)
    meta = tiny_meta()
    model = new_model(meta, seed=1)
    vols = [prepare_volume(*tubes(s), meta, f"tubes {s}") for s in (1, 2)]
    record = train_model(model, vols, epochs=4, steps_per_epoch=25, batch=4, lr=1e-2, seed=3,
                         device="cpu", progress=False)
    return model, record


def test_training_learns_tubes_it_never_saw(trained):
    model, record = trained
    losses = record["loss_per_epoch"]
    assert losses[-1] < 0.6 * losses[0]
    img, ref = tubes(9)
    seg = segment_vessels(img, model, "us", device="cpu", progress=False)
    assert seg.mask.GetSize() == img.GetSize()
    assert dice(seg.mask, ref) > 0.75
    assert centreline_recall(seg.mask, ref) > 0.8
    half = np.zeros(img.GetSize()[::-1], np.uint8)
    half[:, :, :20] = 1
    region = sitk.GetImageFromArray(half)
    region.CopyInformation(img)
    inside = segment_vessels(img, model, "us", device="cpu", progress=False, region=region)
    got = sitk.GetArrayViewFromImage(inside.mask)
    assert got[:, :, 20:].sum() == 0
    assert np.array_equal(got[:, :, :20], sitk.GetArrayViewFromImage(seg.mask)[:, :, :20])


def test_training_is_deterministic_with_a_seed():
    meta = tiny_meta()
    vols = [prepare_volume(*tubes(1, shape=(20, 20, 20)), meta)]
    states = []
    for seed in (5, 5, 6):
        m = new_model(meta, seed=0)
        train_model(m, vols, epochs=1, steps_per_epoch=3, seed=seed, device="cpu",
                    progress=False)
        states.append(m.network.state_dict())
    same = all(torch.equal(states[0][k], states[1][k]) for k in states[0])
    differ = any(not torch.equal(states[0][k], states[2][k]) for k in states[0])
    assert same and differ


def test_inference_resamples_to_the_models_grid_and_back(trained):
    model, _ = trained
    img, ref = tubes(9)
    fine = sitk.Resample(img, [80, 80, 80], sitk.Transform(), sitk.sitkLinear, img.GetOrigin(),
                         (0.5, 0.5, 0.6), img.GetDirection(), 0.0, sitk.sitkFloat32)
    fine_ref = sitk.Resample(ref, fine, sitk.Transform(), sitk.sitkNearestNeighbor)
    seg = segment_vessels(fine, model, "us", device="cpu", progress=False)
    assert seg.mask.GetSize() == (80, 80, 80)
    assert seg.mask.GetSpacing() == pytest.approx((0.5, 0.5, 0.6))
    assert dice(seg.mask, fine_ref) > 0.7


def test_model_file_round_trip_and_one_line_errors(trained, tmp_path):
    model, _ = trained
    path = save_model(model, tmp_path / "m.pt")
    back = load_model(path)
    assert back.meta["modality"] == "us" and back.meta["spacing_mm"] == list(SPACING)
    assert back.meta["training"]["stages"][0]["steps_per_epoch"] == 25
    for k, v in model.network.state_dict().items():
        assert torch.equal(v.cpu(), back.network.state_dict()[k])

    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a model at all")
    with pytest.raises(ValueError, match="cannot read as a usnav vessel model") as e:
        load_model(junk)
    assert "\n" not in str(e.value)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(ValueError, match="not a usnav vessel model"):
        load_model(other)
    with pytest.raises(ValueError, match="no such model file"):
        load_model(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="a model for US volumes, cannot segment a CT volume"):
        segment_vessels(tubes(9)[0], back, "ct", progress=False)
    flat = sitk.GetImageFromArray(np.zeros((30, 30), np.float32))
    with pytest.raises(ValueError, match="expected a 3D volume, got a 2D image"):
        segment_vessels(flat, back, "us", progress=False)


def test_centreline_recall_counts_the_skeleton_found():
    _, ref = tubes(4)
    arr = sitk.GetArrayFromImage(ref)
    half = arr.copy()
    half[:, :, arr.shape[2] // 2:] = 0
    h = sitk.GetImageFromArray(half)
    h.CopyInformation(ref)
    assert centreline_recall(ref, ref) == 1.0
    assert 0.2 < centreline_recall(h, ref) < 0.8


def test_segment_and_register_commands(trained, tmp_path, capsys):
    model, _ = trained
    path = save_model(model, tmp_path / "us.pt")
    img, ref = tubes(9)
    vol, refp, out = tmp_path / "v.nrrd", tmp_path / "ref.nrrd", tmp_path / "mask.nrrd"
    sitk.WriteImage(img, str(vol))
    sitk.WriteImage(ref, str(refp))
    assert main(["segment", "vessels", "--volume", str(vol), "--modality", "us", "--model",
                 str(path), "--out", str(out), "--reference-mask", str(refp), "--quiet",
                 "--device", "cpu"]) == 0
    text = capsys.readouterr().out
    assert "Dice against the reference" in text
    assert dice(sitk.ReadImage(str(out)), ref) > 0.75

    bad = tmp_path / "bad.pt"
    bad.write_text("nope")
    assert main(["segment", "vessels", "--volume", str(vol), "--modality", "us", "--model",
                 str(bad), "--out", str(tmp_path / "m2.nrrd"), "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("usnav segment: error: --model") and "\n" not in err
    assert not (tmp_path / "m2.nrrd").exists()
    assert main(["segment", "vessels", "--volume", str(vol), "--modality", "ct", "--model",
                 str(path), "--out", str(tmp_path / "m3.nrrd"), "--quiet"]) == 1
    assert "a model for US volumes" in capsys.readouterr().err
    flat = tmp_path / "flat.nrrd"
    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((30, 30), np.float32)), str(flat))
    assert main(["segment", "vessels", "--volume", str(flat), "--modality", "us", "--model",
                 str(path), "--out", str(tmp_path / "m4.nrrd"), "--quiet"]) == 1
    assert "expected a 3D volume" in capsys.readouterr().err
    assert main(["register", "vessels", "--ct", str(vol), "--us3d", str(vol), "--ct-model",
                 str(path), "--out", str(tmp_path / "r.json")]) == 1
    assert "--ct-model: only with --segmenter unet" in capsys.readouterr().err


def test_bundled_models_are_seed_003s_recipe():
    from fusion.unet import bundled_model

    for modality in ("ct", "us"):
        m = bundled_model(modality)
        assert m.modality == modality
        stages = [s["stage"] for s in m.meta["training"]["stages"]]
        assert stages == (["train on phantom CT"] if modality == "ct" else
                          ["pre-train on CT-simulated US", "fine-tune on phantom US"])
        held_out = set(m.meta["training"]["held_out_seeds"])
        assert not held_out & set(m.meta["training"]["ct_seeds"] + m.meta["training"]["us_seeds"])


def test_transition_volume_is_us_style_with_the_cts_vessels():
    from fusion.phantoms.abdomen import make_abdomen_case
    from fusion.phantoms.vessel_sets import us_style_from_ct

    case = make_abdomen_case(5, 0.0, "small")
    img, mask = us_style_from_ct(case, np.random.default_rng(0))
    assert img.GetSize() == case.us3d.GetSize() and img.GetSpacing() == case.us3d.GetSpacing()
    a, m = sitk.GetArrayViewFromImage(img), sitk.GetArrayViewFromImage(mask) > 0
    assert 0.002 < m.mean() < 0.1
    # Lumens are anechoic in the B-mode, as in the phantom's own US.
    assert a[m].mean() < 0.5 * a[~m].mean()
