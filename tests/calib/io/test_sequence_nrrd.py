"""PLUS's NRRD sequence layout: what we write, what pynrrd sees, PLUS's files read and rewritten."""

import gzip
import os
import zlib

import nrrd
import numpy as np
import pytest

from calib.io import TrackedSequence, describe_file, read_sequence, write_sequence
from calib.io.sequence_header import _fmt

# A PLUS .seq.nrrd as vtkIGSIONrrdSequenceIO writes it, written here by hand: 3 frames of
# 8x6 uint8. Field order, the 40-character kinds/sizes lines, ":=" key/values, per-frame
# fields in name order then Status, six-decimal timestamps are all PLUS's.
PLUS_HEADER = (
    "NRRD0004\n"
    "# Complete NRRD file format specification at:\n"
    "# http://teem.sourceforge.net/nrrd/format.html\n"
    "dimension: 3\n"
    "encoding: {encoding}\n"
    "endian: little\n"
    "kinds: domain domain                list\n"
    "sizes: 8 6                             3\n"
    "space dimension: 2\n"
    "space directions: (0.085,0) (0,0.085) none\n"
    "space origin: (0,0)\n"
    "type: uint8\n"
    "ultrasound image orientation:=MF\n"
    "ultrasound image type:=BRIGHTNESS\n"
    "Seq_Frame0000_FrameNumber:=41\n"
    "Seq_Frame0000_ProbeToTrackerTransform:=0.998629 -0.052336 0 10.5 0.052336 0.998629 0 "
    "-190.886 0 0 1 -1949.07 0 0 0 1\n"
    "Seq_Frame0000_ProbeToTrackerTransformStatus:=OK\n"
    "Seq_Frame0000_ReferenceToTrackerTransform:=1 -8.43482e-05 0.000190641 0.370779 "
    "8.39344e-05 1 0.000146179 0.316166 -0.00019069 -0.000146138 1 -0.0640528 0 0 0 1\n"
    "Seq_Frame0000_ReferenceToTrackerTransformStatus:=OK\n"
    "Seq_Frame0000_Timestamp:=345.627957\n"
    "Seq_Frame0000_UnfilteredTimestamp:=345.630012\n"
    "Seq_Frame0000_Status:=OK\n"
    "Seq_Frame0001_FrameNumber:=42\n"
    "Seq_Frame0001_ProbeToTrackerTransform:=0.99863 -0.052336 0 10.75 0.052336 0.99863 0 "
    "-190.8 0 0 1 -1948.58 0 0 0 1\n"
    "Seq_Frame0001_ProbeToTrackerTransformStatus:=OK\n"
    "Seq_Frame0001_ReferenceToTrackerTransform:=1 0 0 0.25 0 1 0 0.5 0 0 1 -0.0625 0 0 0 1\n"
    "Seq_Frame0001_ReferenceToTrackerTransformStatus:=INVALID\n"
    "Seq_Frame0001_Timestamp:=345.706100\n"
    "Seq_Frame0001_UnfilteredTimestamp:=345.709870\n"
    "Seq_Frame0001_Status:=OK\n"
    "Seq_Frame0002_FrameNumber:=43\n"
    "Seq_Frame0002_ProbeToTrackerTransform:=1 0 0 11 0 1 0 -190.75 0 0 1 -1948 0 0 0 1\n"
    "Seq_Frame0002_ProbeToTrackerTransformStatus:=INVALID\n"
    "Seq_Frame0002_ReferenceToTrackerTransform:=1 0 0 0.25 0 1 0 0.5 0 0 1 -0.0625 0 0 0 1\n"
    "Seq_Frame0002_ReferenceToTrackerTransformStatus:=OK\n"
    "Seq_Frame0002_Timestamp:=345.863471\n"
    "Seq_Frame0002_UnfilteredTimestamp:=345.865000\n"
    "Seq_Frame0002_Status:=INVALID\n"
    "\n"
)
PLUS_FRAMES = np.random.default_rng(7).integers(0, 256, (3, 6, 8), dtype=np.uint8)


def _gz(data: bytes) -> bytes:
    """gzip as PLUS's gzwrite makes it: zlib's default level, gzip wrapper."""
    z = zlib.compressobj(6, zlib.DEFLATED, 31)
    return z.compress(data) + z.flush()


