"""Seed 003's image archiving module: frames to DICOM, the journal, C-STORE on loopback."""

import datetime as dt
import json
import os
import threading
import time

import cv2
import numpy as np
import pydicom
import pytest
import SimpleITK as sitk

from calib.bench.archive import write_template
from calib.io.dicom_archive import STATE_NAME, FrameArchive, natural_key, run_archive
from calib.io.dicom_frames import (
    US_IMAGE_STORAGE,
    frame_time,
    read_frame,
    read_template,
    template_spacing,
)
from calib.io.dicom_send import CStoreSender, parse_node
from calib.io.errors import FileFormatError
from calib.sim.dicom_node import StorageNode, free_port

SIZE = (64, 48)  # columns, rows
SPACING = (0.25, 0.3)


@pytest.fixture
def template(tmp_path):
    return write_template(tmp_path / "template.dcm", SPACING, SIZE)


def _grey(rng):
    return rng.integers(0, 256, (SIZE[1], SIZE[0]), dtype=np.uint8)


def _frames(folder, rng, n=4, suffix=".png", colour=False):
    folder.mkdir(exist_ok=True)
    written = {}
    for i in range(n):
        image = _grey(rng)
        if colour:
            image = np.dstack([image, np.roll(image, 3, 1), 255 - image])
        path = folder / f"frame_{i}{suffix}"
        cv2.imwrite(str(path), image)
        written[path.name] = image
    return written


def _read_all(out):
    files = sorted(out.glob("*/*.dcm"), key=lambda p: int(p.stem))
    return [pydicom.dcmread(f) for f in files]


def test_png_frames_become_us_images_with_the_templates_tags(tmp_path, template, rng):
    src = _frames(tmp_path / "frames", rng, n=3)
    with FrameArchive(tmp_path / "out", tmp_path / "frames", template) as archive:
        assert archive.spacing_mm == pytest.approx(SPACING)
        assert run_archive(archive) == (3, 0)
    t = pydicom.dcmread(template)
    dss = _read_all(tmp_path / "out")
    assert [d.InstanceNumber for d in dss] == [1, 2, 3]
    assert len({d.SOPInstanceUID for d in dss}) == 3
    assert len({d.SeriesInstanceUID for d in dss}) == 1 and dss[0].SeriesInstanceUID != \
        t.SeriesInstanceUID
    for name, ds in zip(sorted(src), dss, strict=True):
        assert ds.file_meta.TransferSyntaxUID == pydicom.uid.ExplicitVRLittleEndian
        assert ds.SOPClassUID == US_IMAGE_STORAGE == ds.file_meta.MediaStorageSOPClassUID
        for kw in ("PatientName", "PatientID", "PatientBirthDate", "PatientSex",
                   "StudyInstanceUID", "StudyID", "AccessionNumber", "StudyDate",
                   "Manufacturer", "ManufacturerModelName", "InstitutionName", "StationName"):
            assert ds[kw].value == t[kw].value, kw
        assert ds.PhotometricInterpretation == "MONOCHROME2" and ds.SamplesPerPixel == 1
        np.testing.assert_array_equal(ds.pixel_array, src[name])  # PNG: exact
        assert "LossyImageCompression" not in ds
        region = ds.SequenceOfUltrasoundRegions[0]
        assert (region.PhysicalUnitsXDirection, region.PhysicalUnitsYDirection) == (3, 3)
        assert region.PhysicalDeltaX == pytest.approx(SPACING[0] / 10)
        assert region.PhysicalDeltaY == pytest.approx(SPACING[1] / 10)
        assert (region.RegionLocationMinX0, region.RegionLocationMinY0,
                region.RegionLocationMaxX1, region.RegionLocationMaxY1) == \
            (0, 0, SIZE[0] - 1, SIZE[1] - 1)
        assert name in ds.DerivationDescription
    image = sitk.ReadImage(str(next((tmp_path / "out").glob("*/1.dcm"))))
    assert image.GetSize()[:2] == SIZE
    assert image.GetSpacing()[:2] == pytest.approx(SPACING)


