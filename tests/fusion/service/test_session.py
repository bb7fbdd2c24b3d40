"""Session folders (create, check, CLI), the store, and the engine's chain and warm start."""

import json

import numpy as np
import pytest
import SimpleITK as sitk

from calib import transforms as tf
from calib.io import write_markups, write_transform
from fusion.service.engine import Engine, Frame, Pose
from fusion.service.session import create_session, load_session
from fusion.service.store import Store
from planning import cli

SEARCH = {"preset": "tiny", "labels": 3, "shrink": 0.2, "device": "cpu",
          "levels": [{"factor": 1, "rotation_radius": 0.02, "translation_radius": 0.5,
                      "max_iterations": 0, "pixels": 100, "refine_iterations": 2}]}


def _volume(rng):
    image = sitk.GetImageFromArray(rng.random((12, 16, 20)).astype(np.float32))
    image.SetSpacing((0.7, 0.6, 1.3))
    image.SetOrigin((-5.0, 2.0, 10.0))
    return image


def _transforms(rng):
    def rigid():
        return tf.transform_from_euler(np.r_[rng.uniform(-0.5, 0.5, 3), rng.uniform(-90, 90, 3)])
    return {n: rigid() for n in ("us3d_from_ct", "if_from_us2d", "pb_from_ib", "ib_from_us3d")}


def _session(tmp_path, rng, **kw):
    t = _transforms(rng)
    path = create_session(tmp_path / "s", _volume(rng), t["us3d_from_ct"], t["if_from_us2d"],
                          t["pb_from_ib"], t["ib_from_us3d"], [1.0, 2.0, 3.0], [4.0, -5.0, 60.0],
                          (40, 30), (0.5, 0.5), settings={"registration": SEARCH}, **kw)
    return path, t


def test_created_session_loads_back_exactly(tmp_path, rng):
    fan = np.zeros((30, 40), bool)
    fan[5:, 10:30] = True
    path, t = _session(tmp_path, rng, fan=fan)
    s = load_session(path)
    for name, m in t.items():
        np.testing.assert_allclose(getattr(s, name), m, atol=1e-12)
    np.testing.assert_allclose(s.target_ct, [4.0, -5.0, 60.0])
    assert s.settings["image"]["size"] == [40, 30] and s.settings["igtl"]["port"] == 18944
    np.testing.assert_array_equal(s.fan, fan)
    assert s.volume.GetSpacing() == pytest.approx((0.7, 0.6, 1.3))
    assert (path / "token").stat().st_mode & 0o077 == 0 and len(s.token) >= 32
    assert sorted(f.name for f in path.iterdir()) == sorted(
        ["session.json", "us3d.nrrd", "transforms.json", "plan.mrk.json", "settings.json",
         "token", "fan.nrrd"])


def test_session_refuses_bad_input_and_edits(tmp_path, rng):
    t = _transforms(rng)
    args = (_volume(rng), t["us3d_from_ct"], t["if_from_us2d"], t["pb_from_ib"],
            t["ib_from_us3d"], [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], (40, 30), (0.5, 0.5))
    with pytest.raises(ValueError, match="pb_from_ib: not a rigid"):
        create_session(tmp_path / "a", *args[:3], np.diag([2.0, 1, 1, 1]), *args[4:])
    with pytest.raises(ValueError, match="unknown key igtl.prot"):
        create_session(tmp_path / "b", *args, settings={"igtl": {"prot": 1}})
    with pytest.raises(ValueError, match="registration: unknown key"):
        create_session(tmp_path / "c", *args, settings={"registration": {"presett": "x"}})
    with pytest.raises(ValueError, match="image.size"):
        create_session(tmp_path / "d", *args[:7], (40,), (0.5, 0.5))
    assert not any(tmp_path.iterdir())  # nothing half-written
    path = create_session(tmp_path / "e", *args)
    with pytest.raises(ValueError, match="exists and is not an empty folder"):
        create_session(path, *args)
    plan = path / "plan.mrk.json"
    plan.write_text(plan.read_text().replace('"target"', '"tumour"'))
    with pytest.raises(ValueError, match="plan.mrk.json: changed since the session"):
        load_session(path)
    with pytest.raises(ValueError, match="not a session folder"):
        load_session(tmp_path)