def write_plus_fixture(path, compress=True):
    header = PLUS_HEADER.format(encoding="gz" if compress else "raw").encode("ascii")
    data = PLUS_FRAMES.tobytes()
    path.write_bytes(header + (_gz(data) if compress else data))
    return path


def _header_text(path) -> str:
    data = path.read_bytes()
    return data[: data.index(b"\n\n") + 2].decode("utf-8")


def _pixels(path) -> bytes:
    data = path.read_bytes()
    body = data[data.index(b"\n\n") + 2 :]
    return gzip.decompress(body) if b"\nencoding: gz\n" in data[: len(data) - len(body)] else body


def _plus_sequence(n=4, components=None) -> TrackedSequence:
    rng = np.random.default_rng(3)
    shape = (n, 6, 7) if components is None else (n, 6, 7, components)
    probe = np.tile(np.eye(4), (n, 1, 1))
    probe[:, :3, 3] = rng.normal(size=(n, 3)) * 100
    status = ["OK"] * (n - 1) + ["INVALID"]
    return TrackedSequence(
        frames=rng.integers(0, 256, shape, dtype=np.uint8),
        spacing=(0.1, 0.2),
        origin=(1.5, -2.25, 0.0),
        timestamps=12.0 + 0.05 * np.arange(n),
        transforms={"ProbeToTrackerTransform": probe},
        statuses={"ProbeToTrackerTransform": status},
        frame_fields={"FrameNumber": [str(7 + i) for i in range(n)], "ImageStatus": ["OK"] * n},
        header={"UltrasoundImageOrientation": "MFA", "UltrasoundImageType": "BRIGHTNESS"},
    )


# ---- what we write ------------------------------------------------------------------------


def test_written_header_is_plus_layout(tmp_path):
    path = tmp_path / "rec.seq.nrrd"
    write_sequence(path, _plus_sequence())
    lines = _header_text(path).splitlines()
    assert lines[:14] == [
        "NRRD0004",
        "# Complete NRRD file format specification at:",
        "# http://teem.sourceforge.net/nrrd/format.html",
        "dimension: 3",
        "encoding: gz",
        "endian: little",
        "kinds: domain domain                list",
        "sizes: 7 6                             4",
        "space dimension: 2",
        "space directions: (0.1,0) (0,0.2) none",
        "space origin: (1.5,-2.25)",
        "type: uint8",
        "ultrasound image orientation:=MFA",
        "ultrasound image type:=BRIGHTNESS",
    ]
    assert lines[14:20] == [
        "Seq_Frame0000_FrameNumber:=7",
        "Seq_Frame0000_ProbeToTrackerTransform:=" + " ".join(
            _fmt(v) for v in _plus_sequence().transforms["ProbeToTrackerTransform"][0].ravel()
        ),
        "Seq_Frame0000_ProbeToTrackerTransformStatus:=OK",
        "Seq_Frame0000_Timestamp:=12.000000",
        "Seq_Frame0000_Status:=OK",
        "Seq_Frame0001_FrameNumber:=8",
    ]
    assert "Seq_Frame0003_ProbeToTrackerTransformStatus:=INVALID" in lines
    assert not any(ln.startswith(("space:", "UltrasoundImage", "Seq_Frame0000_ImageStatus"))
                   for ln in lines)


@pytest.mark.parametrize("compress", [True, False])
@pytest.mark.parametrize("suffix", [".seq.nrrd", ".igs.nrrd", ".nrrd"])
def test_pynrrd_reads_our_file(tmp_path, compress, suffix):
    """An independent reader sees PLUS's layout, the custom fields and the frames."""
    seq = _plus_sequence()
    path = tmp_path / f"rec{suffix}"
    write_sequence(path, seq, compress=compress)
    data, h = nrrd.read(str(path), index_order="C")
    assert h["encoding"] == ("gz" if compress else "raw")
    assert h["dimension"] == 3
    assert h["kinds"] == ["domain", "domain", "list"]
    assert h["sizes"].tolist() == [7, 6, 4]
    assert h["space dimension"] == 2
    assert "space" not in h
    directions = h["space directions"]
    assert directions[:2].tolist() == [[0.1, 0.0], [0.0, 0.2]]
    assert np.isnan(directions[2]).all()  # pynrrd's "none"
    assert h["space origin"].tolist() == [1.5, -2.25]
    assert h["type"] == "uint8"
    assert h["ultrasound image orientation"] == "MFA"
    assert h["ultrasound image type"] == "BRIGHTNESS"
    assert h["Seq_Frame0002_Timestamp"] == "12.100000"
    assert h["Seq_Frame0003_ProbeToTrackerTransformStatus"] == "INVALID"
    assert h["Seq_Frame0001_Status"] == "OK"
    assert data.dtype == np.uint8 and data.shape == (4, 6, 7)
    assert np.array_equal(data, seq.frames)


