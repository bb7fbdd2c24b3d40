from dataclasses import replace

import numpy as np
import pytest

from calib import transforms as tf
from calib.sim.ultrasound import GEOMETRIES
from fusion import breathing
from planning.sim import puncture, puncture_report


def _random_chain(rng):
    chain = {name: tf.make_transform(tf.euler_to_rotation(*rng.uniform(-3, 3, 3)),
                                     rng.uniform(-300, 300, 3))
             for name in ("pb_from_ib", "ib_from_if", "if_from_us2d", "us2d_from_us3d",
                          "us3d_from_ct")}
    chain["pf_from_nt"] = tf.make_transform(puncture.FLANGE_FROM_NEEDLE_ROTATION,
                                            puncture.TRUE_TCP_MM)
    return chain


def test_tip_lands_on_the_target_when_every_link_is_exact(rng):
    chain = _random_chain(rng)
    entry, target = rng.uniform(-50, 50, 3), rng.uniform(-50, 50, 3)
    assert puncture._tip_error(chain, chain, entry, target, np.zeros(3), 0.0) < 1e-9


def test_tip_error_equals_hand_computed_cases(rng):
    chain = _random_chain(rng)
    entry, target = np.array([10.0, -80.0, 5.0]), np.array([0.0, 0.0, 0.0])
    # The dual-arm estimate shifted by 1.5 mm: the arm aims 1.5 mm off.
    shifted = dict(chain, pb_from_ib=tf.make_transform(translation=[1.5, 0, 0])
                   @ chain["pb_from_ib"])
    assert puncture._tip_error(shifted, chain, entry, target, np.zeros(3), 0.0) == \
        pytest.approx(1.5)
    # A TCP estimate 2 mm short along the needle: the tip stops 2 mm short.
    short = dict(chain, pf_from_nt=chain["pf_from_nt"] @ tf.make_transform(
        translation=[0.0, 2.0, 0.0]))
    assert puncture._tip_error(short, chain, entry, target, np.zeros(3), 0.0) == \
        pytest.approx(2.0)
    # The arm 0.1 mm off its command, the insertion 0.005 mm long: at most their sum.
    e = puncture._tip_error(chain, chain, entry, target, np.array([0.0, 0.1, 0.0]), 0.005)
    assert 0.1 - 0.005 - 1e-9 <= e <= 0.105 + 1e-9


def test_image_window_maps_the_2d_image_into_the_calibration_image():
    geo = GEOMETRIES["seed003"]
    width = 599 * 0.25
    m = puncture._image_from_us2d(geo, width)
    top_centre = tf.apply(m, [width / 2.0, 0.0, 0.0])[0]
    assert top_centre == pytest.approx([(geo.cols - 1) / 2.0, 0.0, 0.0])
    assert tf.apply(m, [0.0, 10.0, 0.0])[0][1] == pytest.approx(10.0 / geo.spacing[1])


def test_calibrations_are_exact_without_noise_and_close_with_it():
    quiet = replace(puncture.PunctureSettings(), probe_point_noise_px=0.0,
                    probe_pose_noise=(0.0, 0.0), divot_noise_mm=0.0, dual_arm_noise_mm=0.0,
                    tcp_noise_mm=0.0)
    cal = puncture.simulate_calibrations(quiet, np.random.default_rng(0), 149.75)
    for name, truth in cal.true.items():
        assert np.allclose(cal.estimated[name], truth, atol=1e-6), name
        rot = truth[:3, :3]
        assert np.allclose(rot.T @ rot, np.eye(3), atol=1e-9), f"{name} is not rigid"
    noisy = puncture.simulate_calibrations(puncture.PunctureSettings(),
                                           np.random.default_rng(0), 149.75)
    assert 0.0 < noisy.details["probe calibration"]["max_error_over_image_mm"] < 1.5
    assert 0.0 < noisy.details["needle TCP"]["error_mm"] < 0.5
    assert 0.0 < noisy.details["dual-arm calibration"]["rotation_error_deg"] < 0.5


@pytest.mark.parametrize("change, message", [
    ({"size": "huge"}, "size"), ({"breath_holds": ()}, "breath_holds"),
    ({"breath_holds": (-1.0,)}, "breath_holds"), ({"paths": 0}, "paths"),
    ({"arm_repeatability_mm": -0.1}, "arm_repeatability_mm"),
])
def test_settings_refuse_bad_values(change, message):
    with pytest.raises(ValueError, match=message):
        replace(puncture.PunctureSettings(), **change).check()


def test_stage_and_summary_tables_use_every_puncture():
    settings = puncture.PunctureSettings(breath_holds=(0.5, 2.0), paths=2)
    stages = {s: 0.5 for s in puncture.STAGES}
    punctures = [{"breath_hold_s": t, "deviation": breathing.breathing_fraction(t),
                  "liver_shift_mm": breathing.liver_shift_mm(t), "path": k, "target": "t",
                  "depth_mm": 80.0, "error_mm": e, "stage_errors_mm": stages,
                  "error_without_2d_update_mm": 10.0, "slice_rotation_error_rad": r,
                  "slice_translation_error_mm": 1.0, "slice_seconds": 1.0}
                 for t, k, e, r in ((0.5, 1, 1.0, 0.01), (0.5, 2, 2.0, 0.01),
                                    (2.0, 1, 3.0, 0.08), (2.0, 2, 4.0, 0.01))]
    sim = puncture.PunctureSimulation(settings, punctures, {}, {}, [], {})
    rows = puncture_report.summary_rows(sim)
    assert [r["error mean (mm)"] for r in rows] == pytest.approx([1.5, 3.5, 2.5])
    assert rows[0]["seed 003 Table III mean (mm)"] == 2.30
    assert rows[-1]["seed 003 Table III mean (mm)"] == 2.48
    # One registration off by 0.08 rad: not a §V-B success, and it is the max.
    assert [r["2D US–3D US success"] for r in rows] == ["2/2", "1/2", "3/4"]
    assert rows[-1]["2D US–3D US max (rad / mm)"] == "0.080 / 1.00"
    split = puncture_report.stage_rows(sim)
    assert len(split) == len(puncture.STAGES) + 1
    assert split[-1]["max (mm)"] == pytest.approx(4.0)


@pytest.mark.parametrize("argv, words", [
    (["bench", "puncture", "--breath-holds", "1,x"], "--breath-holds"),
    (["bench", "puncture", "--preset", "slowest"], "--preset"),
    (["bench", "puncture", "--paths", "0"], "paths"),
])
def test_bench_puncture_refuses_bad_options_in_one_line(argv, words, capsys):
    from planning.cli import main

    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err and "Traceback" not in err


def test_demo_refuses_an_output_that_is_a_file(tmp_path, capsys):
    from planning.cli import main

    target = tmp_path / "out.txt"
    target.write_text("x")
    assert main(["demo", "--out", str(target)]) == 1
    assert "--out" in capsys.readouterr().err
