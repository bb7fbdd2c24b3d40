import subprocess
import sys

import pytest

from planning.cli import main


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.startswith("usnav ")


def test_usage_error_is_one_line(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["no-such-command"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "invalid choice" in err


def test_bad_file_is_one_line_and_nonzero(tmp_path, capsys):
    missing = tmp_path / "recording.igs.mha"
    assert main(["info", str(missing)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "recording.igs.mha" in err and "Traceback" not in err


def test_info_on_real_recording(shared_data, capsys):
    path = shared_data / "plus-fcal-1.2" / "fCal_Test_Calibration_3NWires.igs.mha"
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "188 frames" in out and "820×616" in out
    for name in ("ProbeToTrackerTransform", "ReferenceToTrackerTransform",
                 "StylusToTrackerTransform"):
        assert name in out


def test_console_script_runs_as_a_module():
    """The installed entry point and `python -m planning.cli` agree on the version."""
    done = subprocess.run([sys.executable, "-m", "planning.cli", "--version"],
                          capture_output=True, text=True, check=False)
    assert done.returncode == 0 and done.stdout.startswith("usnav ")
