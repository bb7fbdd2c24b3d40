"""The command-line cases of the fault suite (issue 19, items 4 and 9): outputs and messages.

Each runs the ``usnav`` command in its own process, as a user would, and
checks the exit status, the one-line error and what is left on disk.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from fusion.bench.service_faults import Context, _row

__all__ = ["CASES"]

ROOT = Path(__file__).resolve().parents[2]


def _usnav(*args: str) -> tuple[int, str]:
    """The ``usnav`` command as a user runs it, in its own process: ``(exit status, stderr)``."""
    done = subprocess.run([sys.executable, "-m", "planning.cli", *args], capture_output=True,
                          text=True, encoding="utf-8", timeout=300, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, check=False)
    return done.returncode, done.stderr


def output_on_fifo(ctx: Context) -> dict:
    """``--out`` on a FIFO for calibrate pivot and plan; an unwritable --out."""
    from calib.sim.tracking import simulate_pivot

    fifo = ctx.scratch / "out.fifo"
    os.mkfifo(fifo)
    poses = ctx.scratch / "poses.json"
    poses.write_text(json.dumps([m.tolist() for m in simulate_pivot(20, seed=1).poses]))
    results = []
    for args in (["calibrate", "pivot", "--poses", str(poses), "--out", str(fifo)],
                 ["plan", "--ct", str(ctx.scratch / "absent.nrrd"), "--entry", "0,0,0",
                  "--target", "0,0,50", "--out", str(fifo)],
                 ["calibrate", "pivot", "--poses", str(poses), "--out",
                  "/proc/sys/kernel/usnav-pivot.json"]):
        code, err = _usnav(*args)
        results.append((code, err.strip()))
    still_fifo = fifo.is_fifo()
    ok = still_fifo and all(code != 0 and len(err.splitlines()) == 1 and "--out" in err
                            for code, err in results)
    return _row("output on a FIFO", "calibrate pivot and plan with --out on a FIFO; calibrate "
                "pivot with --out in an unwritable folder", "refused at once, one line naming "
                "--out, the FIFO still a FIFO", "; ".join(f"exit {c}: {e[:60]}" for c, e in
                                                          results)
                + f"; FIFO {'intact' if still_fifo else 'replaced'}", ok)


def messages_name_the_input(ctx: Context) -> dict:
    """A non-rigid --init-transform; a folder given as --fixed and as --sequence."""
    from calib.io.transform_files import write_matrix

    bad = ctx.scratch / "scaled.txt"
    write_matrix(bad, np.diag([2.0, 1.0, 1.0, 1.0]))
    folder = ctx.scratch / "a-folder"
    folder.mkdir()
    points = ctx.scratch / "points.csv"
    points.write_text("0,0,0\n1,0,0\n0,1,0\n0,0,1\n")
    import SimpleITK as sitk

    image, volume = ctx.scratch / "frame.mha", ctx.scratch / "us3d.nrrd"
    frame = sitk.GetImageFromArray(np.full((10, 20), 9, np.uint8))
    frame.SetSpacing((0.5, 0.5))
    sitk.WriteImage(frame, str(image))
    sitk.WriteImage(sitk.GetImageFromArray(np.ones((8, 8, 8), np.float32)), str(volume))
    checks = [
        (["register", "slice", "--us2d", str(image), "--us3d", str(volume),
          "--init-transform", str(bad), "--out", str(ctx.scratch / "r.json")],
         ("--init-transform", str(bad))),
        (["register", "points", "--fixed", str(folder), "--moving", str(points), "--out",
          str(ctx.scratch / "p.json")], ("--fixed", "folder")),
        (["reconstruct", "volume", "--sequence", str(folder), "--image-to-probe", str(bad),
          "--out", str(ctx.scratch / "v.nrrd")], ("--sequence", "folder")),
    ]
    seen = []
    ok = True
    for args, needles in checks:
        code, err = _usnav(*args)
        err = err.strip()
        good = code != 0 and len(err.splitlines()) == 1 and all(n in err for n in needles)
        ok &= good
        seen.append(err[:90] if err else f"exit {code}, nothing on stderr")
    return _row("messages name the input", "register slice with a non-rigid --init-transform; "
                "a folder as --fixed and as --sequence", "one line naming the flag, the file "
                "and the problem", " | ".join(seen), ok)


CASES = [output_on_fifo, messages_name_the_input]