def test_pynrrd_reads_vector_frames(tmp_path):
    seq = _plus_sequence(n=5, components=3)
    write_sequence(tmp_path / "rgb.seq.nrrd", seq)
    data, h = nrrd.read(str(tmp_path / "rgb.seq.nrrd"), index_order="C")
    assert h["dimension"] == 4
    assert h["kinds"] == ["vector", "domain", "domain", "list"]
    assert h["sizes"].tolist() == [3, 7, 6, 5]
    d = h["space directions"]
    assert np.isnan(d[0]).all() and np.isnan(d[3]).all()
    assert d[1:3].tolist() == [[0.1, 0.0], [0.0, 0.2]]
    assert np.array_equal(data, seq.frames)  # (5, 6, 7, 3)
    lines = _header_text(tmp_path / "rgb.seq.nrrd").splitlines()
    assert "kinds: vector domain domain         list" in lines
    assert "space directions: none (0.1,0) (0,0.2) none" in lines


@pytest.mark.parametrize("dtype", [np.uint16, np.int16, np.float32, np.float64])
def test_pixel_types(tmp_path, same_sequence, dtype):
    seq = _plus_sequence()
    seq.frames = (seq.frames.astype(np.float64) * 3.5).astype(dtype)
    write_sequence(tmp_path / "t.seq.nrrd", seq)
    data, h = nrrd.read(str(tmp_path / "t.seq.nrrd"), index_order="C")
    assert data.dtype == dtype and np.array_equal(data, seq.frames)
    same_sequence(seq, read_sequence(tmp_path / "t.seq.nrrd"))


@pytest.mark.parametrize("compress", [True, False])
def test_round_trip_is_lossless(tmp_path, same_sequence, compress):
    seq = _plus_sequence()
    write_sequence(tmp_path / "r.seq.nrrd", seq, compress=compress)
    back = read_sequence(tmp_path / "r.seq.nrrd")
    same_sequence(seq, back)
    assert back.header == {"UltrasoundImageOrientation": "MFA", "UltrasoundImageType": "BRIGHTNESS"}
    assert back.frame_fields["ImageStatus"] == ["OK"] * 4
    assert back.statuses["ProbeToTrackerTransform"].tolist() == ["OK", "OK", "OK", "INVALID"]


def test_one_frame_keeps_its_list_axis(tmp_path, same_sequence):
    seq = _plus_sequence(n=1)
    write_sequence(tmp_path / "one.seq.nrrd", seq)
    data, h = nrrd.read(str(tmp_path / "one.seq.nrrd"), index_order="C")
    assert h["kinds"] == ["domain", "domain", "list"] and h["sizes"].tolist() == [7, 6, 1]
    assert np.array_equal(data.reshape(seq.frames.shape), seq.frames)
    same_sequence(seq, read_sequence(tmp_path / "one.seq.nrrd"))


def test_timestamps_keep_plus_decimals_only_when_exact(tmp_path):
    seq = _plus_sequence(n=3)
    seq.timestamps = np.array([345.7061, 0.1 + 0.2, 1e13])
    write_sequence(tmp_path / "t.seq.nrrd", seq)
    lines = _header_text(tmp_path / "t.seq.nrrd").splitlines()
    assert "Seq_Frame0000_Timestamp:=345.706100" in lines
    assert "Seq_Frame0001_Timestamp:=0.30000000000000004" in lines
    assert "Seq_Frame0002_Timestamp:=10000000000000" in lines
    assert read_sequence(tmp_path / "t.seq.nrrd").timestamps.tolist() == seq.timestamps.tolist()


