"""``usnav bench puncture``: seed 003 §V-C on the digital twin, beside Table III."""

from __future__ import annotations

import time


def add_benchmarks(bench) -> None:
    """``usnav bench puncture``."""
    p = bench.add_parser(
        "puncture", help="seed 003 §V-C digital twin: 20 punctures at 4 breath holds vs Table III",
        description="Simulate seed 003's puncture experiment end to end: probe, dual-arm and "
        "TCP calibrations from noisy measurements, vessel CPD (3D US-CT), slice "
        "registration (2D US-3D US, --preset) at each breath hold, paths planned on the "
        "CT, the needle pose (eq. 8-11), arm and insertion repeatability. Prints the errors "
        "beside Table III and how much each stage contributes.")
    p.add_argument("--quick", action="store_true",
                   help="small phantom, breath holds 0.5 and 2 s, 2 paths each")
    p.add_argument("--seed", type=int, default=3, help="phantom and noise seed (3)")
    p.add_argument("--breath-holds", help="comma-separated seconds (0.5,1,1.5,2)")
    p.add_argument("--paths", type=int, help="paths per breath hold (5)")
    p.add_argument("--preset", default="fast", help="slice-registration preset (fast)")
    p.add_argument("--out", help="JSON file or folder for the results")
    p.add_argument("--figure", help="PNG: error box plot per breath hold and the stage split "
                   "(default: puncture.png beside the JSON when --out is a folder)")
    p.set_defaults(func=_bench)


def _bench(args) -> int:
    from pathlib import Path

    from calib.bench.report import markdown_table, report
    from calib.io.numbers import parse_numbers
    from planning.sim.puncture import PunctureSettings, run_puncture_simulation
    from planning.sim.puncture_report import puncture_figure, stage_rows, summary_rows

    options: dict = {"seed": args.seed, "preset": args.preset}
    if args.quick:
        options.update(size="small", breath_holds=(0.5, 2.0), paths=2)
    if args.breath_holds:
        options["breath_holds"] = tuple(parse_numbers(args.breath_holds, "--breath-holds").tolist())
    if args.paths is not None:
        options["paths"] = args.paths
    from fusion.mrf import PRESETS

    if args.preset not in PRESETS:
        raise ValueError(f"--preset: expected one of {sorted(PRESETS)}, got {args.preset!r}")
    start = time.perf_counter()
    sim = run_puncture_simulation(PunctureSettings(**options).check())
    doc = sim.to_dict()
    doc["wall_s"] = time.perf_counter() - start
    doc["stages"] = stage_rows(sim)
    report("puncture", summary_rows(sim), args.out, doc)
    print("\n### error by stage\n")
    print(markdown_table(stage_rows(sim)))
    figure = args.figure
    if figure is None and args.out and Path(args.out).suffix != ".json":
        figure = str(Path(args.out) / "puncture.png")
    if figure:
        puncture_figure(figure, sim)
        print(f"wrote {figure}")
    return 0
