"""The 2D frame reader of ``usnav register slice``: orientation honoured or refused, RGB refused."""

import json

import numpy as np
import pytest
import SimpleITK as sitk
import torch

from calib.io import read_sequence
from fusion.phantoms.slice_pairs import make_synthetic_pair
from fusion.slice_io import image_order, read_fan_mask, read_us2d
from planning.cli import main

torch.set_num_threads(1)

FLIPS = {(1, 0, 0, 1): lambda a: a, (-1, 0, 0, 1): lambda a: a[:, ::-1],
         (1, 0, 0, -1): lambda a: a[::-1], (-1, 0, 0, -1): lambda a: a[::-1, ::-1]}


def _write(path, arr, spacing=(0.3, 0.4), direction=None, vector=False):
    image = sitk.GetImageFromArray(np.ascontiguousarray(arr), isVector=vector)
    image.SetSpacing(spacing)
    if direction is not None:
        image.SetDirection(direction)
    sitk.WriteImage(image, str(path))
    return path


@pytest.mark.parametrize("suffix", [".mha", ".nrrd"])
def test_a_mirrored_frame_comes_back_in_image_order(tmp_path, rng, suffix):
    frame = (rng.random((6, 9)) * 200).astype(np.float32)
    for k, (direction, flip) in enumerate(FLIPS.items()):
        path = _write(tmp_path / f"f{k}{suffix}", flip(frame), direction=direction)
        pixels, spacing = read_us2d(path)
        np.testing.assert_array_equal(pixels, frame, err_msg=str(direction))
        assert spacing == pytest.approx((0.3, 0.4))
    # One slice of a 3D image, mirrored in x.
    image = sitk.GetImageFromArray(np.ascontiguousarray(frame[None, :, ::-1]))
    image.SetSpacing((0.3, 0.4, 1.0))
    image.SetDirection((-1, 0, 0, 0, 1, 0, 0, 0, 1))
    sitk.WriteImage(image, str(tmp_path / f"slab{suffix}"))
    pixels, spacing = read_us2d(tmp_path / f"slab{suffix}")
    np.testing.assert_array_equal(pixels, frame)


def test_a_negative_spacing_is_a_flip(tmp_path, rng):
    frame = (rng.random((6, 9)) * 200).astype(np.uint8)
    path = _write(tmp_path / "f.mha", frame[:, ::-1])
    path.write_bytes(path.read_bytes().replace(b"ElementSpacing = ", b"ElementSpacing = -"))
    assert b"ElementSpacing = -0.2999" in path.read_bytes()
    pixels, spacing = read_us2d(path)
    np.testing.assert_array_equal(pixels, frame)
    assert spacing == pytest.approx((0.3, 0.4))
    flipped, sp = image_order(frame[::-1], (0.3, -0.4), np.eye(2), "x")
    np.testing.assert_array_equal(flipped, frame)
    assert sp == (0.3, 0.4)


def test_rotated_and_rgb_frames_are_refused_naming_the_file(tmp_path, rng):
    frame = (rng.random((6, 9)) * 200).astype(np.uint8)
    for k, direction in enumerate([(0, -1, 1, 0), (0, 1, 1, 0), (0.8, -0.6, 0.6, 0.8)]):
        path = _write(tmp_path / f"rot{k}.mha", frame, direction=direction)
        with pytest.raises(ValueError, match=rf"^{path}: direction \[\[.*neither the identity "
                           "nor an axis flip"):
            read_us2d(path)
    rgb = (rng.random((6, 9, 3)) * 200).astype(np.uint8)
    for name in ("rgb.mha", "rgb.png", "rgb.nrrd"):
        path = _write(tmp_path / name, rgb, vector=True)
        with pytest.raises(ValueError, match=rf"^{path}: 3 components per pixel .*convert the "
                           "frame to greyscale"):
            read_us2d(path, spacing=np.array([0.3, 0.4]))
    # Grey frames with one component keep working, with their spacing or a given one.
    pixels, spacing = read_us2d(_write(tmp_path / "grey.png", frame), spacing=np.array([0.5, 0.5]))
    np.testing.assert_array_equal(pixels, frame)
    assert spacing == (0.5, 0.5)
    one = _write(tmp_path / "one.mha", frame)
    one.write_bytes(one.read_bytes().replace(b"ElementType", b"ElementNumberOfChannels = 1\n"
                                             b"ElementType"))
    np.testing.assert_array_equal(read_us2d(one)[0], frame)
    one = tmp_path / "one.nrrd"
    one.write_bytes(b"NRRD0004\ntype: uchar\ndimension: 3\nspace dimension: 2\nsizes: 1 9 6\n"
                    b"kinds: vector domain domain\nspace directions: none (0.3,0) (0,0.4)\n"
                    b"encoding: raw\n\n" + frame.tobytes())
    pixels, spacing = read_us2d(one)
    np.testing.assert_array_equal(pixels, frame)
    assert spacing == pytest.approx((0.3, 0.4))


def test_the_fan_mask_is_flipped_like_its_frame(tmp_path, rng):
    fan = rng.random((6, 9)) > 0.5
    path = _write(tmp_path / "fan.mha", fan[:, ::-1].astype(np.uint8), direction=(-1, 0, 0, 1))
    np.testing.assert_array_equal(read_fan_mask(path, (6, 9)), fan)
    rotated = _write(tmp_path / "fan-rot.mha", fan.astype(np.uint8), direction=(0, 1, 1, 0))
    with pytest.raises(ValueError, match="direction"):
        read_fan_mask(rotated, (6, 9))


def test_real_sequence_frames_still_read(shared_data):
    path = shared_data / "plus-bone-l14" / "BoneUltrasound_L14.igs.mha"
    pixels, spacing = read_us2d(path, frame=3, spacing=np.array([0.085, 0.085]))
    assert pixels.shape == (616, 820) and spacing == (0.085, 0.085)
    np.testing.assert_array_equal(pixels, read_sequence(path).frames[3])


def test_register_slice_registers_a_mirrored_frame_as_what_it_shows(tmp_path, capsys):
    pair = make_synthetic_pair(7)
    sitk.WriteImage(pair.us3d, str(tmp_path / "us3d.nrrd"))
    us2d = _write(tmp_path / "us2d.mha", pair.us2d[:, ::-1], spacing=pair.spacing,
                  direction=(-1, 0, 0, 1))
    fan = _write(tmp_path / "fan.mha", pair.fan[:, ::-1].astype(np.uint8),
                 spacing=pair.spacing, direction=(-1, 0, 0, 1))
    init = ",".join(f"{v:.6f}" for v in pair.params + np.array([0.06, -0.05, 0.04, 2, -2.5, 1.5]))
    out = tmp_path / "r.json"
    base = ["register", "slice", "--us3d", str(tmp_path / "us3d.nrrd"), f"--init={init}",
            "--out", str(out), "--device", "cpu"]
    assert main(base + ["--us2d", str(us2d), "--fan-mask", str(fan)]) == 0
    params = np.array(json.loads(out.read_text())["params"])
    assert np.linalg.norm(params[:3] - pair.params[:3]) < 0.02
    assert np.linalg.norm(params[3:] - pair.params[3:]) < 0.5
    out.unlink()
    rotated = _write(tmp_path / "rot.mha", pair.us2d, spacing=pair.spacing,
                     direction=(0, 1, 1, 0))
    capsys.readouterr()
    assert main(base + ["--us2d", str(rotated)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert str(rotated) in err and "direction [[0, 1], [1, 0]]" in err
    assert not out.exists()
