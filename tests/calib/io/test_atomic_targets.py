"""The atomic writer and ``check_output`` refuse targets a rename would destroy; readers too."""

import os
import stat
from pathlib import Path

import pytest

from calib.io import FileFormatError, about_flag, read_transform
from calib.io.atomic import atomic_path, atomic_write, check_output
from calib.io.errors import file_kind, require_file
from calib.io.images import read_image
from calib.io.sequence import read_sequence
from fusion.pointsets import read_points

# os.access says "writable" for root everywhere but here; creating a file fails too.
UNWRITABLE = Path("/proc/sys/kernel/usnav-out.json")
# os.access says yes (root, or a 0o555 folder), but no file can be created there.
UNCREATABLE = Path("/proc/usnav-out.json")


def _one_line(exc, *words):
    msg = str(exc)
    assert "\n" not in msg and "Errno" not in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


@pytest.fixture
def fifo(tmp_path):
    path = tmp_path / "pipe.json"
    os.mkfifo(path)
    return path


def _leftovers(folder: Path, keep=()):
    return sorted(p.name for p in folder.iterdir() if p.name not in keep)


# ---------------------------------------------------------------- the writer


@pytest.mark.parametrize("write", [
    lambda p: atomic_write(p),
    lambda p: atomic_path(p),
])
def test_writer_refuses_a_fifo_and_leaves_it(fifo, write):
    with pytest.raises(ValueError) as info, write(fifo) as f:
        f.write("x") if hasattr(f, "write") else Path(f).write_text("x")
    _one_line(info.value, str(fifo), "FIFO", "not a regular file")
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    assert _leftovers(fifo.parent) == ["pipe.json"]


def test_writer_refuses_a_character_device(null_device):
    with pytest.raises(ValueError) as info, atomic_write(null_device) as f:
        f.write("x")
    _one_line(info.value, str(null_device), "character device")
    assert stat.S_ISCHR(os.stat(null_device).st_mode)


def test_writer_refuses_a_socket(tmp_path):
    import socket

    path = tmp_path / "s.json"
    sock = socket.socket(socket.AF_UNIX)
    try:
        sock.bind(str(path))
        with pytest.raises(ValueError) as info, atomic_write(path) as f:
            f.write("x")
        _one_line(info.value, str(path), "socket")
        assert stat.S_ISSOCK(os.stat(path).st_mode)
    finally:
        sock.close()


def test_writer_refuses_a_folder(tmp_path):
    with pytest.raises(ValueError) as info, atomic_write(tmp_path) as f:
        f.write("x")
    _one_line(info.value, str(tmp_path), "is a folder")
    assert tmp_path.is_dir() and _leftovers(tmp_path) == []


def test_writer_refuses_a_link_to_a_fifo(fifo):
    link = fifo.with_name("link.json")
    link.symlink_to(fifo)
    with pytest.raises(ValueError) as info, atomic_write(link) as f:
        f.write("x")
    _one_line(info.value, str(link), "FIFO")
    assert link.is_symlink() and stat.S_ISFIFO(os.stat(fifo).st_mode)


def test_writer_follows_a_link_to_a_regular_file(tmp_path):
    real = tmp_path / "real.json"
    real.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(real)
    with atomic_write(link) as f:
        f.write("new")
    assert link.is_symlink() and real.read_text() == "new"
    assert _leftovers(tmp_path) == ["link.json", "real.json"]


def test_writer_in_an_unwritable_folder_names_the_target_not_the_temp():
    for target in (UNWRITABLE, UNCREATABLE):
        with pytest.raises(ValueError) as info, atomic_write(target) as f:
            f.write("x")
        msg = _one_line(info.value, str(target), "cannot create a file in folder")
        assert ".tmp-" not in msg
        assert not target.exists()


def test_writer_in_a_read_only_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as root: a 0o555 folder stays writable")
        with pytest.raises(ValueError) as info, atomic_write(ro / "x.json") as f:
            f.write("x")
        _one_line(info.value, str(ro / "x.json"), "Permission denied")
    finally:
        ro.chmod(0o755)
    assert _leftovers(ro) == []


# ---------------------------------------------------------------- check_output


