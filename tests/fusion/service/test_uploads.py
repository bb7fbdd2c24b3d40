"""Uploaded frames under attack: detached data files, bombs, deep JSON, mirrored and RGB images."""

import http.client
import json
import subprocess
import sys
import uuid
import zlib
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from calib import transforms as tf
from fusion.phantoms.service_case import SMALL_SEARCH, cached_service_case
from fusion.service import RegistrationService, load_session
from fusion.service import protocol as p
from fusion.service.client import RecordingClient
from fusion.service.http_api import MAX_JSON_DEPTH, HTTPError, parse_pose, read_upload_image
from fusion.service.upload import MAX_HEADER_BYTES

CASE = dict(seed=3, size="small", poses=3, n_frames=4, rate_hz=2.5, phantom_plan=False,
            settings={"registration": SMALL_SEARCH})
ROOT = Path(__file__).resolve().parents[3]


def _sitk_bytes(tmp_path, arr, suffix, spacing=(0.3, 0.4), direction=None, vector=False,
                compress=False):
    image = sitk.GetImageFromArray(arr, isVector=vector)
    image.SetSpacing(spacing)
    if direction is not None:
        image.SetDirection(direction)
    path = tmp_path / f"upload-{uuid.uuid4().hex[:8]}{suffix}"
    sitk.WriteImage(image, str(path), useCompression=compress)
    return path.read_bytes()


def _refused(data, *needles, code=400, size=None):
    with pytest.raises(HTTPError) as err:
        read_upload_image(data, size)
    message = err.value.message
    assert err.value.code == code and len(message.splitlines()) == 1, message
    assert message.startswith("image: ")
    for needle in needles:
        assert needle in message, message
    return message


def _mha_header(cols, rows, extra="", data_file="LOCAL", etype="MET_UCHAR", compressed=False):
    return (f"ObjectType = Image\nNDims = 2\nBinaryData = True\nBinaryDataByteOrderMSB = False\n"
            f"CompressedData = {compressed}\nDimSize = {cols} {rows}\n"
            f"ElementSpacing = 0.3 0.4\nElementType = {etype}\n{extra}"
            f"ElementDataFile = {data_file}\n").encode()


# ---- defect 1: no upload reads a file of the server ---------------------------------------------


def test_no_header_trick_makes_the_reader_open_a_file(tmp_path):
    cols, rows = 8, 6
    secret = tmp_path / "secret.raw"
    secret.write_bytes(bytes(range(cols * rows)))  # exactly the bytes a 8×6 uint8 frame needs
    nrrd = f"NRRD0004\ntype: uint8\ndimension: 2\nsizes: {cols} {rows}\nencoding: raw\n"
    attacks = [
        # a decoy key before the real ElementDataFile
        _mha_header(cols, rows, "ElementDataFileX = LOCAL\n", data_file=str(secret)),
        _mha_header(cols, rows, data_file=str(secret)),
        _mha_header(cols, rows, data_file=f"  {secret}  "),
        # 'data file' after 64 KiB of comments, and in any case and spacing
        (nrrd + "# padding\n" * 7000 + f"data file: {secret}\n\n").encode(),
        (nrrd + "# padding\n" * 100 + f"data file: {secret}\n\n").encode(),
        (nrrd + f"Data  File: {secret}\n\n").encode(),
        (nrrd + f"DATAFILE: {secret}\n\n").encode(),
        (nrrd + f"datafile:=  {secret}\n\n").encode(),
    ]
    for data in attacks:
        message = _refused(data)
        assert "separate data file" in message or "longer than the limit" in message, message
    # Keys spelled in another case are not read as something else.
    _refused(_mha_header(cols, rows, f"elementdatafile = {secret}\n") + bytes(cols * rows),
             "'elementdatafile' is not spelled 'ElementDataFile'")
    # Data after a LOCAL line are pixels, whatever they say: too many bytes here.
    _refused(_mha_header(cols, rows) + f"ElementDataFile = {secret}\n".encode(), "cannot read")


