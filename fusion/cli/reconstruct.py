"""``usnav reconstruct femur | volume | batch``: the femur job, PLUS-style compounding, batches.

- ``femur``: one sequence → bone surface mesh (STL/VTK/PLY, LPS), optionally
  the compounded volume and a report picture (:mod:`fusion.reconstruction.pipeline`);
- ``volume``: freehand compounding alone, as PLUS's volume reconstructor does
  it (:mod:`fusion.reconstruction.volume`); with a PLUS XML as ``--image-to-probe`` its
  ``VolumeReconstruction`` settings (clip rectangle, spacing, interpolation,
  fill holes) are the defaults;
- ``batch``: many scans from a manifest (:mod:`fusion.reconstruction.batch`).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from calib.io.numbers import parse_numbers

__all__ = ["add_reconstruct_commands"]


def _settings_from_args(args):
    from fusion.reconstruction.pipeline import FemurSettings

    box = None
    if args.init_box:
        box = tuple(parse_numbers(args.init_box, "--init-box", 4).tolist())
    return FemurSettings(voxel_mm=args.voxel, smooth_iterations=args.smooth,
                         decimate=args.decimate, align=not args.no_align, init_box=box,
                         intensity_volume=bool(args.volume_out),
                         segmentation=args.segmentation)


def _check_out(path, what: str, suffixes) -> Path:
    from calib.io import check_output

    path = Path(path)
    name = path.name.lower()
    if not any(name.endswith(s) for s in suffixes):
        raise ValueError(f"{what} {path}: must end in {', '.join(suffixes)}")
    return check_output(path, what)


def _read_sequence(path):
    """``--sequence``: errors name the flag and the file (a folder is not a sequence)."""
    from calib.io import about_flag, read_sequence

    with about_flag("--sequence"):
        return read_sequence(path)


def _cmd_femur(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from calib.io import load_image_to_probe
    from fusion.reconstruction.pipeline import (
        VOLUME_SUFFIXES,
        reconstruct_femur,
        write_femur_outputs,
    )
    from fusion.reconstruction.surface import MESH_SUFFIXES

    mesh_out = _check_out(args.out, "--out", MESH_SUFFIXES)
    vol_out = _check_out(args.volume_out, "--volume-out", VOLUME_SUFFIXES) \
        if args.volume_out else None
    rep_out = _check_out(args.report, "--report", (".png",)) if args.report else None
    con_out = _check_out(args.contours, "--contours", (".png",)) if args.contours else None
    settings = _settings_from_args(args)
    p = load_image_to_probe(args.image_to_probe) if args.image_to_probe else None
    t0 = time.perf_counter()
    seq = _read_sequence(args.sequence)
    t_read = time.perf_counter() - t0
    bar = tqdm(total=0, desc="femur", disable=None, file=sys.stderr)
    state = {"stage": None}

    def progress(stage, done, total):
        if stage != state["stage"]:
            state["stage"] = stage
            bar.reset(total=max(total, 1))
            bar.set_description(stage)
        bar.n = done
        bar.refresh()

    try:
        result = reconstruct_femur(seq, p, args.reference, settings, progress)
    finally:
        bar.close()
    files = write_femur_outputs(result, mesh_out, vol_out, rep_out)
    if con_out is not None:
        from fusion.reconstruction.real_checks import contour_picture

        files["contours"] = contour_picture(result, seq.frames, con_out)
    t = result.timings
    print(f"femur: {result.frames_used} of {result.frames_total} slices, reduced ×{result.reduce}, "
          f"{result.mesh.n_cells} triangles ({result.upper.n_cells} on the upper surface) "
          f"in {t['total'] + t_read:.1f} s")
    found = result.frames_used - len(result.skipped_frames)
    skipped = result.skipped_frames
    conf = "" if result.confidence is None else \
        f", echo confidence median {float(np.median(result.confidence)):.2f}"
    print(f"bone ({result.segmentation}) found on {found} of {result.frames_used} frames{conf}"
          + (f"; no bone seen, skipped: frames {', '.join(map(str, skipped))}" if skipped else ""))
    print(f"stages (s): read {t_read:.2f}, " + ", ".join(
        f"{k} {t[k]:.2f}" for k in ("prepare", "denoise", "align", "segment", "compound", "mesh")))
    for key, path in files.items():
        print(f"  {key:8s} {path}")
    return 0


# --------------------------------------------------------------------------- volume


def _cmd_volume(args: argparse.Namespace) -> int:
    from calib.io import load_image_to_probe, read_plus_config
    from fusion.reconstruction.pipeline import VOLUME_SUFFIXES, write_volume
    from fusion.reconstruction.volume import reconstruct_volume

    out = _check_out(args.out, "--out", VOLUME_SUFFIXES)
    settings = {}
    ip = Path(args.image_to_probe)
    if ip.suffix.lower() == ".xml" and ip.is_file():
        settings = read_plus_config(ip).volume_reconstruction or {}
    p = load_image_to_probe(args.image_to_probe)
    if args.spacing is not None:
        spacing = parse_numbers(args.spacing, "--spacing", (1, 3), positive=True).tolist()
    else:
        spacing = list(settings.get("OutputSpacing", (0.5,)))
    if args.clip is not None:
        clip = parse_numbers(args.clip, "--clip", 4).tolist()
    elif "ClipRectangleOrigin" in settings and "ClipRectangleSize" in settings:
        clip = [*settings["ClipRectangleOrigin"], *settings["ClipRectangleSize"]]
    else:
        clip = None
    interp = args.interpolation or str(settings.get("Interpolation", "linear")).lower()
    if interp not in ("nearest", "linear"):
        raise ValueError(f"interpolation: {interp!r} is not nearest or linear")
    fill = args.fill_holes or str(settings.get("FillHoles", "OFF")).upper() == "ON"
    t0 = time.perf_counter()
    seq = _read_sequence(args.sequence)
    image, info = reconstruct_volume(seq, p, args.reference, spacing, clip, interp, fill)
    write_volume(out, image)
    print(f"volume: {info['frames_used']} of {info['frames']} frames, {interp}, mean compounding"
          f"{', holes filled' if fill else ''}; {info['size'][0]}×{info['size'][1]}×"
          f"{info['size'][2]} voxels of {', '.join(f'{s:g}' for s in info['spacing'])} mm, "
          f"origin ({', '.join(f'{o:.3f}' for o in info['origin'])}) in {args.reference}; "
          f"{time.perf_counter() - t0:.1f} s")
    print(f"  volume  {out}")
    return 0


# --------------------------------------------------------------------------- batch


def _cmd_batch(args: argparse.Namespace) -> int:
    from calib.io import check_output
    from fusion.reconstruction.batch import read_manifest, run_batch, summary_table, write_summary

    out = check_output(args.out, "--out", folder=True)
    jobs = read_manifest(args.manifest, out)
    out.mkdir(parents=True, exist_ok=True)
    rows = run_batch(jobs, workers=args.workers, dask=args.dask, threads=args.threads)
    files = write_summary(rows, out)
    print(summary_table(rows))
    failed = [r for r in rows if r["status"] == "failed"]
    done = sum(r["status"] == "done" for r in rows)
    skipped = sum(r["status"] == "skipped" for r in rows)
    print(f"\n{done} done, {skipped} skipped, {len(failed)} failed; summary in {files['json']}")
    if failed:
        print(f"usnav reconstruct: error: {len(failed)} of {len(rows)} scans failed "
              f"(first: {failed[0]['scan']}: {failed[0]['error']})", file=sys.stderr)
        return 1
    return 0


def add_reconstruct_commands(subparsers: argparse._SubParsersAction) -> None:
    """Register ``usnav reconstruct femur``, ``volume`` and ``batch``."""
    p = subparsers.add_parser(
        "femur", help="bone surface mesh from a robot-swept sequence (seed 002)",
        description="Denoise (MAP-TV Rayleigh), align (NCC), segment (active contour, eq. 4-5), "
        "compound by the calibration chain (eq. 1-2) and mesh (marching cubes) one sweep.")
    p.add_argument("--sequence", required=True, help="tracked sequence (.igs.mha, .seq.nrrd, ...)")
    p.add_argument("--image-to-probe", metavar="T", help="Image→Probe: a 4×4 file or a PLUS XML "
                   "(default: the sequence's ImageToProbe transform)")
    p.add_argument("--reference", default="Tracker", help="frame of the output (default Tracker)")
    p.add_argument("--out", default="femur.stl", help="mesh file .stl/.vtk/.ply (default "
                   "femur.stl)")
    p.add_argument("--volume-out", help="compounded denoised volume (.nrrd, .mha, .nii.gz)")
    p.add_argument("--report", help="PNG picture of the stages and the mesh")
    p.add_argument("--contours", metavar="PNG", help="PNG of every frame with the bone surface "
                   "found (red) and the mesh cut by the frame's plane (cyan)")
    p.add_argument("--init-box", metavar="U0,V0,U1,V1",
                   help="initial curve on the first frame, pixels (default: found automatically)")
    p.add_argument("--segmentation", choices=("auto", "contour", "echo"), default="auto",
                   help="contour: seed 002's eq. 4-5 from the init box or the automatic start; "
                   "echo: the bone echo found by its shadow and continuity (real B-mode); "
                   "auto (default): contour where its automatic start finds the bone, else echo")
    p.add_argument("--voxel", type=float, default=0.3, help="voxel size in the image plane, mm")
    p.add_argument("--smooth", type=int, default=20, help="Taubin smoothing iterations (20)")
    p.add_argument("--decimate", type=float, default=0.0, help="fraction of triangles to remove")
    p.add_argument("--no-align", action="store_true", help="trust the poses, skip NCC alignment")
    p.set_defaults(func=_cmd_femur)

    v = subparsers.add_parser(
        "volume", help="freehand compounding of tracked frames, as PLUS does it",
        description="Paste every frame into a voxel grid in the reference frame (nearest or "
        "linear splatting, mean compounding); the grid is PLUS's: the reference axes, the "
        "bounding box of the clipped frames.")
    v.add_argument("--sequence", required=True, help="tracked sequence")
    v.add_argument("--image-to-probe", required=True, metavar="T",
                   help="Image→Probe: a 4×4 file or a PLUS XML (whose VolumeReconstruction "
                   "settings become the defaults)")
    v.add_argument("--reference", default="Reference", help="output frame (default Reference)")
    v.add_argument("--spacing", help="voxel size, one value or x,y,z mm (default 0.5 or the "
                   "XML's)")
    v.add_argument("--clip", metavar="X,Y,W,H", help="clip rectangle in pixels")
    v.add_argument("--interpolation", choices=("nearest", "linear"), default=None,
                   help="default linear or the XML's")
    v.add_argument("--fill-holes", action="store_true", help="fill voxels no pixel reached")
    v.add_argument("--out", required=True, help="volume file (.mha, .nrrd, .nii.gz)")
    v.set_defaults(func=_cmd_volume)

    b = subparsers.add_parser(
        "batch", help="reconstruct many scans from a manifest (resumable)",
        description="Run the femur job on every scan of a CSV/JSON manifest (columns sequence, "
        "image_to_probe, reference, name); skips scans already done, records failures and "
        "goes on, ends with a summary table.")
    b.add_argument("manifest", help="manifest .csv or .json")
    b.add_argument("--out", required=True, metavar="DIR", help="output folder")
    b.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    b.add_argument("--dask", metavar="ADDRESS", help="run on this Dask scheduler instead "
                   "(e.g. tcp://scheduler:8786)")
    b.add_argument("--threads", type=int, default=None,
                   help="ITK/torch/OpenCV threads per worker (default 1 with several workers "
                   "or Dask, all for one local worker)")
    b.set_defaults(func=_cmd_batch)