def test_check_output_accepts_absent_and_regular_files(tmp_path):
    assert check_output(tmp_path / "new.json", "--out") == tmp_path / "new.json"
    (tmp_path / "old.json").write_text("{}")
    assert check_output(tmp_path / "old.json", "--out") == tmp_path / "old.json"
    assert check_output(tmp_path / "a" / "b.json", "--out", parents=True)
    assert check_output(tmp_path / "a" / "b", "--out", folder=True)
    assert check_output(tmp_path, "--out", folder=True) == tmp_path
    assert _leftovers(tmp_path) == ["old.json"]  # the write probe is gone


@pytest.mark.parametrize("target, words", [
    ("fifo", ["FIFO", "not a regular file"]),
    ("device", ["character device"]),
    ("folder", ["is a folder"]),
    ("missing/x.json", ["does not exist"]),
    ("file/x.json", ["is a regular file, not a folder"]),
    (str(UNWRITABLE), ["/proc/sys/kernel", "not writable"]),
    (str(UNCREATABLE), ["cannot create a file in folder /proc"]),
])
def test_check_output_refuses_with_the_flag_and_path(tmp_path, fifo, null_device, target,
                                                     words):
    (tmp_path / "file").write_text("x")
    target = {"fifo": fifo, "folder": tmp_path, "device": null_device}.get(target, target)
    target = tmp_path / target if not os.path.isabs(target) else Path(target)
    with pytest.raises(ValueError) as info:
        check_output(target, "--out")
    msg = _one_line(info.value, "--out", str(target), *words)
    assert msg.startswith(f"--out {target}: ")
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)


def test_check_output_folder_refuses_a_file_or_fifo(tmp_path, fifo):
    (tmp_path / "file").write_text("x")
    for target, word in ((fifo, "FIFO"), (tmp_path / "file", "regular file")):
        with pytest.raises(ValueError) as info:
            check_output(target, "--out", folder=True)
        _one_line(info.value, f"--out {target}", word, "expected a folder")
    with pytest.raises(ValueError, match="not writable"):
        check_output("/proc/sys/kernel/usnav-case", "--out", folder=True)
    with pytest.raises(ValueError, match="does not exist"):
        check_output(tmp_path / "a" / "b", "--out", folder=True, parents=False)


def test_check_output_in_a_read_only_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as root: a 0o555 folder stays writable")
        with pytest.raises(ValueError) as info:
            check_output(ro / "x.json", "--report")
        _one_line(info.value, f"--report {ro / 'x.json'}", "not writable")
    finally:
        ro.chmod(0o755)


# ---------------------------------------------------------------- inputs


def test_file_kind(tmp_path, fifo):
    (tmp_path / "f").write_text("x")
    assert file_kind(tmp_path / "f") == "a regular file"
    assert file_kind(tmp_path) == "a folder"
    assert file_kind(fifo) == "a FIFO (named pipe)"
    assert file_kind("/dev/null") == "a character device"
    assert file_kind(tmp_path / "none") is None
    assert file_kind(tmp_path / "f" / "below") is None


@pytest.mark.parametrize("reader", [read_points, read_transform, read_sequence, require_file])
def test_readers_say_a_folder_is_a_folder(tmp_path, reader):
    folder = tmp_path / "points.xyz"
    folder.mkdir()
    with pytest.raises(FileFormatError) as info:
        reader(folder)
    msg = _one_line(info.value, str(folder), "is a folder, not a file")
    assert "no such file" not in msg


@pytest.mark.parametrize("reader", [read_points, read_transform, read_sequence, read_image])
def test_readers_refuse_a_fifo_without_blocking(fifo, reader):
    with pytest.raises(FileFormatError) as info:
        reader(fifo)
    _one_line(info.value, str(fifo), "FIFO")


def test_readers_still_say_no_such_file(tmp_path):
    for reader in (read_points, read_transform, read_sequence):
        with pytest.raises(FileFormatError, match="no such file"):
            reader(tmp_path / "none.txt")


def test_about_flag_prefixes_the_flag_and_keeps_the_class(tmp_path):
    from calib.io import SequenceFormatError

    with pytest.raises(SequenceFormatError) as info, about_flag("--sequence"):
        read_sequence(tmp_path)
    assert str(info.value) == f"--sequence {tmp_path}: is a folder, not a file"
    assert info.value.path == tmp_path and info.value.flag == "--sequence"
    with pytest.raises(ValueError, match="^plain$"), about_flag("--x"):
        raise ValueError("plain")
