"""The heartbeat prints while a block runs and stops when it ends."""

import io
import time

import pytest

from calib.progress import heartbeat


def test_heartbeat_prints_during_long_work_and_stops_after():
    out = io.StringIO()
    with heartbeat("cpd", every_s=0.05, stream=out):
        time.sleep(0.28)
    lines = out.getvalue().splitlines()
    assert 3 <= len(lines) <= 6
    assert all(line.startswith("cpd: still working (") for line in lines)
    time.sleep(0.15)
    assert len(out.getvalue().splitlines()) == len(lines)  # nothing after the block


def test_heartbeat_is_silent_for_short_work_and_when_disabled():
    out = io.StringIO()
    with heartbeat("quick", every_s=1.0, stream=out):
        pass
    with heartbeat("off", every_s=0.01, stream=out, enabled=False):
        time.sleep(0.05)
    assert out.getvalue() == ""
    with pytest.raises(ValueError, match="every_s"), heartbeat("x", every_s=0):
        pass