def test_jpgs_match_what_opencv_decodes_grey_and_colour(tmp_path, template, rng):
    _frames(tmp_path / "grey", rng, n=2, suffix=".jpg")
    _frames(tmp_path / "colour", rng, n=2, suffix=".jpg", colour=True)
    for kind in ("grey", "colour"):
        with FrameArchive(tmp_path / f"out-{kind}", tmp_path / kind, template) as archive:
            run_archive(archive)
        for ds in _read_all(tmp_path / f"out-{kind}"):
            src = tmp_path / kind / ds.DerivationDescription.split("(")[-1].rstrip(")")
            decoded = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
            assert ds.LossyImageCompression == "01"
            if kind == "grey":
                assert ds.PhotometricInterpretation == "MONOCHROME2"
                np.testing.assert_array_equal(ds.pixel_array, decoded)
            else:
                assert ds.PhotometricInterpretation == "RGB" and ds.PlanarConfiguration == 0
                np.testing.assert_array_equal(ds.pixel_array, decoded[:, :, ::-1])


def test_a_colour_jpg_of_grey_content_is_stored_grey(tmp_path, rng):
    grey = _grey(rng)
    path = tmp_path / "g.jpg"
    cv2.imwrite(str(path), cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR))
    decoded = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert decoded.ndim == 3
    np.testing.assert_array_equal(read_frame(path), decoded[:, :, 0])
    assert read_frame(path, "rgb").shape == (*grey.shape, 3)


def test_spacing_from_the_option_the_region_or_refused(tmp_path, template, rng):
    _frames(tmp_path / "frames", rng, n=1)
    assert template_spacing(read_template(template)) == pytest.approx(SPACING)
    with FrameArchive(tmp_path / "a", tmp_path / "frames", template,
                      spacing_mm=(0.5, 0.6)) as archive:
        run_archive(archive)
    region = _read_all(tmp_path / "a")[0].SequenceOfUltrasoundRegions[0]
    assert (region.PhysicalDeltaX, region.PhysicalDeltaY) == pytest.approx((0.05, 0.06))
    bare = write_template(tmp_path / "bare.dcm", region=False)
    with pytest.raises(ValueError, match="--spacing"):
        FrameArchive(tmp_path / "b", tmp_path / "frames", bare)
    assert not (tmp_path / "b").exists()


def test_a_template_that_is_not_dicom_is_refused(tmp_path):
    bad = tmp_path / "t.dcm"
    bad.write_text("not DICOM at all\n")
    with pytest.raises(FileFormatError, match="t.dcm: not a DICOM file") as err:
        read_template(bad)
    assert "\n" not in str(err.value)
    with pytest.raises(FileFormatError, match="no such file"):
        read_template(tmp_path / "missing.dcm")