def test_what_the_layout_cannot_hold_is_refused(tmp_path):
    seq = _plus_sequence()
    seq.origin = (1.5, -2.25, 3.0)
    with pytest.raises(ValueError, match=r"origin: z = 3\.0.*2D origin"):
        write_sequence(tmp_path / "z.seq.nrrd", seq)
    seq = _plus_sequence()
    seq.frame_fields["Status"] = ["x"] * 4
    with pytest.raises(ValueError, match=r"frame_fields\['Status'\]: an NRRD sequence keeps"):
        write_sequence(tmp_path / "s.seq.nrrd", seq)
    seq = _plus_sequence()
    seq.frames = seq.frames.astype(np.float16)
    with pytest.raises(ValueError, match="pixel type float16 cannot be written to NRRD"):
        write_sequence(tmp_path / "h.seq.nrrd", seq)
    assert os.listdir(tmp_path) == []


def test_mha_keeps_its_own_names_through_nrrd(tmp_path):
    """.igs.mha -> .seq.nrrd -> .igs.mha: ImageStatus, UltrasoundImage* come back as they were."""
    write_sequence(tmp_path / "a.igs.mha", _plus_sequence())
    write_sequence(tmp_path / "b.seq.nrrd", read_sequence(tmp_path / "a.igs.mha"))
    write_sequence(tmp_path / "c.igs.mha", read_sequence(tmp_path / "b.seq.nrrd"))
    a, c = ((tmp_path / n).read_bytes() for n in ("a.igs.mha", "c.igs.mha"))
    assert a.split(b"ElementDataFile")[0] == c.split(b"ElementDataFile")[0]
    assert b"Seq_Frame0000_ImageStatus = OK" in a and b"UltrasoundImageType = BRIGHTNESS" in a


# ---- PLUS's own layout, read and rewritten ------------------------------------------------


def test_plus_fixture_is_plus_shaped():
    lines = PLUS_HEADER.splitlines()
    assert all(len(ln) == 40 for ln in lines if ln.startswith(("kinds:", "sizes:")))


@pytest.mark.parametrize("compress", [True, False])
def test_plus_file_reads_with_every_field(tmp_path, compress):
    seq = read_sequence(write_plus_fixture(tmp_path / "plus.seq.nrrd", compress))
    assert np.array_equal(seq.frames, PLUS_FRAMES)
    assert seq.spacing == (0.085, 0.085) and seq.origin == (0.0, 0.0, 0.0)
    assert seq.header == {"UltrasoundImageOrientation": "MF", "UltrasoundImageType": "BRIGHTNESS"}
    assert seq.timestamps.tolist() == [345.627957, 345.7061, 345.863471]
    assert seq.statuses["ProbeToTrackerTransform"].tolist() == ["OK", "OK", "INVALID"]
    assert seq.statuses["ReferenceToTrackerTransform"].tolist() == ["OK", "INVALID", "OK"]
    assert seq.transforms["ReferenceToTrackerTransform"][0, 0, 1] == -8.43482e-05
    assert seq.transforms["ProbeToTrackerTransform"][2, 1, 3] == -190.75
    assert seq.frame_fields == {
        "FrameNumber": ["41", "42", "43"],
        "ImageStatus": ["OK", "OK", "INVALID"],
        "UnfilteredTimestamp": ["345.630012", "345.709870", "345.865000"],
    }


def test_plus_file_is_described_as_scalar_frames(tmp_path):
    """ITK reads the list axis as pixel components; the summary still says scalar frames."""
    text = describe_file(write_plus_fixture(tmp_path / "plus.seq.nrrd"))
    assert "3 frames of 8×6 (cols×rows), 8-bit unsigned integer\n" in text
    assert "vector" not in text
    assert "UltrasoundImageOrientation: MF" in text and "UltrasoundImageType: BRIGHTNESS" in text