def test_cli_creates_and_shows_a_session(tmp_path, rng, capsys):
    t = _transforms(rng)
    files = {}
    for name, m in t.items():
        files[name] = tmp_path / (f"{name}.tfm" if name == "us3d_from_ct" else f"{name}.json")
        write_transform(files[name], m)
    sitk.WriteImage(_volume(rng), str(tmp_path / "us3d.mha"))
    write_markups(tmp_path / "plan.mrk.json", [[1, 2, 3], [4, 5, 6]], ["entry", "target"])
    (tmp_path / "over.json").write_text(json.dumps({"registration": SEARCH,
                                                    "pairing": {"max_dt_s": 0.02}}))
    out = tmp_path / "session"
    code = cli.main(["session", "create", "--out", str(out), "--us3d", str(tmp_path / "us3d.mha"),
                     "--us3d-from-ct", str(files["us3d_from_ct"]),
                     "--if-from-us2d", str(files["if_from_us2d"]),
                     "--pb-from-ib", str(files["pb_from_ib"]),
                     "--ib-from-us3d", str(files["ib_from_us3d"]),
                     "--plan", str(tmp_path / "plan.mrk.json"), "--image-size", "40x30",
                     "--spacing", "0.5", "--settings", str(tmp_path / "over.json"),
                     "--port", "19000"])
    assert code == 0
    s = load_session(out)
    np.testing.assert_allclose(s.us3d_from_ct, t["us3d_from_ct"], atol=1e-9)  # via ITK .tfm
    assert s.settings["pairing"]["max_dt_s"] == 0.02 and s.settings["igtl"]["port"] == 19000
    assert cli.main(["session", "show", str(out)]) == 0
    shown = capsys.readouterr().out
    assert "checksums verified" in shown and "store: none yet" in shown
    bad = cli.main(["session", "create", "--out", str(tmp_path / "x"), "--us3d",
                    str(tmp_path / "us3d.mha"), "--us3d-from-ct", str(files["us3d_from_ct"]),
                    "--if-from-us2d", str(files["if_from_us2d"]),
                    "--pb-from-ib", str(files["pb_from_ib"]), "--plan",
                    str(tmp_path / "plan.mrk.json"), "--image-size", "40x30", "--spacing", "0.5"])
    err = capsys.readouterr().err
    assert bad == 1 and "--ib-from-us3d: required" in err and "Traceback" not in err


class _Recorder:
    def __init__(self, answer):
        self.answer, self.inits = answer, []

    def __call__(self, pixels, spacing, init):
        self.inits.append(init)
        return self.answer, 12.5


def test_engine_chain_warm_start_and_resume(tmp_path, rng):
    path, t = _session(tmp_path, rng)
    s = load_session(path)
    us2d_from_us3d = tf.transform_from_euler([0.1, -0.05, 0.2, 3.0, -4.0, 5.0])
    reg = _Recorder(us2d_from_us3d)
    store = Store(s.store_path)
    engine = Engine(s, store, reg)
    pixels = np.zeros((30, 40), np.float32)
    first = tf.transform_from_euler(np.r_[rng.uniform(-1, 1, 3), rng.uniform(-200, 200, 3)])
    # The probe moves 8 mm and 4° in the second between the frames: a plausible motion (a
    # jump of hundreds of mm would be answered "doubtful", see test_pairing.py).
    poses = [first, first @ tf.transform_from_euler([0.05, -0.03, 0.04, 5.0, -3.0, 5.5])]
    outs = []
    for k, ib_from_if in enumerate(poses):
        frame = Frame(10 + k, pixels, (0.5, 0.5), float(k), "sha", "test")
        outs.append(engine.register(frame, Pose(20 + k, ib_from_if, float(k), "sha")))
    # First start: the session's reference; then the last result, moved with the probe.
    np.testing.assert_allclose(reg.inits[0],
                               tf.invert(poses[0] @ s.if_from_us2d) @ t["ib_from_us3d"])
    np.testing.assert_allclose(reg.inits[1], tf.invert(poses[1] @ s.if_from_us2d)
                               @ poses[0] @ s.if_from_us2d @ us2d_from_us3d, atol=1e-9)
    chain = t["pb_from_ib"] @ poses[1] @ t["if_from_us2d"] @ us2d_from_us3d @ t["us3d_from_ct"]
    np.testing.assert_allclose(outs[1].pb_from_ct, chain, atol=1e-9)
    np.testing.assert_allclose(outs[1].target_pb, tf.apply(chain, [4.0, -5.0, 60.0])[0])
    with pytest.raises(ValueError, match="frame of 20×10 pixels"):
        engine.check_frame(np.zeros((10, 20)), (0.5, 0.5), "IMAGE 'x'")
    with pytest.raises(ValueError, match="pixel spacing"):
        engine.check_frame(pixels, (0.5, 0.51), "IMAGE 'x'")
    store.close()
    # A new engine on the same store resumes from the last successful result.
    store = Store(s.store_path)
    again = Engine(s, store, _Recorder(us2d_from_us3d))
    assert again.resumed_from == 11
    np.testing.assert_allclose(again.ib_from_us3d,
                               poses[1] @ s.if_from_us2d @ us2d_from_us3d, atol=1e-9)
    assert [r["status"] for r in store.rows("results")] == ["ok", "ok"]
    store.close()


def test_a_failing_registration_keeps_the_warm_start(tmp_path, rng):
    path, _ = _session(tmp_path, rng)
    s = load_session(path)

    def refuses(pixels, spacing, init):
        raise ValueError("us2d: the image misses the volume")

    store = Store(s.store_path)
    engine = Engine(s, store, refuses)
    out = engine.register(Frame(1, np.zeros((30, 40), np.float32), (0.5, 0.5), 0.0, "a", "t"),
                          Pose(2, np.eye(4), 0.0, "b"))
    assert out.status == "error" and "misses the volume" in out.error
    np.testing.assert_allclose(engine.ib_from_us3d, s.ib_from_us3d)
    assert store.rows("results")[0]["error"] == out.error
    store.close()