def test_the_header_is_read_whole_up_to_a_bound(tmp_path):
    cols, rows = 4, 3
    pad = "".join(f"Pad{k} = {'x' * 60}\n" for k in range(MAX_HEADER_BYTES // 60))
    _refused(_mha_header(cols, rows, pad) + bytes(12), "longer than the limit of 65536")
    _refused(b"NRRD0004\n" + b"# c\n" * (MAX_HEADER_BYTES // 4) + b"type: uint8\n\n",
             "longer than the limit of 65536")
    # Just under the bound is fine (user keys and comments are allowed).
    small_pad = "".join(f"Pad{k} = {'x' * 60}\n" for k in range(MAX_HEADER_BYTES // 80))
    pixels, spacing = read_upload_image(_mha_header(cols, rows, small_pad) + bytes(range(12)))
    np.testing.assert_array_equal(pixels, np.arange(12).reshape(3, 4))
    assert spacing == (0.3, 0.4)


def test_unknown_encodings_and_size_mismatches_are_refused(tmp_path):
    nrrd = "NRRD0004\ntype: uint8\ndimension: 2\nsizes: 4 3\nencoding: {}\n\n"
    _refused(nrrd.format("zrl").encode() + bytes(12), "encoding 'zrl'")
    _refused(nrrd.format("ascii").encode() + b"0 " * 12, "encoding 'ascii'")
    _refused(nrrd.format("lz4").encode() + bytes(12), "encoding 'lz4' is unknown")
    _refused(nrrd.format("raw").encode() + bytes(11), "11 bytes", "declares 12")
    _refused(nrrd.format("raw").encode() + bytes(13), "13 bytes", "declares 12")
    _refused(nrrd.format("gzip").encode() + zlib.compress(bytes(11)), "ends after 11")
    _refused(nrrd.format("raw").replace("type", "kolor").encode() + bytes(12),
             "'kolor' is not a NRRD field")
    _refused(nrrd.format("raw").replace("\n\n", "\nbyte skip: -1\n\n").encode(), "byteskip")
    mha = _mha_header(4, 3, compressed=True)
    _refused(mha + zlib.compress(bytes(12)) + b"junk", "4 bytes after")
    _refused(mha.replace(b"CompressedData = True", b"CompressedData = True\n"
                         b"CompressedDataSize = 99") + zlib.compress(bytes(12)),
             "CompressedDataSize = 99")
    _refused(mha + b"not zlib at all", "corrupt")
    _refused(_mha_header(4, 3, etype="MET_FLOAT") + bytes(12), "12 bytes", "declares 48")
    _refused(_mha_header(4, 3, etype="MET_STRING") + bytes(12), "MET_STRING")
    _refused(_mha_header(4, 3, "NDims = 2\n") + bytes(12), "'NDims' appears twice")
    _refused(b"hello world", "not an NRRD or MHA", code=415)
    _refused(b"", "empty file")


# ---- defect 2: the declared size is checked before inflating, inflation is bounded -------------


def _bomb(tmp_path, cols, rows, size_arg):
    """read_upload_image of a compressed MHA in a fresh interpreter: its RSS growth, answer."""
    z = zlib.compressobj(9)
    chunk = bytes(1 << 20)
    stream = b"".join(z.compress(chunk) for _ in range(64)) + z.flush()  # 64 MiB in ~65 kB
    path = tmp_path / f"bomb-{cols}x{rows}.mha"
    path.write_bytes(_mha_header(cols, rows, compressed=True) + stream)
    child = (
        "import resource, sys\n"
        "from fusion.service.http_api import HTTPError, read_upload_image\n"
        "data = open(sys.argv[1], 'rb').read()\n"
        "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "try:\n"
        f"    read_upload_image(data, {size_arg})\n"
        "    answer = 'accepted'\n"
        "except HTTPError as exc:\n"
        "    answer = f'{exc.code} {exc.message}'\n"
        "grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before\n"
        "print(grown // 1024)\n"
        "print(answer)\n")
    out = subprocess.run([sys.executable, "-c", child, str(path)], capture_output=True,
                         text=True, encoding="utf-8", timeout=120, cwd=ROOT,
                         check=True).stdout.splitlines()
    return int(out[0]), out[1]


def test_a_decompression_bomb_is_refused_without_inflating_it(tmp_path):
    # Declared 8192×8192 (64 MiB) against a 64×48 session: refused from the header.
    grown_mb, answer = _bomb(tmp_path, 8192, 8192, "(64, 48)")
    assert answer.startswith("422 image: frame of 8192×8192 pixels, the session expects 64×48")
    assert grown_mb < 32, grown_mb
    # No session size: the byte bound still refuses it before inflating.
    grown_mb, answer = _bomb(tmp_path, 8192, 8193, "None")
    assert answer.startswith("413 image: the header declares 8192×8193"), answer
    assert grown_mb < 32, grown_mb
    # A header that lies (64×48 declared, 64 MiB in the stream): inflation stops at the bound.
    grown_mb, answer = _bomb(tmp_path, 64, 48, "(64, 48)")
    assert answer.startswith("400 image: cannot read the MHA file (compressed pixel data "
                             "expands to more than the 3072 bytes"), answer
    assert grown_mb < 32, grown_mb


# ---- defect 3: JSON bounded in size and depth -------------------------------------------------


def test_a_deeply_nested_or_huge_pose_is_a_400_naming_the_field():
    for text in ("[" * 100_000 + "]" * 100_000, '{"ib_from_if": ' + "[" * 5000 + "]" * 5000 + "}",
                 "[" * (MAX_JSON_DEPTH + 1) + "]" * (MAX_JSON_DEPTH + 1)):
        with pytest.raises(HTTPError) as err:
            parse_pose(text.encode())
        assert err.value.code == 400 and err.value.message.startswith("pose: JSON nested")
    with pytest.raises(HTTPError, match=r"^pose: JSON of \d+ bytes exceeds the limit"):
        parse_pose(b"[" + b"1, " * 200_000 + b"1]")
    with pytest.raises(HTTPError, match="^pose: not valid JSON"):
        parse_pose(b"[" + b"9" * 5000 + b"]")  # past Python's integer-digits limit
    with pytest.raises(HTTPError, match="^pose: JSON nested 40 levels"):
        parse_pose(b'"never closed' + b"[" * 40)  # brackets after an open quote still count
    brackets_in_strings = json.dumps({"ib_from_if": np.eye(4).tolist(),
                                      "metadata": {"note": "[[[[" * 100}})
    np.testing.assert_array_equal(parse_pose(brackets_in_strings.encode()), np.eye(4))


def test_multipart_parts_nested_deep_are_a_400():
    from fusion.service.http_api import _form

    depth = 3000
    body = b"".join(b"--b%d\r\nContent-Type: multipart/mixed; boundary=b%d\r\n\r\n" % (k, k + 1)
                    for k in range(depth)) + b"x\r\n"
    body += b"".join(b"--b%d--\r\n" % k for k in reversed(range(depth)))
    with pytest.raises(HTTPError) as err:
        _form("multipart/form-data; boundary=b0", body)
    assert err.value.code == 400 and "nests parts too deeply" in err.value.message


# ---- defect 4: orientation honoured, RGB refused ----------------------------------------------


FLIPS = {(1, 0, 0, 1): lambda a: a, (-1, 0, 0, 1): lambda a: a[:, ::-1],
         (1, 0, 0, -1): lambda a: a[::-1], (-1, 0, 0, -1): lambda a: a[::-1, ::-1]}


@pytest.mark.parametrize("suffix", [".mha", ".nrrd"])
@pytest.mark.parametrize("compress", [False, True])
def test_mirrored_uploads_are_flipped_into_image_order(tmp_path, suffix, compress, rng):
    frame = (rng.random((6, 9)) * 200).astype(np.float32)
    for direction, flip in FLIPS.items():
        # The file stores the mirrored array with the direction that says so.
        data = _sitk_bytes(tmp_path, np.ascontiguousarray(flip(frame)), suffix,
                           direction=direction, compress=compress)
        pixels, spacing = read_upload_image(data, (9, 6))
        np.testing.assert_array_equal(pixels, frame, err_msg=str(direction))
        assert spacing == pytest.approx((0.3, 0.4))


def test_negative_spacing_is_a_flip_and_other_directions_are_refused(tmp_path, rng):
    frame = (rng.random((6, 9)) * 200).astype(np.uint8)
    mha = _mha_header(9, 6).replace(b"ElementSpacing = 0.3 0.4", b"ElementSpacing = -0.3 0.4")
    pixels, spacing = read_upload_image(mha + frame[:, ::-1].tobytes(), (9, 6))
    np.testing.assert_array_equal(pixels, frame)
    assert spacing == (0.3, 0.4)
    nrrd = (b"NRRD0004\ntype: uchar\ndimension: 2\nsizes: 9 6\nspacings: 0.3 -0.4\n"
            b"encoding: raw\n\n")
    pixels, spacing = read_upload_image(nrrd + frame[::-1].tobytes(), (9, 6))
    np.testing.assert_array_equal(pixels, frame)
    assert spacing == (0.3, 0.4)
    # A RAS-space NRRD is read as ITK does: x and y flipped into LPS.
    ras = (b"NRRD0004\ntype: uchar\ndimension: 3\nspace: right-anterior-superior\nsizes: 9 6 1\n"
           b"space directions: (0.3,0,0) (0,0.4,0) (0,0,1)\nencoding: raw\n\n")
    pixels, _ = read_upload_image(ras + frame[::-1, ::-1].tobytes(), (9, 6))
    np.testing.assert_array_equal(pixels, frame)
    for direction in [(0, -1, 1, 0), (0, 1, 1, 0), (0.8, -0.6, 0.6, 0.8)]:
        for suffix in (".mha", ".nrrd"):
            _refused(_sitk_bytes(tmp_path, frame, suffix, direction=direction), "direction [[",
                     "neither the identity nor an axis flip")


def test_rgb_uploads_are_refused_and_single_components_kept(tmp_path, rng):
    rgb = (rng.random((6, 9, 3)) * 200).astype(np.uint8)
    for suffix in (".mha", ".nrrd"):
        _refused(_sitk_bytes(tmp_path, rgb, suffix, vector=True), "3 components per pixel",
                 "convert the frame to greyscale")
    grey = rgb[..., 0]
    one = _mha_header(9, 6, "ElementNumberOfChannels = 1\n") + grey.tobytes()
    np.testing.assert_array_equal(read_upload_image(one)[0], grey)
    nrrd = (b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 1 9 6\nkinds: scalar domain domain\n"
            b"encoding: raw\n\n")
    np.testing.assert_array_equal(read_upload_image(nrrd + grey.tobytes())[0], grey)


# ---- over HTTP --------------------------------------------------------------------------------


@pytest.fixture
def service(request, tmp_path_factory, tmp_path):
    cache = getattr(request.config, "cache", None)
    root = (cache.mkdir("usnav-service-cases") if cache is not None
            else tmp_path_factory.getbasetemp() / "usnav-service-cases")
    case = cached_service_case(root, tmp_path / "session", **CASE)
    svc = RegistrationService(load_session(case.session), igtl_port=0, http_port=0).start()
    yield case, svc
    svc.stop()


def _register(svc, image, pose_text):
    boundary = uuid.uuid4().hex
    parts = [f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n'.encode()
             + data + b"\r\n" for name, data in (("image", image), ("pose", pose_text))]
    body = b"".join(parts) + f"--{boundary}--\r\n".encode()
    conn = http.client.HTTPConnection(*svc.http_address, timeout=60)
    try:
        conn.request("POST", "/register", body, {
            "Content-Type": f"multipart/form-data; boundary={boundary}",
            "Authorization": f"Bearer {svc.session.token}"})
        resp = conn.getresponse()
        return resp.status, json.loads(resp.read())
    finally:
        conn.close()


def test_attacks_over_http_get_4xx_and_a_mirrored_frame_registers_right(service, tmp_path):
    case, svc = service
    frame = case.frames[0]
    rows, cols = frame.pixels.shape
    pose = json.dumps({"ib_from_if": frame.ib_from_if.tolist()}).encode()
    secret = tmp_path / "secret.raw"
    secret.write_bytes(bytes(cols * rows * 4))
    decoy = _mha_header(cols, rows, "ElementDataFileX = LOCAL\n", data_file=str(secret),
                        etype="MET_FLOAT").replace(b"0.3 0.4", " ".join(
                            map(str, frame.spacing)).encode())
    z = zlib.compressobj(9)
    bomb = _mha_header(8192, 8192, compressed=True) + b"".join(
        z.compress(bytes(1 << 20)) for _ in range(64)) + z.flush()
    mirrored = _sitk_bytes(tmp_path, np.ascontiguousarray(frame.pixels[:, ::-1]), ".mha",
                           spacing=frame.spacing, direction=(-1, 0, 0, 1))
    rotated = _sitk_bytes(tmp_path, frame.pixels, ".nrrd", spacing=frame.spacing,
                          direction=(0, 1, 1, 0))
    rgb = _sitk_bytes(tmp_path, np.repeat(frame.pixels[..., None], 3, -1).astype(np.uint8),
                      ".mha", spacing=frame.spacing, vector=True)
    with RecordingClient(*svc.igtl_address) as slicer:
        cases = [
            (_register(svc, decoy, pose), 400, "separate data file"),
            (_register(svc, bomb, pose), 422, "the session expects"),
            (_register(svc, rotated, pose), 400, "neither the identity nor an axis flip"),
            (_register(svc, rgb, pose), 400, "convert the frame to greyscale"),
            (_register(svc, mirrored, b"[" * 100_000 + b"]" * 100_000), 400, "pose: JSON nested"),
        ]
        for (status, doc), want, needle in cases:
            assert status == want and needle in doc["error"], (status, doc)
        status, doc = _register(svc, mirrored, pose)
        assert status == 200, doc
        assert np.linalg.norm(np.array(doc["target_pb"]) - frame.target_pb) < 2.5
        assert tf.rotation_error(np.array(doc["pb_from_ct"]), frame.pb_from_ct) < 0.06
        echo = slicer.wait_for(lambda m: m.header.device_name == "usnavImage", timeout=10)
        assert echo is not None
        np.testing.assert_allclose(p.parse_image(echo).pixels, frame.pixels)
        images = [m for _, m in slicer.received if m.header.device_name == "usnavImage"]
        assert len(images) == 1  # nothing of the refused uploads went out
    assert svc.status()["counters"]["registered"] == 1