@pytest.mark.parametrize("compress", [True, False])
def test_plus_file_is_rewritten_byte_for_byte(tmp_path, compress):
    src = write_plus_fixture(tmp_path / "plus.seq.nrrd", compress)
    write_sequence(tmp_path / "again.seq.nrrd", read_sequence(src), compress=compress)
    assert _header_text(tmp_path / "again.seq.nrrd") == _header_text(src)
    assert _pixels(tmp_path / "again.seq.nrrd") == PLUS_FRAMES.tobytes()
    # same zlib settings as PLUS's gzwrite: here the whole file is the same
    assert (tmp_path / "again.seq.nrrd").read_bytes() == src.read_bytes()


def test_plus_windows_exponents_are_the_one_difference(tmp_path):
    """PLUS built on Windows prints 3-digit exponents; the number survives, its text shortens."""
    src = tmp_path / "win.seq.nrrd"
    text = PLUS_HEADER.format(encoding="raw").replace("e-05 ", "e-005 ")
    src.write_bytes(text.encode() + PLUS_FRAMES.tobytes())
    write_sequence(tmp_path / "again.seq.nrrd", read_sequence(src), compress=False)
    old = _header_text(src).splitlines()
    new = _header_text(tmp_path / "again.seq.nrrd").splitlines()
    differ = [(a, b) for a, b in zip(old, new, strict=True) if a != b]
    assert len(differ) == 1 and differ[0][0].replace("e-005", "e-05") == differ[0][1]


# ---- real recordings ----------------------------------------------------------------------

# PLUS's own conversion of NwirePhantomFreehand.igs.mha to NRRD (PlusLibData
# TestImages/NwirePhantomFreehand.igs.nrrd) begins with these lines.
PLUS_NWIRE_NRRD_LINES = [
    "dimension: 3",
    "encoding: gz",
    "endian: little",
    "kinds: domain domain                list",
    "sizes: 820 616                        97",
    "space dimension: 2",
    "space directions: (1,0) (0,1) none",
    "space origin: (0,0)",
    "type: uint8",
    "ultrasound image orientation:=MFA",
]
PLUS_NWIRE_FRAME_LINES = [
    "Seq_Frame0000_ProbeToTrackerTransform:=0.956683 -0.263308 0.124204 -190.886 0.269031 "
    "0.962616 -0.0315089 -98.0911 -0.111264 0.0635588 0.991756 -1949.07 0 0 0 1",
    "Seq_Frame0000_ProbeToTrackerTransformStatus:=OK",
    "Seq_Frame0000_StylusToTrackerTransformStatus:=INVALID",
    "Seq_Frame0000_Timestamp:=345.627957",
    "Seq_Frame0000_Status:=OK",
    "Seq_Frame0001_Timestamp:=345.706100",
]


@pytest.mark.realdata
def test_real_recording_converts_to_plus_layout(shared_data, tmp_path, same_sequence):
    src = shared_data / "plus-nwire-freehand" / "NwirePhantomFreehand.igs.mha"
    if not src.is_file():
        pytest.skip(f"{src} is absent")
    seq = read_sequence(src)
    out = tmp_path / "NwirePhantomFreehand.igs.nrrd"
    write_sequence(out, seq)
    lines = _header_text(out).splitlines()
    assert lines[3:13] == PLUS_NWIRE_NRRD_LINES
    assert set(PLUS_NWIRE_FRAME_LINES) <= set(lines)
    data, h = nrrd.read(str(out), index_order="C")
    assert h["kinds"] == ["domain", "domain", "list"] and h["space dimension"] == 2
    assert np.array_equal(data, seq.frames)
    same_sequence(seq, read_sequence(out))


@pytest.mark.realdata
def test_real_plus_nrrd_files_round_trip(shared_data, tmp_path, same_sequence):
    """Any PLUS-written .seq.nrrd/.igs.nrrd beside the project reads and round-trips."""
    found = sorted(p for s in ("*.seq.nrrd", "*.igs.nrrd") for p in shared_data.rglob(s))
    if not found:
        pytest.skip(f"no PLUS .seq.nrrd or .igs.nrrd in {shared_data}")
    for src in found:
        seq = read_sequence(src)
        out = tmp_path / src.name
        write_sequence(out, seq)
        same_sequence(seq, read_sequence(out))
        assert set(nrrd.read_header(str(out))) <= set(nrrd.read_header(str(src))) | {"Kinds"}
