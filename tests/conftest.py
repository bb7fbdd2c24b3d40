"""Shared test fixtures: reproducible random generators, the real-data folder, a null device."""

import os
import stat
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


@pytest.fixture
def shared_data():
    """The PLUS recordings beside the project; skips the test when absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent")
    return SHARED_DATA


@pytest.fixture
def null_device(tmp_path):
    """A character device to write to: a private null device where we may make one (root).

    Never the real /dev/null where it could be replaced: run as root, a writer
    that renames over its target would turn the system's /dev/null into a file.
    """
    path = tmp_path / "null.json"
    try:
        os.mknod(path, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
    except (PermissionError, OSError):
        if os.access("/dev", os.W_OK):
            pytest.skip("cannot make a device node, and /dev/null could be replaced")
        return Path("/dev/null")
    return path
