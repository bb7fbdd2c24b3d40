"""``usnav register slice``/``fuse`` and ``usnav bench slice-registration`` end to end."""

import json

import numpy as np
import pytest
import SimpleITK as sitk
import torch

from calib import transforms as tf
from calib.io import TrackedSequence, read_transforms_json, write_sequence, write_transforms_json
from fusion.phantoms.slice_pairs import make_synthetic_pair
from fusion.slice_io import read_us2d
from planning.cli import main

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    pair = make_synthetic_pair(7)
    d = tmp_path_factory.mktemp("slice")
    sitk.WriteImage(pair.us3d, str(d / "us3d.nrrd"))
    image = sitk.GetImageFromArray(pair.us2d)
    image.SetSpacing(pair.spacing)
    sitk.WriteImage(image, str(d / "us2d.mha"))
    sitk.WriteImage(sitk.GetImageFromArray(pair.fan.astype(np.uint8)), str(d / "fan.mha"))
    return pair, d


def _init(pair, dev=(0.06, -0.05, 0.04, 2.0, -2.5, 1.5)):
    return ",".join(f"{v:.6f}" for v in pair.params + np.array(dev))


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    for n in needles:
        assert n in err
    return err


def test_register_slice_writes_result_and_overlay(files, capsys):
    pair, d = files
    out, png = d / "result.json", d / "overlay.png"
    code = main(["register", "slice", "--us3d", str(d / "us3d.nrrd"), "--us2d",
                 str(d / "us2d.mha"), "--fan-mask", str(d / "fan.mha"), f"--init={_init(pair)}",
                 "--out", str(out), "--overlay", str(png), "--device", "cpu"])
    assert code == 0
    assert "us2d_from_us3d (fast)" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    for key in ("us2d_from_us3d", "params", "similarity_before", "similarity_after",
                "iterations", "seconds", "preset"):
        assert key in doc
    assert doc["preset"] == "fast" and len(doc["iterations"]) == 4
    assert doc["similarity_after"] < doc["similarity_before"]
    params = np.array(doc["params"])
    assert np.linalg.norm(params[:3] - pair.params[:3]) < 0.02
    assert np.linalg.norm(params[3:] - pair.params[3:]) < 0.5
    # The same file is a transforms JSON that the rest of usnav reads.
    np.testing.assert_allclose(read_transforms_json(out)["us2d_from_us3d"],
                               tf.transform_from_euler(params), atol=1e-9)
    overlay = sitk.ReadImage(str(png))
    assert overlay.GetSize()[0] > 3 * overlay.GetSize()[1] / 2  # three panels side by side

    ct = tf.transform_from_euler([0.1, -0.2, 0.05, 30.0, -12.0, 4.0])
    write_transforms_json(d / "us3d_from_ct.json", {"us3d_from_ct": ct})
    fused = d / "us2d_from_ct.json"
    assert main(["register", "fuse", "--us2d-from-us3d", str(out), "--us3d-from-ct",
                 str(d / "us3d_from_ct.json"), "--out", str(fused)]) == 0
    np.testing.assert_allclose(read_transforms_json(fused)["us2d_from_ct"],
                               tf.transform_from_euler(params) @ ct, atol=1e-9)


def test_register_slice_errors_leave_no_file(files, tmp_path, capsys):
    pair, d = files
    out = tmp_path / "r.json"
    base = ["register", "slice", "--us3d", str(d / "us3d.nrrd"), "--out", str(out),
            "--device", "cpu"]
    far = _init(pair, (0, 0, 0, 0, 0, 300.0))
    assert main(base + ["--us2d", str(d / "us2d.mha"), f"--init={far}"]) == 1
    _one_line_error(capsys, "misses the volume")

    assert main(base + ["--us2d", str(d / "us2d.mha"), "--spacing", "0.5"]) == 1
    _one_line_error(capsys, "mismatched spacing")

    png = tmp_path / "us2d.png"
    sitk.WriteImage(sitk.GetImageFromArray(np.clip(pair.us2d, 0, 255).astype(np.uint8)),
                    str(png))
    assert main(base + ["--us2d", str(png)]) == 1
    _one_line_error(capsys, "--spacing", "us2d.png")

    nan = pair.us2d.copy()
    nan[10, 10] = np.nan
    nan_img = sitk.GetImageFromArray(nan)
    nan_img.SetSpacing(pair.spacing)
    sitk.WriteImage(nan_img, str(tmp_path / "nan.mha"))
    assert main(base + ["--us2d", str(tmp_path / "nan.mha"), f"--init={_init(pair)}"]) == 1
    _one_line_error(capsys, "NaN")

    assert main(base + ["--us2d", str(d / "us2d.mha"), "--init", "1,2,3"]) == 1
    _one_line_error(capsys, "--init")
    assert not out.exists()


def test_sequence_frame_needs_a_real_spacing(files, tmp_path):
    pair, _ = files
    frames = np.stack([np.zeros_like(pair.us2d), pair.us2d]).clip(0, 255).astype(np.uint8)
    seq = tmp_path / "clip.igs.mha"
    write_sequence(seq, TrackedSequence(frames=frames))
    with pytest.raises(ValueError, match="placeholder"):
        read_us2d(seq, frame=1)
    pixels, spacing = read_us2d(seq, frame=1, spacing=np.array([0.8, 0.8]))
    np.testing.assert_array_equal(pixels, frames[1])
    assert spacing == (0.8, 0.8)
    with pytest.raises(ValueError, match="--frame"):
        read_us2d(seq, frame=5, spacing=np.array([0.8, 0.8]))
    with pytest.raises(ValueError, match="pick one with --frame"):
        read_us2d(seq)
