"""Bone echo on real-looking B-mode (fusion.reconstruction.bone_echo) and the real-sweep checks."""

import numpy as np
import pytest

from calib.io import write_matrix, write_sequence
from fusion.phantoms.femur import make_femur_case
from fusion.reconstruction.bone_echo import (
    EchoSettings,
    best_path,
    detect_bone,
    echo_score,
    imaging_field,
)
from fusion.reconstruction.denoising import multilook
from fusion.reconstruction.pipeline import reconstruct_femur, surface_errors
from fusion.reconstruction.real_checks import ridge_distances, subsequence
from planning.cli import main


@pytest.fixture(scope="module")
def fascia():
    return make_femur_case(seed=3, size="small", n_slices=14, style="fascia")


def test_imaging_field_leaves_out_the_black_margins(fascia):
    u0, u1 = fascia.field_columns
    field = imaging_field(fascia.sequence.frames)
    assert (field[0], field[2]) == (u0, u1)
    assert fascia.sequence.frames[:, :, :u0].max() == 0
    with pytest.raises(ValueError, match="no imaging field"):
        imaging_field(np.zeros((2, 40, 50), np.uint8))


def test_best_path_keeps_the_longest_echo_and_leaves_the_rest_off():
    score = np.zeros((60, 80))
    v = (30 + 8 * np.sin(np.arange(20, 70) / 12.0)).round().astype(int)
    score[v, np.arange(20, 70)] = 0.6           # the bone: a long, curved echo
    score[10, 0:12] = 0.9                        # a short bright line elsewhere
    path = best_path(score, 0.08, 2.5, 0.01, 0.5, weak_columns=3)
    # (the run may bridge from the short line and be cut at the bridge: a column at most lost)
    assert np.array_equal(path[21:70], v[1:]) and path[20] in (-1, v[0])
    assert (path[:20] == -1).all() and (path[70:] == -1).all()


def test_a_fascia_line_over_bone_scores_below_the_bone_echo():
    img = np.full((100, 40), 30.0, np.float32)   # 25 mm: 12 mm of shadow to judge
    img[20:22] = 200.0                           # fascia: bright, tissue and bone below
    img[50:52] = 200.0                           # bone echo
    img[53:] = 4.0                               # its shadow
    s = echo_score(img, 0.25, 200.0)
    assert s[50:52].max() > 0.5 and s[19:23].max() < 0.05



def test_the_flank_below_a_bright_band_is_no_echo():
    """Under the skin, a bright band fading into dim muscle has "nothing brighter below" on its
    lower flank too; only an intensity maximum along the beam is an echo."""
    v = np.arange(120, dtype=np.float32)[:, None]
    img = np.repeat(np.where(v < 28, 200.0, 20.0 + 180.0 * np.exp(-(v - 28) / 6.0)), 40, axis=1)
    img[:20] = 30.0                              # the band: rows 20-27, then its flank
    flank = slice(30, 40)                        # 7.5-10 mm: past skin_mm, bright, dim below
    assert echo_score(img, 0.25, 200.0, EchoSettings(ridge_mm=0))[flank].max() > 0.1
    assert echo_score(img, 0.25, 200.0)[flank].max() == 0.0


def test_bone_found_in_every_fascia_frame_on_the_true_surface(fascia):
    u0, u1 = fascia.field_columns
    frames = multilook(fascia.sequence.frames[:, :, u0:u1 + 1], 1)
    det = detect_bone(frames, fascia.pixel_mm)
    assert det.found.all() and det.confidence.min() > 0.15
    errs = []
    for k in range(len(frames)):
        truth = fascia.true_surface_rows(k)[u0:u1 + 1]
        ok = np.isfinite(det.rows[k]) & np.isfinite(truth)
        assert ok.sum() > 20
        errs.append(np.abs(det.rows[k][ok] - truth[ok]))
    assert np.median(np.concatenate(errs)) * fascia.pixel_mm < 0.15


