"""``usnav`` starts fast (issues 20 and 21): building its parser loads no heavy library.

The guard that does not depend on the machine's speed is the second test: in
a fresh interpreter, ``import planning.cli``, ``build_parser()`` and every
subcommand's ``--help`` leave numpy, torch, SciPy, SimpleITK, OpenCV,
scikit-image, PyVista, matplotlib and pydicom unimported (each command
imports them when it runs). The first bounds the wall time of ``usnav
--version`` and ``usnav --help`` generously, for a loaded CI machine; on an
idle one they take about 0.15 s and 0.3 s (README, Development).
"""

import json
import subprocess
import sys
import time

import pytest

HEAVY = ("numpy", "torch", "scipy", "SimpleITK", "cv2", "skimage", "pyvista", "matplotlib",
         "pydicom")
BOUND_S = 2.5

# Run in a fresh interpreter: build the parser, ask every (sub)command for its --help, then
# print the heavy modules that got imported and how many help texts were printed.
_PROBE = f"""
import argparse, contextlib, io, json, sys
import planning.cli

def paths(parser, path):
    yield path
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from paths(sub, path + [name])

helps = 0
for path in list(paths(planning.cli.build_parser(), [])):
    with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):
        planning.cli.build_parser().parse_args(path + ["--help"])
    helps += 1
print(json.dumps({{"helps": helps, "heavy": [m for m in {HEAVY!r} if m in sys.modules]}}))
"""


@pytest.mark.parametrize("flag", ["--version", "--help"])
def test_usnav_answers_quickly(flag):
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "planning.cli", flag], capture_output=True,
                          text=True, check=False)
    seconds = time.perf_counter() - start
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usnav " if flag == "--version" else "usage: usnav ")
    assert seconds < BOUND_S, f"usnav {flag} took {seconds:.2f} s"


def test_the_parser_and_every_help_import_no_heavy_library():
    done = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True,
                          check=False)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["helps"] > 30  # usnav, its groups and every command and benchmark
    assert result["heavy"] == [], (
        f"building the usnav parser imported {result['heavy']}: a cli/ or bench/ module "
        "imports them (or a library module that does) at its top; import them in the "
        "function that runs the command")
