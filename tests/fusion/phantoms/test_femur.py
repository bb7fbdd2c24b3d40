"""The digital femur phantom (fusion.phantoms.femur): poses, images and truth agree."""

import json

import numpy as np
import pytest

from calib.io import read_matrix, read_sequence
from calib.transforms import apply
from fusion.phantoms.femur import SLICE_SPACING_MM, calibration_chain, make_femur_case
from fusion.reconstruction.surface import read_mesh, surface_distances
from planning.cli import main


@pytest.fixture(scope="module")
def case():
    return make_femur_case(seed=5, size="tiny", keep_clean=True)


def test_sweep_geometry_follows_the_paper(case):
    seq = case.sequence
    assert seq.frames.shape == (24, 96, 120) and seq.frames.dtype == np.uint8
    world_from_probe = seq.transform("ProbeToTracker")
    steps = np.linalg.norm(np.diff(world_from_probe[:, :3, 3], axis=0) * [0, 0, 1], axis=1)
    assert np.allclose(steps, SLICE_SPACING_MM)
    # parallel slices: one orientation for the whole sweep
    assert np.allclose(world_from_probe[:, :3, :3], world_from_probe[0, :3, :3])
    # eq. 2: the recorded chain is T0 · T1 · T2 · T3 with T1 from the sequence
    r = case.robot
    chain = calibration_chain(r["world_from_base"], seq.transform("EndEffectorToRobotBase"),
                              r["ee_from_support"], r["support_from_probe"])
    assert np.allclose(chain, world_from_probe)
    assert np.allclose(seq.transform("ImageToProbe")[0], case.probe_from_image)


def test_true_surface_rows_lie_on_the_true_mesh(case):
    mesh = case.surface_mesh()
    for k in (0, 12, 23):
        rows = case.true_surface_rows(k)
        cols = np.flatnonzero(np.isfinite(rows))
        assert cols.size > 20
        pix = np.stack([cols, rows[cols], np.zeros(cols.size)], axis=1)
        pts = apply(case.leg_from_probe[k] @ case.probe_from_image, pix)
        assert surface_distances(pts, mesh).max() < 0.05


def test_bone_echo_is_bright_and_the_shadow_dark(case):
    k = 10
    img = case.sequence.frames[k].astype(float)
    rows = case.true_surface_rows(k)
    u = int(np.nanargmin(rows))                  # the top of the bone
    v = int(round(rows[u]))
    tissue = np.median(img[5:v - 10])
    assert img[v - 1:v + 2, u - 1:u + 2].max() > 4 * tissue          # specular echo
    assert img[v + 15:, u - 2:u + 3].mean() < 0.2 * tissue            # acoustic shadow


def test_speckle_is_rayleigh_in_homogeneous_tissue():
    # paper-size pixels: speckle is a correlated Rayleigh envelope; the ratio mean² / E[y²]
    # of a Rayleigh variable is π/4
    c = make_femur_case(seed=1, size="paper", n_slices=2, keep_clean=True, motion=False)
    img = c.sequence.frames[0].astype(float)
    clean = c.clean[0]
    patch = (slice(200, 260), slice(40, 680))
    ratio = (img[patch] / clean[patch]).ravel()
    assert abs(np.mean(ratio) - 1.0) < 0.08
    assert abs(np.mean(ratio) ** 2 / np.mean(ratio ** 2) - np.pi / 4) < 0.05


def test_motion_is_what_the_truth_says(case):
    # the recorded poses miss the true in-plane shift of the content; without motion they don't
    still = make_femur_case(seed=5, size="tiny", motion=False)
    assert np.allclose(still.shift_px, 0, atol=1e-9)
    assert np.allclose(still.leg_from_probe, still.sequence.transform("ProbeToTracker"))
    assert 0.2 < np.sqrt(np.mean(case.shift_mm ** 2)) < 1.5


def test_same_seed_same_case_and_errors():
    a = make_femur_case(seed=3, size="tiny", n_slices=3)
    b = make_femur_case(seed=3, size="tiny", n_slices=3)
    assert np.array_equal(a.sequence.frames, b.sequence.frames)
    with pytest.raises(ValueError, match="size"):
        make_femur_case(size="huge")
    with pytest.raises(ValueError, match="n_slices"):
        make_femur_case(size="tiny", n_slices=1)


def test_phantom_command_writes_sequence_and_truth(tmp_path, capsys):
    out = tmp_path / "leg"
    assert main(["phantom", "femur", "--out", str(out), "--size", "tiny", "--slices", "6",
                 "--seed", "4"]) == 0
    assert "6 slices" in capsys.readouterr().out
    seq = read_sequence(out / "femur.igs.mha")
    assert len(seq) == 6 and "ProbeToTrackerTransform" in seq.transform_names
    assert read_matrix(out / "image_to_probe.txt")[0, 0] == pytest.approx(0.42)
    mesh = read_mesh(out / "femur_truth.stl")
    assert mesh.n_cells > 1000
    truth = json.loads((out / "truth.json").read_text())
    assert len(truth["shift_px"]) == 6
    vis = np.array(json.loads((out / "visible_surface.json").read_text())["points"])
    assert surface_distances(vis, mesh).max() < 0.05
    assert not list(out.glob(".*tmp*"))


def test_fascia_style_looks_like_the_l14_recording_and_keeps_the_truth():
    digital = make_femur_case(seed=5, size="tiny", n_slices=4)
    c = make_femur_case(seed=5, size="tiny", n_slices=4, style="fascia")
    u0, u1 = c.field_columns
    frames = c.sequence.frames
    # black columns beside the field (57 % of the width), the field the digital frame's size
    assert u1 - u0 + 1 == 120 and frames.shape[2] == pytest.approx(120 / 0.57, abs=2)
    assert frames[:, :, :u0].max() == 0 and frames[:, :, u1 + 1:].max() == 0
    # the same leg, poses and truth: only the pictures change
    assert np.allclose(c.sequence.transform("ProbeToTracker"),
                       digital.sequence.transform("ProbeToTracker"))
    assert np.allclose(c.leg_from_probe, digital.leg_from_probe)
    rows = c.true_surface_rows(2)
    assert np.allclose(rows[u0:u1 + 1], digital.true_surface_rows(2), equal_nan=True)
    assert np.isnan(rows[:u0]).all() and np.isnan(rows[u1 + 1:]).all()
    cols = np.flatnonzero(np.isfinite(rows))
    pix = np.stack([cols, rows[cols], np.zeros(cols.size)], axis=1)
    pts = apply(c.leg_from_probe[2] @ c.probe_from_image, pix)
    assert surface_distances(pts, c.surface_mesh()).max() < 0.05
    # fascia lines above the bone as bright as its echo; the shadow grey, not black
    img = frames[2, :, u0:u1 + 1].astype(float)
    r = rows[u0:u1 + 1]
    u = int(np.nanargmin(r))
    v = int(round(r[u]))
    echo = img[v - 1:v + 2, u - 1:u + 2].max()
    above = img[: v - 8]
    assert np.percentile(above, 99.5) >= 0.8 * echo
    tissue = np.median(above)
    shadow = img[v + 10:, u - 2:u + 3].mean()
    assert 0.3 * tissue < shadow < tissue
    with pytest.raises(ValueError, match="style"):
        make_femur_case(size="tiny", n_slices=2, style="cartoon")


def test_the_phantom_commands_style_choices_are_the_renderers_styles():
    from fusion.choices import FEMUR_STYLES
    from fusion.phantoms.femur.render import STYLES

    assert set(FEMUR_STYLES) == set(STYLES)
