"""``usnav bench slice-prepare``: the cost of the 3D US pyramid and of ``usnav register slice``.

Issue 21's goals at the paper's sizes (a 460 × 375 × 128 volume at 0.34 ×
0.34 × 0.66 mm, a 600 × 500 frame at 0.25 mm): the volume's pyramid in at
most 0.5 s, ``usnav register slice`` in at most 3 s on its first call and
1.5 s once the pyramid is cached beside the volume. Measured: the pyramid by
SimpleITK's ``DiscreteGaussian`` + ``Resample`` (:func:`fusion.slicing.volume_pyramid`,
before) and by :func:`fusion.mrf.prepare_volume` (strided passes), with one
torch thread and the default threads; the command's wall time in a fresh
process (``--threads``, 1 by default) with ``--no-cache``, on a first call
(no cache file) and cached, beside the time a fresh process takes to import
numpy, torch and SimpleITK (the command needs no SciPy).
Each time is the median of ``--repeats`` runs. The frame is the volume's
own slice at a known pose with added noise, the start 0.05 rad and 3 mm off.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

__all__ = ["paper_volume", "run_prepare_benchmark", "add_benchmarks"]

GOALS = {"prepare": 0.5, "first": 3.0, "cached": 1.5}
_TRUTH = (0.0, 0.0, 0.0, -3.0, -1.0, -40.0)  # the frame's us2d_from_us3d: z = 40 mm plane
_OFF = (0.05, -0.04, 0.03, 3.0, -2.0, 1.5)


def paper_volume(seed: int = 0):
    """460 × 375 × 128 float32 at 0.34 × 0.34 × 0.66 mm: smooth texture plus uniform noise."""
    import numpy as np
    import SimpleITK as sitk
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    coarse = rng.random((18, 48, 58)).astype(np.float32)
    texture = ndimage.zoom(coarse, (128 / 18, 375 / 48, 460 / 58), order=1)[:128, :375, :460]
    arr = 100.0 * texture + 20.0 * rng.random(texture.shape, dtype=np.float32)
    volume = sitk.GetImageFromArray(arr.astype(np.float32))
    volume.SetSpacing((0.34, 0.34, 0.66))
    return volume


def _median(fn, repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def _row(what: str, threads, times: tuple[float, list[float]], goal: float | None,
         before: float | None = None) -> dict:
    med, runs = times
    return {"what": what, "threads": threads, "median (s)": f"{med:.2f}",
            "runs (s)": ", ".join(f"{t:.2f}" for t in runs),
            "speed-up": f"{before / med:.0f}×" if before else "",
            "goal (s)": f"≤ {goal}" if goal else "",
            "_numbers": {"median_s": med, "runs_s": runs}}


def run_prepare_benchmark(repeats: int = 3, preset: str = "fast", threads: int = 1,
                          progress=None):
    """Rows of the table and the settings; see the module's docstring."""
    import numpy as np
    import SimpleITK as sitk
    import torch

    from fusion import mrf, slicing

    say = progress or (lambda text: None)
    if repeats < 1:
        raise ValueError(f"--repeats: expected a positive integer, got {repeats}")
    if threads < 1:
        raise ValueError(f"--threads: expected a positive integer, got {threads}")
    volume = paper_volume()
    settings = mrf.PRESETS[preset]
    factors = mrf.pyramid_factors(settings)
    default_threads = torch.get_num_threads()
    rows = []
    for n in (1, default_threads) if default_threads > 1 else (1,):
        torch.set_num_threads(n)
        say(f"pyramid, {n} thread(s)")
        old = _median(lambda: slicing.volume_pyramid(volume, factors, "cpu",
                                                     axes=settings.volume_axes), repeats)
        new = _median(lambda: mrf.prepare_volume(volume, preset, "cpu"), repeats)
        rows.append(_row("pyramid, SimpleITK (before)", n, old, None))
        rows.append(_row("pyramid, prepare_volume (strided)", n, new,
                         GOALS["prepare"], old[0]))
    torch.set_num_threads(default_threads)
    level = slicing.volume_level(volume, "cpu")
    rng = np.random.default_rng(1)
    frame, inside = slicing.cut_slice(level, np.array(_TRUTH), (500, 600), (0.25, 0.25))
    frame = frame + rng.normal(0.0, 5.0, frame.shape).astype(np.float32)
    if not inside.all():
        raise RuntimeError("benchmark: the frame leaves the volume")
    init = ",".join(f"{a + b:.6f}" for a, b in zip(_TRUTH, _OFF, strict=True))
    with tempfile.TemporaryDirectory(prefix="usnav-prepare-") as tmp:
        d = Path(tmp)
        sitk.WriteImage(volume, str(d / "us3d.nrrd"))
        image = sitk.GetImageFromArray(frame)
        image.SetSpacing((0.25, 0.25))
        sitk.WriteImage(image, str(d / "us2d.mha"))
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parents[2]),
                                             env.get("PYTHONPATH", "")])
        command = [sys.executable, "-m", "planning.cli", "register", "slice", "--us3d",
                   str(d / "us3d.nrrd"), "--us2d", str(d / "us2d.mha"), f"--init={init}",
                   "--preset", preset, "--device", "cpu", "--threads", str(threads),
                   "--out", str(d / "result.json")]
        results = {}

        def call(*extra, clear=False, name=""):
            if clear:
                for old in d.glob("us3d.nrrd.usnav-pyramid-*.npz"):
                    old.unlink()
            done = subprocess.run(command + list(extra), env=env, capture_output=True,
                                  text=True, encoding="utf-8")
            if done.returncode != 0:
                raise RuntimeError(f"usnav register slice failed: {done.stderr.strip()[-500:]}")
            results[name] = (d / "result.json").read_text()

        say("python importing numpy, torch, SimpleITK")
        imports = _median(lambda: subprocess.run(
            [sys.executable, "-c", "import numpy, torch, SimpleITK"], env=env,
            check=True), repeats)
        say("usnav register slice, --no-cache")
        plain = _median(lambda: call("--no-cache", name="off"), repeats)
        say("usnav register slice, first call")
        first = _median(lambda: call(clear=True, name="first"), repeats)
        say("usnav register slice, cached")
        cached = _median(lambda: call(name="cached"), repeats)
    params = {k: json.loads(v)["params"] for k, v in results.items()}
    same = params["off"] == params["first"] == params["cached"]
    truth = np.array(_TRUTH)
    p = np.array(params["cached"])
    rows.append(_row("python -c 'import numpy, torch, SimpleITK' (the floor)", "",
                     imports, None))
    rows.append(_row("usnav register slice --no-cache", threads, plain, None))
    rows.append(_row("usnav register slice, first call (writes the cache)", threads, first,
                     GOALS["first"]))
    rows.append(_row("usnav register slice, cached", threads, cached, GOALS["cached"],
                     first[0]))
    info = {"volume": "460 × 375 × 128 float32 at 0.34 × 0.34 × 0.66 mm, texture + noise",
            "frame": "600 × 500 at 0.25 mm, the volume's slice at the truth + noise σ 5",
            "preset": preset, "repeats": repeats, "default_threads": default_threads,
            "cpus": os.cpu_count(), "command_threads": threads,
            "same_result_with_and_without_cache": same,
            "rotation_error_rad": float(np.linalg.norm(p[:3] - truth[:3])),
            "translation_error_mm": float(np.linalg.norm(p[3:] - truth[3:])),
            "command_wall_time": "a fresh Python process each call: imports, reading "
                                 "the files, the pyramid (or its cache), the search, the JSON"}
    return rows, info


