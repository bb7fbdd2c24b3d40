"""``usnav archive`` end to end: frames to DICOM, C-STORE to a loopback node, bad input."""

import os
import threading
import time

import cv2
import numpy as np
import pydicom
import pytest

from calib.bench.archive import write_template
from calib.io.dicom_archive import STATE_NAME
from calib.sim.dicom_node import StorageNode, free_port
from planning.cli import main

SIZE = (40, 30)


def _run(capsys, *argv):
    code = main(["archive", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def _one_line_error(code, err, *words):
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in lines[0], lines[0]


def _frame(path, rng):
    image = rng.integers(0, 256, (SIZE[1], SIZE[0]), dtype=np.uint8)
    tmp = path.with_name("." + path.name + ".part" + path.suffix)
    cv2.imwrite(str(tmp), image)
    os.replace(tmp, path)  # as a grabber that writes atomically
    return image


@pytest.fixture
def case(tmp_path, rng):
    frames = tmp_path / "frames"
    frames.mkdir()
    images = {f"f{i:03d}.png": _frame(frames / f"f{i:03d}.png", rng) for i in range(4)}
    template = write_template(tmp_path / "t.dcm", (0.2, 0.2), SIZE)
    return frames, template, tmp_path / "archive", images


def test_archive_and_send(capsys, case):
    frames, template, out, images = case
    with StorageNode() as node:
        code, stdout, err = _run(capsys, "--frames", frames, "--template", template, "--out", out,
                                 "--send", node.address)
        received = list(node.received)
    assert code == 0, err
    assert "archived 4 frames" in stdout and f"sent 4 to {node.address}" in stdout
    assert [d.InstanceNumber for d in received] == [1, 2, 3, 4]
    t = pydicom.dcmread(template)
    for name, ds in zip(sorted(images), received, strict=True):
        np.testing.assert_array_equal(ds.pixel_array, images[name])
        assert ds.PatientName == t.PatientName and ds.StudyInstanceUID == t.StudyInstanceUID
    assert len(list(out.glob("*/*.dcm"))) == 4
    code, stdout, _ = _run(capsys, "--frames", frames, "--template", template, "--out", out)
    assert code == 0 and "archived 0 frames" in stdout  # a restart redoes nothing


def test_a_node_down_at_first_receives_every_frame_once(capsys, case):
    frames, template, out, _ = case
    node = StorageNode(port=free_port())
    timer = threading.Timer(2.0, node.start)
    timer.start()
    try:
        code, stdout, err = _run(capsys, "--frames", frames, "--template", template, "--out",
                                 out, "--send", node.address, "--send-wait", 25)
    finally:
        timer.join()
        node.stop()
    assert code == 0, err
    assert "node down" in err and "sent 4" in stdout
    uids = [d.SOPInstanceUID for d in node.received]
    assert len(uids) == 4 == len(set(uids))


def test_a_corrupt_jpg_is_one_line_and_skipped(capsys, case, rng):
    frames, template, out, _ = case
    (frames / "f001b.jpg").write_bytes(b"\xff\xd8\xff\xe0 garbage, not a JPEG \xff\xd9")
    code, stdout, err = _run(capsys, "--frames", frames, "--template", template, "--out", out)
    assert code == 0
    lines = [line for line in err.splitlines() if "f001b.jpg" in line]
    assert len(lines) == 1 and "skipped" in lines[0] and "corrupt JPG" in lines[0], err
    assert "Traceback" not in err
    assert "archived 4 frames" in stdout and "1 corrupt, skipped" in stdout
    assert len(list(out.glob("*/*.dcm"))) == 4


def test_a_template_that_is_not_dicom_fails_before_any_frame(capsys, case, tmp_path):
    frames, _, out, _ = case
    bad = tmp_path / "scanner.jpg"
    bad.write_bytes(b"\xff\xd8 a JPG, not DICOM")
    code, _, err = _run(capsys, "--frames", frames, "--template", bad, "--out", out)
    _one_line_error(code, err, "--template", "scanner.jpg", "not a DICOM file")
    assert not out.exists()


def test_spacing_is_needed_when_the_template_has_none(capsys, case, tmp_path):
    frames, _, out, _ = case
    bare = write_template(tmp_path / "bare.dcm", region=False)
    code, _, err = _run(capsys, "--frames", frames, "--template", bare, "--out", out)
    _one_line_error(code, err, "bare.dcm", "--spacing")
    code, _, err = _run(capsys, "--frames", frames, "--template", bare, "--out", out,
                        "--spacing", "0.2")
    _one_line_error(code, err, "--spacing", "two numbers")
    code, stdout, err = _run(capsys, "--frames", frames, "--template", bare, "--out", out,
                             "--spacing", "0.3,0.4")
    assert code == 0, err
    ds = pydicom.dcmread(next(out.glob("*/1.dcm")))
    region = ds.SequenceOfUltrasoundRegions[0]
    assert (region.PhysicalDeltaX, region.PhysicalDeltaY) == pytest.approx((0.03, 0.04))


def test_bad_options_are_one_line(capsys, case):
    frames, template, out, _ = case
    code, _, err = _run(capsys, "--frames", frames, "--template", template, "--out", out,
                        "--send", "localhost")
    _one_line_error(code, err, "--send", "HOST:PORT")
    code, _, err = _run(capsys, "--frames", out / "nope", "--template", template, "--out", out)
    _one_line_error(code, err, "--frames", "no such folder")


def test_watch_picks_up_frames_added_while_it_runs(capsys, case, rng):
    frames, template, out, _ = case
    result = {}

    def run():
        result["code"] = main(["archive", "--frames", str(frames), "--template", str(template),
                               "--out", str(out), "--watch", "--poll", "0.05",
                               "--stop-after", "7"])

    worker = threading.Thread(target=run)
    worker.start()
    added = []
    for i in range(3):
        time.sleep(0.3)
        added.append(f"g{i}.png")
        _frame(frames / added[-1], rng)
    worker.join(20)
    assert not worker.is_alive()
    stdout, err = capsys.readouterr()
    assert result["code"] == 0, err
    assert "archived 7 frames" in stdout
    names = [line for line in (out / STATE_NAME).read_text().splitlines() if '"archived"' in line]
    assert len(names) == 7 and all(any(a in line for line in names) for a in added)
