"""The B-mode wire-phantom simulator: geometry of the truth, noise, frames, sequence files."""

import numpy as np
import pytest

from calib.phantom import PhantomDefinition, Wire, WirePattern
from calib.phantoms_builtin import fcal_1_2, seed004_five_wire
from calib.sim.ultrasound import (
    GEOMETRIES,
    Artefacts,
    TrackingNoise,
    render_frames,
    sample_probe_poses,
    simulate_recording,
    wire_image_points,
)
from calib.transforms import invert, rotation_error


@pytest.mark.parametrize("factory, geo", [(fcal_1_2, "fcal"), (seed004_five_wire, "seed004")])
def test_true_points_lie_on_the_wires_and_in_the_image(factory, geo):
    phantom = factory()
    g = GEOMETRIES[geo]
    rec = simulate_recording(phantom, 10, geometry=g, render=False, seed=31)
    assert np.isfinite(rec.points_px).all()
    assert (rec.points_px >= 0).all() and (rec.points_px[..., 0] < g.cols).all()
    a = np.array([w.front for w in phantom.wires])
    d = np.array([w.back for w in phantom.wires]) - a
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for f in range(10):
        phantom_from_image = rec.phantom_from_probe[f] @ rec.probe_from_image
        x = rec.points_px[f] @ phantom_from_image[:3, :2].T + phantom_from_image[:3, 3]
        v = x - a
        off = v - np.sum(v * d, axis=1, keepdims=True) * d
        assert np.abs(off).max() < 1e-9


def test_poses_look_across_the_wires():
    poses = sample_probe_poses(fcal_1_2(), 20, tilt_deg=0, yaw_deg=0, roll_deg=0, shift_mm=0,
                               seed=1)
    from calib.sim.ultrasound import default_probe_from_image

    m = default_probe_from_image()
    normal = (poses[:, :3, :3] @ (m[:3, 2] / np.linalg.norm(m[:3, 2])))
    assert np.abs(normal[:, 1]).min() > 0.995               # image normal along the wires (y)
    slide = np.array([(p @ m)[1, 3] for p in poses])
    assert slide.std() > 3                                    # slides along the wires


def test_tracking_noise_has_the_asked_size():
    rec = simulate_recording(fcal_1_2(), 200, render=False, seed=32,
                             tracking=TrackingNoise(rotation_deg=0.2, translation_mm=0.3))
    clean = np.array([rec.tracker_from_reference[0] @ rec.reference_from_phantom @ p
                      for p in rec.phantom_from_probe])
    rot = np.degrees([rotation_error(a, b) for a, b in zip(rec.tracker_from_probe, clean,
                                                           strict=True)])
    shift = np.array([(invert(b) @ a)[:3, 3] for a, b in zip(rec.tracker_from_probe, clean,
                                                              strict=True)])
    assert np.sqrt(np.mean(rot**2)) == pytest.approx(0.2, rel=0.15)
    assert shift.std() == pytest.approx(0.3, rel=0.15)
    exact = simulate_recording(fcal_1_2(), 3, render=False, seed=33)
    assert np.allclose(exact.probe_from_phantom(), np.array([invert(p)
                                                             for p in exact.phantom_from_probe]))


def test_frames_show_a_spot_at_each_wire_and_are_reproducible():
    a = simulate_recording(fcal_1_2(), 2, seed=34)
    b = simulate_recording(fcal_1_2(), 2, seed=34)
    assert a.frames.dtype == np.uint8 and a.frames.shape == (2, 616, 820)
    assert np.array_equal(a.frames, b.frames)
    for f in range(2):
        for u, v in a.points_px[f]:
            patch = a.frames[f, int(v) - 3:int(v) + 4, int(u) - 3:int(u) + 4]
            assert patch.max() > 150
    assert np.median(a.frames) < 20                          # dark speckled background
    # deeper and more oblique wires blur more: the lateral spread grows with depth
    clean = Artefacts(lateral_growth=0.02, slice_sigma_mm=0.0, tail_mm=0.0, speckle=0.0,
                      background=0.0)
    t = np.linalg.inv(a.probe_from_image) @ invert(a.phantom_from_probe[0])
    img = render_frames(a.phantom, t[None], GEOMETRIES["fcal"], clean)[0].astype(float)
    widths = []
    for u, v in a.points_px[0][[0, 6]]:                      # same wire column, top vs bottom
        row = img[int(round(v)), int(u) - 30:int(u) + 31]
        widths.append(np.sum(row > row.max() / 2))
    assert widths[1] > widths[0]


def test_sequence_round_trip(tmp_path):
    from calib.io import read_sequence, write_sequence

    rec = simulate_recording(fcal_1_2(), 3, seed=35)
    path = tmp_path / "sim.igs.mha"
    write_sequence(path, rec.to_sequence())
    seq = read_sequence(path)
    assert np.array_equal(seq.frames, rec.frames)
    assert np.allclose(seq.transform(("Probe", "Tracker")), rec.tracker_from_probe)
    assert seq.valid("ProbeToTracker").all()


def test_errors():
    with pytest.raises(ValueError, match="n_frames"):
        simulate_recording(fcal_1_2(), 0)
    vertical = PhantomDefinition("v", (WirePattern("Wires", (Wire("z", (0, 0, 0), (0, 0, 40)),)),))
    with pytest.raises(ValueError, match="run along z"):
        sample_probe_poses(vertical, 1)
    flat = PhantomDefinition("f", (WirePattern("Wires", (Wire("x", (0, 0, 0), (9, 0, 0)),)),))
    assert np.isnan(wire_image_points(flat, np.eye(4)[None])).all()     # lies in the plane
    assert np.allclose(wire_image_points(vertical, np.eye(4)[None]), 0.0)
    rec = simulate_recording(fcal_1_2(), 1, render=False, seed=1)
    with pytest.raises(ValueError, match="not rendered"):
        rec.to_sequence()
