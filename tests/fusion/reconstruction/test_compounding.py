"""Freehand compounding (fusion.reconstruction.compounding) against known volumes and PLUS."""

import numpy as np
import pytest
import SimpleITK as sitk

from calib.io import TrackedSequence, read_plus_config, read_sequence, write_matrix
from calib.transforms import make_transform, rotation_x, rotation_z
from fusion.reconstruction.compounding import (
    VolumeGrid,
    compound,
    fill_holes,
    grid_from_frames,
    normalized_correlation,
    sequence_transforms,
)
from fusion.reconstruction.volume import reconstruct_volume
from planning.cli import main

NWIRE = "plus-nwire-freehand"


def _slices_of(field, poses, shape):
    """Sample an analytic field at every pixel of frames with the given reference_from_image."""
    rows, cols = shape
    uu, vv = np.meshgrid(np.arange(cols), np.arange(rows))
    out = []
    for m in poses:
        p = m[:3, 0] * uu[..., None] + m[:3, 1] * vv[..., None] + m[:3, 3]
        out.append(field(p))
    return np.stack(out).astype(np.float32)


def test_linear_compounding_reproduces_a_smooth_field_from_oblique_slices():
    field = lambda p: 100 + 2.0 * p[..., 0] - 1.5 * p[..., 1] + 0.5 * p[..., 2]  # noqa: E731
    spacing = 0.5
    poses = []
    for k in range(40):
        r = rotation_z(0.3 * np.sin(k / 5)) @ rotation_x(np.pi / 2 + 0.2 * np.cos(k / 7))
        m = make_transform(r, [-10 + 0.1 * k, 0.25 * k, -5]) @ np.diag([0.4, 0.4, 1, 1])
        poses.append(m)
    poses = np.array(poses)
    frames = _slices_of(field, poses, (40, 50))
    grid = grid_from_frames(poses, (50, 40), spacing)
    vol, w = compound(frames, poses, grid, "linear")
    idx = np.argwhere(w > 0.5)
    assert len(idx) > 1000
    pts = grid.reference_from_index()[:3, :3] @ idx[:, ::-1].T + grid.reference_from_index()[:3,
                                                                                             3:4]
    expected = field(pts.T)
    # a linear field is reproduced exactly by a weighted mean of nearby samples only to within
    # the field's change over the splat (one voxel); the weighted mean is unbiased on average
    err = vol[w > 0.5] - expected
    assert np.abs(err.mean()) < 0.2
    assert np.sqrt(np.mean(err ** 2)) < 1.5


def test_nearest_puts_each_pixel_in_one_voxel_and_mean_compounds():
    grid = VolumeGrid((0, 0, 0), (1, 1, 1), (4, 4, 3))
    m = np.eye(4)
    m[2, 3] = 1.0
    frames = np.stack([np.full((4, 4), 10.0), np.full((4, 4), 30.0)])
    vol, w = compound(frames, np.stack([m, m]), grid, "nearest")
    assert np.all(w[1] == 2) and np.all(w[0] == 0) and np.all(w[2] == 0)
    assert np.allclose(vol[1], 20.0)


def test_linear_splat_weights_sum_to_one_per_pixel():
    grid = VolumeGrid((0, 0, 0), (1, 1, 1), (6, 6, 6))
    m = make_transform(np.eye(3), [1.3, 1.6, 2.25])
    vol, w = compound(np.ones((1, 3, 3)), m[None], grid, "linear")
    assert w.sum() == pytest.approx(9.0, abs=1e-4)
    assert np.allclose(vol[w > 0], 1.0)


def test_fill_holes_fills_from_neighbours_only():
    vol = np.zeros((5, 5, 5), np.float32)
    w = np.zeros_like(vol)
    vol[:, :, ::2] = 7.0
    w[:, :, ::2] = 1.0
    out = fill_holes(vol, w, max_radius=1)
    assert np.allclose(out, 7.0)