COLUMNS = ["what", "threads", "median (s)", "runs (s)", "speed-up", "goal (s)"]


def _bench(args: argparse.Namespace) -> int:
    from calib.bench.report import check_report_out, report

    check_report_out(args.out)
    rows, info = run_prepare_benchmark(
        args.repeats, args.preset, args.threads,
        progress=None if args.quiet else (lambda t: print(t, file=sys.stderr, flush=True)))
    table = [{k: v for k, v in r.items() if k != "_numbers"} for r in rows]
    numbers = [{k: v for k, v in r.items() if k != "_numbers"} | r["_numbers"] for r in rows]
    report("slice-prepare", table, None, info, COLUMNS)
    print(f"\nsame result with and without the cache: {info['same_result_with_and_without_cache']}"
          f"; error {info['rotation_error_rad']:.4f} rad, {info['translation_error_mm']:.2f} mm")
    if args.out is not None:
        from calib.bench.report import write_benchmark_json

        target = Path(args.out)
        target = target / "slice-prepare.json" if target.suffix != ".json" else target
        write_benchmark_json(target, "slice-prepare", numbers, info)
        print(f"\nwrote {target}")
    return 0


def add_benchmarks(bench: argparse._SubParsersAction) -> None:
    """``usnav bench slice-prepare``."""
    p = bench.add_parser(
        "slice-prepare", help="cost of the 3D US pyramid and of register slice",
        description="The paper-size 3D US pyramid by SimpleITK and by prepare_volume, one "
        "thread and the default threads, and usnav register slice's wall time without the "
        "cache, on a first call and cached; goals 0.5 s, 3 s and 1.5 s.")
    p.add_argument("--repeats", type=int, default=3, help="runs per time, the median (3)")
    p.add_argument("--preset", choices=("fast", "paper"), default="fast",
                   help="whose pyramid (fast); the command runs this preset too")
    p.add_argument("--threads", type=int, default=1,
                   help="register slice's --threads (1; more threads than free cores thrash)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--out", metavar="DIR", help="folder (or .json file) for the JSON report")
    p.set_defaults(func=_bench)
