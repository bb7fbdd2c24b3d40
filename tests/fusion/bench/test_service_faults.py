"""The fault suite's short form: each attack the service met ends as it must (--faults).

The three floors (fuzz, kill -9, concurrency) are measured by the full
``usnav bench service --faults``; here, where their subjects have tests of
their own (tests/fusion/service/test_igtl.py, test_restart.py,
test_scheduler.py), the short form runs one case per defect.
"""

import json

import pytest

from fusion.bench import cli_faults, service_defects
from fusion.bench.service_faults import FLOORS, fatal_messages, malformed_messages, run_fault_suite
from planning.cli import main

CASES = [*service_defects.CASES, *cli_faults.CASES]


@pytest.fixture(scope="module")
def suite():
    return run_fault_suite(CASES, quick=True)


def test_every_case_of_the_short_suite_ends_correctly(suite):
    rows, settings = suite
    failed = [f"{r['case']}: {r['observed']}" for r in rows if r["ok"] != "yes"]
    assert not failed, failed
    assert settings["passed"] == settings["cases"] == len(CASES)
    names = {r["case"] for r in rows}
    assert {"idle connections", "clock step", "wrong pose",
            "upload reads a server file", "output on a FIFO", "two servers",
            "decompression bomb", "deep JSON", "messages name the input", "large frames",
            "mirrored or RGB image"} <= names


def test_fuzz_has_at_least_the_fourteen_kinds_of_the_first_attack():
    import numpy as np

    from fusion.phantoms.service_case import StreamFrame

    frame = StreamFrame(np.zeros((20, 30), np.uint8), (0.5, 0.5), np.eye(4), np.eye(4),
                        np.eye(4), np.zeros(3), np.zeros(3), 0.0)
    rng = np.random.default_rng(0)
    kinds = [k for k, _ in malformed_messages(frame, rng)] + [k for k, _ in fatal_messages(rng)]
    assert len(kinds) == len(set(kinds)) >= 14


def test_a_case_that_raises_is_a_failed_row_not_a_crash(tmp_path, capsys):
    def broken(ctx):
        """A case whose harness breaks."""
        raise RuntimeError("boom")

    rows, settings = run_fault_suite([broken], quick=True)
    assert rows[0]["ok"] == "NO" and "RuntimeError: boom" in rows[0]["observed"]
    assert settings["passed"] == 0


def test_command_writes_the_table_and_json(tmp_path, monkeypatch, capsys):
    import fusion.bench.service_faults as faults

    real = faults.run_fault_suite
    monkeypatch.setattr(faults, "run_fault_suite",
                        lambda cases, quick: real([service_defects.deep_json_pose], quick=True))
    assert main(["bench", "service", "--faults", "--quick", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| deep JSON |" in out
    doc = json.loads((tmp_path / "service-faults.json").read_text())
    assert doc["rows"][0]["case"] == "deep JSON" and doc["rows"][0]["ok"] == "yes"


def test_the_floors_are_part_of_the_full_suite():
    assert [f.__name__ for f in FLOORS] == ["fuzz", "kill_restart", "concurrency"]