def test_sequence_transforms_walks_probe_tracker_reference():
    n = 3
    tracker_from_probe = np.stack([make_transform(rotation_z(0.1 * k), [k, 2, 3])
                                   for k in range(n)])
    tracker_from_ref = np.stack([make_transform(rotation_x(0.2), [5, -1, 0])] * n)
    status = np.array(["OK", "INVALID", "OK"])
    seq = TrackedSequence(frames=np.zeros((n, 4, 4), np.uint8),
                          transforms={"ProbeToTrackerTransform": tracker_from_probe,
                                      "ReferenceToTrackerTransform": tracker_from_ref},
                          statuses={"ReferenceToTrackerTransform": status})
    ref_from_probe, valid = sequence_transforms(seq, "Reference", "Probe")
    assert valid.tolist() == [True, False, True]
    expected = np.linalg.inv(tracker_from_ref[2]) @ tracker_from_probe[2]
    assert np.allclose(ref_from_probe[2], expected)
    with pytest.raises(ValueError, match="no chain"):
        sequence_transforms(seq, "Stylus", "Probe")


def test_volume_errors_for_empty_sequence_and_frames_without_poses():
    empty = TrackedSequence(frames=np.zeros((0, 4, 4), np.uint8),
                            transforms={"ProbeToTrackerTransform": np.zeros((0, 4, 4))})
    with pytest.raises(ValueError, match="no frames"):
        reconstruct_volume(empty, np.eye(4), "Tracker")
    seq = TrackedSequence(frames=np.zeros((2, 4, 4), np.uint8),
                          transforms={"ProbeToTrackerTransform": np.full((2, 4, 4), np.nan)},
                          statuses={"ProbeToTrackerTransform": ["INVALID", "INVALID"]})
    with pytest.raises(ValueError, match="without poses"):
        reconstruct_volume(seq, np.eye(4), "Tracker")


@pytest.mark.realdata
def test_linear_compounding_matches_plus_reconstructed_volume(shared_data):
    folder = shared_data / NWIRE
    seq = read_sequence(folder / "NwirePhantomFreehand.igs.mha")
    cfg = read_plus_config(folder / "PlusDeviceSet_NwirePhantomFreehand_vtkVolumeReconstructorTest2"
                                    ".xml")
    rec = cfg.volume_reconstruction
    clip = (*rec["ClipRectangleOrigin"], *rec["ClipRectangleSize"])
    image, info = reconstruct_volume(seq, cfg.get("Probe", "Image"), "Reference",
                                     rec["OutputSpacing"], clip, "linear")
    plus = sitk.ReadImage(str(folder / "NwirePhantomFreehandReconstructed.mha"))
    # PLUS's grid: reference axes, bounding box of the clipped frames (same size and origin)
    assert image.GetSize() == plus.GetSize()
    assert np.allclose(image.GetOrigin(), plus.GetOrigin(), atol=1e-3)
    ncc = normalized_correlation(sitk.GetArrayFromImage(image), sitk.GetArrayFromImage(plus))
    assert ncc >= 0.95
    assert info["frames_used"] == 97


@pytest.mark.realdata
def test_reconstruct_volume_command_reads_plus_settings(shared_data, tmp_path, capsys):
    folder = shared_data / NWIRE
    out = tmp_path / "vol.mha"
    rc = main(["reconstruct", "volume", "--sequence",
               str(folder / "NwirePhantomFreehand.igs.mha"), "--image-to-probe",
               str(folder / "PlusDeviceSet_NwirePhantomFreehand_vtkVolumeReconstructorTest2.xml"),
               "--interpolation", "nearest", "--fill-holes", "--out", str(out)])
    assert rc == 0
    assert "97 of 97 frames, nearest, mean compounding, holes filled" in capsys.readouterr().out
    img = sitk.ReadImage(str(out))
    assert img.GetSize() == (101, 104, 74) and img.GetPixelID() == sitk.sitkUInt8


def test_reconstruct_volume_command_bad_input_is_one_line(tmp_path, capsys):
    seq = TrackedSequence(frames=np.zeros((2, 4, 4), np.uint8),
                          transforms={"ProbeToTrackerTransform": np.full((2, 4, 4), np.nan)},
                          statuses={"ProbeToTrackerTransform": ["INVALID", "INVALID"]})
    from calib.io import write_sequence

    write_sequence(tmp_path / "s.igs.mha", seq)
    write_matrix(tmp_path / "p.txt", np.eye(4))
    out = tmp_path / "v.mha"
    rc = main(["reconstruct", "volume", "--sequence", str(tmp_path / "s.igs.mha"),
               "--image-to-probe", str(tmp_path / "p.txt"), "--reference", "Tracker",
               "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and "without poses" in err and err.count("\n") == 1
    assert not out.exists()