def test_a_corrupt_frame_is_skipped_once_and_the_rest_archived(tmp_path, template, rng):
    src = _frames(tmp_path / "frames", rng, n=3, suffix=".jpg")
    good = (tmp_path / "frames" / "frame_0.jpg").read_bytes()
    (tmp_path / "frames" / "frame_1.jpg").write_bytes(good[: len(good) // 2])  # truncated
    (tmp_path / "frames" / "frame_3.jpg").write_bytes(good[:20] + b"x" * 500 + good[-2:])
    results = []
    with FrameArchive(tmp_path / "out", tmp_path / "frames", template) as archive:
        assert run_archive(archive, on_result=results.append) == (2, 2)
    errors = [r.error for r in results if r.error]
    assert len(errors) == 2 and all("\n" not in e for e in errors)
    assert "frame_1.jpg: corrupt or truncated JPG" in errors[0]
    assert "frame_3.jpg: corrupt JPG" in errors[1]
    assert len(_read_all(tmp_path / "out")) == 2 == len(src) - 1
    with FrameArchive(tmp_path / "out", tmp_path / "frames", template) as archive:
        assert run_archive(archive) == (0, 0)  # neither redone nor re-reported


def test_a_restart_takes_only_the_new_frames_in_name_order(tmp_path, template, rng):
    frames = tmp_path / "frames"
    _frames(frames, rng, n=2)
    with FrameArchive(tmp_path / "out", frames, template) as archive:
        run_archive(archive)
        first = archive.series_uid
    for name in ("frame_10.png", "frame_9.png"):
        cv2.imwrite(str(frames / name), _grey(rng))
    taken = []
    with FrameArchive(tmp_path / "out", frames, template) as archive:
        run_archive(archive, on_result=taken.append)
        assert archive.series_uid != first
    assert [r.frame.name for r in taken] == ["frame_9.png", "frame_10.png"]
    lines = (tmp_path / "out" / STATE_NAME).read_text().splitlines()
    events = [json.loads(line)["event"] for line in lines]
    assert events.count("archived") == 4 and events.count("series") == 2
    assert sorted(["f10", "f2", "f1"], key=natural_key) == ["f1", "f2", "f10"]


def test_the_journal_survives_a_torn_line_and_refuses_a_second_user(tmp_path, template, rng):
    frames = tmp_path / "frames"
    _frames(frames, rng, n=2)
    with FrameArchive(tmp_path / "out", frames, template) as archive:
        run_archive(archive)
    with open(tmp_path / "out" / STATE_NAME, "a") as fh:
        fh.write('{"event": "archived", "fra')  # a crash while appending
    cv2.imwrite(str(frames / "frame_7.png"), _grey(rng))
    with FrameArchive(tmp_path / "out", frames, template) as archive:
        assert archive.state.unreadable_lines == 1
        with pytest.raises(ValueError, match="another usnav archive"):
            FrameArchive(tmp_path / "out", frames, template)
        assert run_archive(archive) == (1, 0)
    with FrameArchive(tmp_path / "out", frames, template) as archive:
        assert archive.state.unreadable_lines == 1 and len(archive.state.files) == 3
    other = tmp_path / "other"
    other.mkdir()
    with pytest.raises(ValueError, match="holds the frames of"):
        FrameArchive(tmp_path / "out", other, template)


def test_frame_time_from_the_name_else_the_modification_time(tmp_path):
    named = tmp_path / "us_20250312T101530.250.jpg"
    named.write_bytes(b"")
    when = frame_time(named)
    assert when.replace(tzinfo=None) == dt.datetime(2025, 3, 12, 10, 15, 30, 250000)
    plain = tmp_path / "frame_000123.jpg"
    plain.write_bytes(b"")
    os.utime(plain, (1_700_000_000.5, 1_700_000_000.5))
    assert frame_time(plain).timestamp() == pytest.approx(1_700_000_000.5)


def test_parse_node():
    assert parse_node("127.0.0.1:104").key() == "127.0.0.1:104:ANY-SCP"
    assert parse_node("pacs:11112:STORE").aet == "STORE"
    for bad in ("pacs", "pacs:x", "pacs:0", ":104", "h:104:" + "A" * 17):
        with pytest.raises(ValueError, match="--send"):
            parse_node(bad)


def _send_all(archive, node_key, sender):
    for f in archive.unsent(node_key):
        sender.put(f)


def test_frames_arrive_at_the_node_as_archived(tmp_path, template, rng):
    src = _frames(tmp_path / "frames", rng, n=3)
    with StorageNode() as node, FrameArchive(tmp_path / "out", tmp_path / "frames",
                                             template) as archive:
        sender = CStoreSender(parse_node(node.address),
                              lambda p: archive.mark_sent(p, node.address)).start()
        run_archive(archive, sender=sender)
        assert sender.drain(20)
        assert sender.close() == 0
        assert archive.unsent(node.address) == []
        received = list(node.received)
    t = pydicom.dcmread(template)
    assert [d.InstanceNumber for d in received] == [1, 2, 3]
    for name, ds in zip(sorted(src), received, strict=True):
        np.testing.assert_array_equal(ds.pixel_array, src[name])
        assert ds.PatientID == t.PatientID and ds.StudyInstanceUID == t.StudyInstanceUID
        assert ds.SOPClassUID == US_IMAGE_STORAGE


def test_a_node_that_comes_up_late_gets_every_frame_once(tmp_path, template, rng):
    _frames(tmp_path / "frames", rng, n=5)
    node = StorageNode(port=free_port())
    messages = []
    with FrameArchive(tmp_path / "out", tmp_path / "frames", template) as archive:
        sender = CStoreSender(parse_node(node.address),
                              lambda p: archive.mark_sent(p, node.address),
                              on_message=messages.append, timeout_s=2).start()
        timer = threading.Timer(2.0, node.start)
        timer.start()
        try:
            run_archive(archive, sender=sender)
            assert sender.queued == 5  # nobody there yet: all queued
            assert sender.drain(25)
            assert sender.close() == 0
        finally:
            timer.join()
            node.stop()
    uids = [d.SOPInstanceUID for d in node.received]
    assert len(uids) == 5 == len(set(uids))
    assert any("node down" in m for m in messages) and any("established" in m for m in messages)


def test_unacknowledged_frames_stay_queued_for_the_next_run(tmp_path, template, rng):
    _frames(tmp_path / "frames", rng, n=3)
    node = StorageNode(port=free_port())
    with FrameArchive(tmp_path / "out", tmp_path / "frames", template) as archive:
        sender = CStoreSender(parse_node(node.address),
                              lambda p: archive.mark_sent(p, node.address)).start()
        run_archive(archive, sender=sender)
        assert sender.close(0.5) == 3  # down the whole run
    with node, FrameArchive(tmp_path / "out", tmp_path / "frames", template) as archive:
        assert len(archive.unsent(node.address)) == 3
        sender = CStoreSender(parse_node(node.address),
                              lambda p: archive.mark_sent(p, node.address)).start()
        _send_all(archive, node.address, sender)
        assert run_archive(archive, sender=sender) == (0, 0)
        assert sender.drain(20) and sender.close() == 0
        assert archive.unsent(node.address) == []
    assert sorted(d.InstanceNumber for d in node.received) == [1, 2, 3]


def test_a_refusing_node_leaves_the_frame_unsent(tmp_path, template, rng):
    _frames(tmp_path / "frames", rng, n=1)
    messages = []
    with StorageNode(refuse=0xA700) as node, FrameArchive(
            tmp_path / "out", tmp_path / "frames", template) as archive:
        sender = CStoreSender(parse_node(node.address),
                              lambda p: archive.mark_sent(p, node.address),
                              on_message=messages.append, refusals=2).start()
        run_archive(archive, sender=sender)
        assert sender.drain(20)
        sender.close()
        assert len(sender.refused) == 1 and len(archive.unsent(node.address)) == 1
    assert any("0xA700" in m for m in messages)


def test_watch_waits_for_a_frame_still_being_written(tmp_path, template, rng):
    frames = tmp_path / "frames"
    frames.mkdir()
    ok, buf = cv2.imencode(".jpg", _grey(rng))
    data = buf.tobytes()
    (frames / "a.jpg").write_bytes(data[: len(data) // 2])  # the grabber is still writing
    stop = threading.Event()
    taken = []
    with FrameArchive(tmp_path / "out", frames, template, settle_s=0.3) as archive:
        worker = threading.Thread(target=run_archive, args=(archive,), kwargs={
            "watch": True, "poll_s": 0.05, "on_result": taken.append, "stop": stop,
            "stop_after": 1})
        worker.start()
        time.sleep(0.15)
        (frames / "a.jpg").write_bytes(data)  # finished
        worker.join(10)
        stop.set()
    assert [r.error for r in taken] == [None]