def test_fascia_phantom_job_uses_the_echo_and_lies_on_the_truth(fascia):
    res = reconstruct_femur(fascia.sequence, fascia.probe_from_image, "Tracker")
    assert res.segmentation == "echo" and res.found.all() and res.skipped_frames == []
    err = surface_errors(res.upper, fascia.surface_mesh())
    assert err["mean"] < 0.3
    ridge = ridge_distances(res, fascia.sequence.frames)
    assert ridge["median_mm"] < 0.2 and ridge["window_edge"] < 0.05 * ridge["points"]
    # the check fails for a wrong surface: the mesh 1 mm deeper is ~1 mm off the ridge
    res.upper = res.upper.translate(1.0 * res.beam_direction)
    assert ridge_distances(res, fascia.sequence.frames)["median_mm"] > 0.7


def test_frames_without_bone_are_skipped_and_a_sweep_without_bone_refused(fascia, tmp_path,
                                                                          capsys):
    seq = subsequence(fascia.sequence, np.arange(len(fascia.sequence)))
    frames = seq.frames.copy()
    frames[6] = frames[6, ::-1]                   # upside down: echo at the bottom, no shadow
    seq.frames = frames
    write_sequence(tmp_path / "mixed.igs.mha", seq)
    write_matrix(tmp_path / "p.txt", fascia.probe_from_image)
    rc = main(["reconstruct", "femur", "--sequence", str(tmp_path / "mixed.igs.mha"),
               "--image-to-probe", str(tmp_path / "p.txt"), "--out", str(tmp_path / "m.stl"),
               "--contours", str(tmp_path / "contours.png")])
    text = capsys.readouterr().out
    assert rc == 0 and "bone (echo) found on 13 of 14 frames" in text
    assert "skipped: frames 6" in text and (tmp_path / "contours.png").stat().st_size > 10_000
    flipped = subsequence(fascia.sequence, np.arange(len(fascia.sequence)))
    flipped.frames = np.ascontiguousarray(flipped.frames[:, ::-1])
    with pytest.raises(ValueError, match=r"no bone surface found .* of the 14 frames tried"):
        detect_bone(flipped.frames, fascia.pixel_mm, EchoSettings())
    write_sequence(tmp_path / "flipped.igs.mha", flipped)
    rc = main(["reconstruct", "femur", "--sequence", str(tmp_path / "flipped.igs.mha"),
               "--image-to-probe", str(tmp_path / "p.txt"), "--segmentation", "echo",
               "--out", str(tmp_path / "bone.stl")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and "14 frames tried" in err[0]
    assert "Traceback" not in err[0] and not (tmp_path / "bone.stl").exists()


@pytest.mark.realdata
def test_real_l14_sweep_bone_found_and_mesh_on_the_echo_ridge(shared_data):
    from calib.io import load_image_to_probe, read_sequence

    folder = shared_data / "plus-bone-l14"
    seq = read_sequence(folder / "BoneUltrasound_L14.igs.mha")
    p = load_image_to_probe(folder / "BoneUltrasound_L14_config.xml")
    res = reconstruct_femur(seq, p, "Reference")
    assert res.segmentation == "echo" and res.found.sum() >= 19
    ridge = ridge_distances(res, seq.frames)
    assert ridge["median_mm"] < 0.3 and ridge["p95_mm"] < 0.8
    assert ridge["points"] > 19 * 40


@pytest.mark.realdata
def test_real_l14_frames_cut_above_the_bone_are_refused_naming_the_frames_tried(shared_data,
                                                                               tmp_path, capsys):
    """The L14 frames cut at 20 mm depth hold skin, muscle and fascia, not the bone (~22 mm):
    the bright band under the skin and the deepest fascia must not be taken for bone."""
    from calib.io import read_sequence

    folder = shared_data / "plus-bone-l14"
    seq = read_sequence(folder / "BoneUltrasound_L14.igs.mha")
    muscle = subsequence(seq, np.arange(len(seq)))
    muscle.frames = np.ascontiguousarray(seq.frames[:, :236])       # 236 × 0.085 mm = 20 mm
    write_sequence(tmp_path / "muscle.igs.mha", muscle)
    rc = main(["reconstruct", "femur", "--sequence", str(tmp_path / "muscle.igs.mha"),
               "--image-to-probe", str(folder / "BoneUltrasound_L14_config.xml"),
               "--reference", "Reference", "--out", str(tmp_path / "bone.stl")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and "no bone surface found" in err[0]
    assert "of the 21 frames tried" in err[0] and not (tmp_path / "bone.stl").exists()
