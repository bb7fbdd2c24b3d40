"""``usnav register slice``, ``usnav register fuse`` and ``usnav bench slice-registration``.

The intraoperative half of seed 003's decoupled registration (§IV-C,
Algorithm 1; :mod:`fusion.mrf`): ``register slice`` finds ``us2d_from_us3d``
for one 2D US image and the 3D US volume, ``register fuse`` chains it with
the preoperative ``us3d_from_ct`` into ``us2d_from_ct = us2d_from_us3d @
us3d_from_ct``. The benchmark follows seed 003 §V-B (15 pairs, 3 starts
each within 15 mm and 0.6 rad of the truth) on the digital abdomen
(:mod:`fusion.slice_pairs`) and prints both presets beside the paper's
figures (0.526 → 0.016 rad, 13.39 → 1.94 mm, about 120 s on 8 cores).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

__all__ = ["add_register_commands", "add_benchmarks", "read_us2d", "run_slice_benchmark"]

_NO_SPACING_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
PAPER_FIGURES = {"registrations": 45, "rotation_before": 0.526, "rotation_after": 0.016,
                 "translation_before": 13.39, "translation_after": 1.94, "seconds": 120.0}
SUCCESS = {"rotation_rad": 0.05, "translation_mm": 5.0}


def succeeded(rotation_rad, translation_mm) -> np.ndarray:
    """Seed 003 §V-B's success of registrations: within 0.05 rad and 5 mm of the truth."""
    return ((np.asarray(rotation_rad) <= SUCCESS["rotation_rad"])
            & (np.asarray(translation_mm) <= SUCCESS["translation_mm"]))


# --------------------------------------------------------------------------- inputs


def _parse_numbers(text: str, n: int, flag: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.replace(",", " ").split()])
    except ValueError:
        raise ValueError(f"{flag}: expected {n} comma-separated numbers, got {text!r}") from None
    if values.size != n or not np.all(np.isfinite(values)):
        raise ValueError(f"{flag}: expected {n} finite numbers, got {text!r}")
    return values


def _spacing_arg(text: str | None) -> np.ndarray | None:
    if text is None:
        return None
    try:
        sp = np.array([float(v) for v in text.replace(",", " ").split()])
    except ValueError:
        raise ValueError(f"--spacing: expected one or two numbers (mm), got {text!r}") from None
    if sp.size == 1:
        sp = np.repeat(sp, 2)
    if sp.size != 2 or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise ValueError(f"--spacing: expected one or two positive numbers (mm), got {text!r}")
    return sp


def _gray(arr: np.ndarray, path: Path) -> np.ndarray:
    """(rows, cols) scalar pixels; colour frames become the mean of their channels."""
    if arr.ndim == 3 and arr.shape[-1] in (3, 4):
        arr = arr[..., :3].astype(np.float64).mean(axis=-1)
    if arr.ndim != 2:
        raise ValueError(f"{path}: expected a 2D image, got pixel array of shape {arr.shape}")
    return arr


def read_us2d(path, frame: int | None = None, spacing=None):
    """Pixels (rows, cols) and spacing (sx, sy) mm of a 2D US image or frame K of a sequence.

    MHA/NRRD/NIfTI images carry their spacing; ``spacing`` must then agree
    with it. PNG/JPEG/BMP/TIFF carry none, so ``spacing`` is required. A PLUS
    sequence stores ``1 1`` (its mm scale lives in the Image→Probe
    calibration), so for a frame ``spacing`` is required unless the file
    holds a real one, and must agree with a real one.
    """
    import SimpleITK as sitk

    from calib.io import FileFormatError, read_sequence

    p = Path(path)
    if not p.is_file():
        raise FileFormatError(p, "no such 2D US file")
    given = None if spacing is None else np.asarray(spacing, dtype=np.float64)
    if frame is not None:
        seq = read_sequence(p)
        if not (0 <= frame < seq.n_frames):
            raise ValueError(f"--frame: {frame} is outside the sequence's {seq.n_frames} frames")
        own = np.asarray(seq.spacing, dtype=np.float64)
        placeholder = np.allclose(own, 1.0)
        if given is None:
            if placeholder:
                raise ValueError(f"{p}: the sequence stores pixel spacing 1 1 (PLUS's "
                                 "placeholder); give the mm per pixel with --spacing")
            given = own
        elif not placeholder and not np.allclose(given, own, rtol=1e-6):
            raise ValueError(f"--spacing {given.tolist()} does not match the spacing "
                             f"{own.tolist()} stored in {p} (mismatched spacing)")
        return _gray(np.asarray(seq.frames[frame]), p), (float(given[0]), float(given[1]))
    try:
        image = sitk.ReadImage(str(p))
    except RuntimeError as exc:
        raise FileFormatError(p, f"cannot read the 2D US image ({str(exc).splitlines()[0]})"
                              ) from None
    if image.GetDimension() == 3:
        if image.GetSize()[2] != 1:
            raise ValueError(f"{p}: holds {image.GetSize()[2]} frames; pick one with --frame K")
        image = image[:, :, 0]
    own = np.asarray(image.GetSpacing(), dtype=np.float64)
    arr = _gray(sitk.GetArrayFromImage(image), p)
    if p.name.lower().endswith(_NO_SPACING_SUFFIXES):
        if given is None:
            raise ValueError(f"{p}: this format stores no pixel spacing; give it with --spacing")
    elif given is None:
        given = own
    elif not np.allclose(given, own, rtol=1e-6):
        raise ValueError(f"--spacing {given.tolist()} does not match the spacing {own.tolist()} "
                         f"stored in {p} (mismatched spacing)")
    return arr, (float(given[0]), float(given[1]))


def _read_mask(path: str, shape) -> np.ndarray:
    import SimpleITK as sitk

    from calib.io import FileFormatError

    p = Path(path)
    if not p.is_file():
        raise FileFormatError(p, "no such fan mask file")
    try:
        image = sitk.ReadImage(str(p))
    except RuntimeError as exc:
        raise FileFormatError(p, f"cannot read the fan mask ({str(exc).splitlines()[0]})"
                              ) from None
    arr = sitk.GetArrayFromImage(image)
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    arr = _gray(arr, p)
    if arr.shape != tuple(shape):
        raise ValueError(f"--fan-mask: {arr.shape[1]}×{arr.shape[0]} pixels, the 2D image is "
                         f"{shape[1]}×{shape[0]}")
    return arr != 0


def _read_volume(path: str):
    from calib.io.images import read_image

    return read_image(path, "3D US volume")


def read_named_transform(path: str, name: str) -> np.ndarray:
    """One 4×4 from any transform file; a JSON holding several must have ``name``."""
    from calib.io import FileFormatError, read_transform, read_transforms_json

    p = Path(path)
    if p.suffix.lower() == ".json" and p.is_file():
        found = read_transforms_json(p)
        if name in found:
            return found[name]
        if len(found) == 1:
            return next(iter(found.values()))
        raise FileFormatError(p, f"holds {', '.join(found)}; none is named {name!r}")
    return read_transform(p)


# --------------------------------------------------------------------------- register


def overlay_figure(path, pixels, fan, before, after) -> None:
    """PNG: the 2D image beside the initial and the registered slice (seed 003 Fig. 9)."""
    # A Figure of its own, not pyplot: no backend switch, no global state for callers
    # (a notebook keeps showing its figures).
    from matplotlib.figure import Figure

    from calib.io import atomic_path

    fig = Figure(figsize=(12, 4), dpi=100)
    axes = fig.subplots(1, 3)
    vmax = float(np.percentile(pixels[fan], 99.5)) if fan.any() else 255.0
    for ax, (title, img) in zip(axes, (("2D US", np.where(fan, pixels, 0)),
                                       ("slice at the initial pose", before),
                                       ("slice at the registered pose", after)), strict=True):
        ax.imshow(img, cmap="gray", vmin=0.0, vmax=vmax)
        ax.set_title(title)
        ax.axis("off")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")


def _register_slice(args: argparse.Namespace) -> int:
    import torch

    from calib import transforms as tf
    from calib.io import atomic_write
    from calib.io.json_text import dumps, jsonable
    from fusion import mrf, slicing

    if args.init is not None and args.init_transform is not None:
        raise ValueError("--init and --init-transform: give one or the other")
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads: expected a positive integer, got {args.threads}")
        torch.set_num_threads(args.threads)
    spacing = _spacing_arg(args.spacing)
    pixels, sp = read_us2d(args.us2d, args.frame, spacing)
    fan = _read_mask(args.fan_mask, pixels.shape) if args.fan_mask else None
    volume = slicing.check_volume(_read_volume(args.us3d), str(args.us3d))
    if args.init_transform is not None:
        init = tf.euler_from_transform(read_named_transform(args.init_transform, "us2d_from_us3d"))
    elif args.init is not None:
        init = _parse_numbers(args.init, 6, "--init")
    else:
        init = np.zeros(6)
    if args.max_motion.strip().lower() == "none":
        max_motion = None
    else:
        max_motion = _parse_numbers(args.max_motion, 2, "--max-motion")
    result = mrf.register_slice(volume, pixels, sp, init, preset=args.preset,
                                similarity=args.similarity, mask=fan, max_motion=max_motion,
                                seed=args.seed, device=args.device)
    doc = result.to_dict()
    doc = {"transforms": {"us2d_from_us3d": {"matrix": result.us2d_from_us3d.tolist(),
                                             "units": "mm"}},
           **doc, "us3d": str(args.us3d), "us2d": str(args.us2d), "frame": args.frame,
           "pixel_spacing": list(sp)}
    text = dumps(jsonable(doc)) + "\n"
    if args.overlay:
        mask = np.ones(pixels.shape, bool) if fan is None else fan
        level = slicing.volume_level(volume, args.device)
        before, _ = slicing.cut_slice(level, result.params_init, pixels.shape, sp)
        after, _ = slicing.cut_slice(level, result.params, pixels.shape, sp)
        overlay_figure(args.overlay, np.asarray(pixels, float), mask, before, after)
    if args.out:
        with atomic_write(args.out) as f:
            f.write(text)
    else:
        print(text, end="")
    name = result.similarity.upper()
    print(f"us2d_from_us3d ({result.preset}): {name} {result.similarity_before:.4g} → "
          f"{result.similarity_after:.4g}, overlap {100 * result.overlap_after:.0f}%, "
          f"MRF iterations {result.iterations}, hypotheses {result.hypotheses}, "
          f"{result.seconds:.2f} s"
          + (f"; wrote {args.out}" if args.out else "")
          + (f" and {args.overlay}" if args.overlay else ""))
    return 0


def _register_fuse(args: argparse.Namespace) -> int:
    from calib import transforms as tf
    from calib.io import write_transforms_json
    from calib.io.json_text import dumps

    a = tf.check_rigid(read_named_transform(args.us2d_from_us3d, "us2d_from_us3d"))
    b = tf.check_rigid(read_named_transform(args.us3d_from_ct, "us3d_from_ct"))
    us2d_from_ct = a @ b
    meta = {"equation": "us2d_from_ct = us2d_from_us3d @ us3d_from_ct (seed 003 eq. 1)",
            "us2d_from_us3d": str(args.us2d_from_us3d), "us3d_from_ct": str(args.us3d_from_ct)}
    if args.out:
        write_transforms_json(args.out, {"us2d_from_ct": us2d_from_ct}, meta)
        print(f"us2d_from_ct = us2d_from_us3d @ us3d_from_ct; wrote {args.out}")
    else:
        print(dumps({"transforms": {"us2d_from_ct": {"matrix": us2d_from_ct.tolist(),
                                                      "units": "mm"}}, "metadata": meta}))
    return 0


def add_register_commands(sub: argparse._SubParsersAction) -> None:
    """``usnav register slice`` and ``usnav register fuse``."""
    from fusion import mrf

    s = sub.add_parser(
        "slice", help="2D US to 3D US: us2d_from_us3d (seed 003 Alg. 1, or multi-start)",
        description="Find the rigid us2d_from_us3d that makes the 2D US image match the slice "
        "of the 3D US volume (seed 003 §IV-C). --preset paper is Algorithm 1: the six-node "
        "MRF on a three-level pyramid; --preset fast screens the prior box and refines "
        "several hypotheses down the pyramid. "
        "Parameters are (rx, ry, rz, tx, ty, tz) of us2d_from_us3d itself, radians and mm, "
        "R = Rz·Rx·Ry; us2d has its origin at the centre of pixel (0, 0), x along columns, "
        "y along rows. The volume's frame is its physical space as SimpleITK reads it.")
    s.add_argument("--us3d", required=True, help="3D US volume (NRRD, MHA, NIfTI, ...)")
    s.add_argument("--us2d", required=True, help="2D US image (MHA, NRRD, PNG + --spacing) or a "
                   "sequence file with --frame")
    s.add_argument("--frame", type=int, help="frame K of a PLUS sequence file")
    s.add_argument("--spacing", help="pixel spacing sx[,sy] in mm (PNG and PLUS sequences)")
    s.add_argument("--fan-mask", help="image of the 2D image's size, nonzero inside the "
                   "ultrasound fan (default: every pixel)")
    s.add_argument("--init", help="start rx,ry,rz,tx,ty,tz (rad, mm): the transform at the "
                   "reference breath-hold; write --init=-0.1,... when it starts with '-'")
    s.add_argument("--init-transform", help="start as a 4x4 us2d_from_us3d file (.json, .tfm, "
                   ".txt); default identity")
    s.add_argument("--preset", choices=sorted(mrf.PRESETS), default="fast",
                   help="fast (default) or paper (seed 003's settings exactly; minutes to hours)")
    s.add_argument("--similarity", choices=mrf.SIMILARITIES, default="ssd",
                   help="ssd (seed 003) or ncc (images whose gain differs)")
    s.add_argument("--max-motion", default=",".join(str(v) for v in mrf.DEFAULT_MAX_MOTION),
                   help="prior: farthest each parameter may move from the start, ROT_RAD,"
                   "TRANS_MM (default %(default)s), or 'none'")
    s.add_argument("--seed", type=int, default=0, help="seed of the pixel subsets (0)")
    s.add_argument("--device", default="auto", help="auto (cuda if available), cpu or cuda")
    s.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    s.add_argument("--out", help="result JSON (default: print it)")
    s.add_argument("--overlay", help="PNG: the 2D image beside the initial and registered slice")
    s.set_defaults(func=_register_slice)

    f = sub.add_parser(
        "fuse", help="us2d_from_ct = us2d_from_us3d @ us3d_from_ct",
        description="Chain the intraoperative us2d_from_us3d (register slice) with the "
        "preoperative us3d_from_ct (register vessels) into us2d_from_ct (seed 003 eq. 1).")
    f.add_argument("--us2d-from-us3d", required=True, help="transform file or register-slice "
                   "result JSON")
    f.add_argument("--us3d-from-ct", required=True, help="transform file or register-vessels "
                   "result JSON")
    f.add_argument("--out", help="us2d_from_ct JSON (default: print it)")
    f.set_defaults(func=_register_fuse)


# --------------------------------------------------------------------------- benchmark


def _start(rng: np.random.Generator, truth: np.ndarray, level, fan_points, max_tries: int = 200):
    """A §V-B start: truth + U(±0.6 rad) and U(±15 mm) per parameter, redrawn if it misses."""
    from fusion import slicing

    for tries in range(1, max_tries + 1):
        dev = np.concatenate([rng.uniform(-0.6, 0.6, 3), rng.uniform(-15.0, 15.0, 3)])
        _, inside = slicing.sample_slices(level, (truth + dev)[None], fan_points)
        if inside.mean() >= slicing.MIN_OVERLAP:
            return truth + dev, tries
    raise ValueError("benchmark: no start within the protocol keeps a quarter of the fan in "
                     "the volume")


def _fan_tre(fan_points: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance (mm) between where two us2d_from_us3d put the fan pixels in us3d."""
    from calib import transforms as tf

    q = np.column_stack([fan_points, np.zeros(len(fan_points))])
    pa = tf.apply(tf.invert(a), q)
    pb = tf.apply(tf.invert(b), q)
    return float(np.mean(np.linalg.norm(pa - pb, axis=1)))


def _row(name: str, runs: list[dict], note: str = "") -> dict:
    def col(key):
        return np.array([r[key] for r in runs], dtype=float)

    rb, ra, tb, ta = (col(k) for k in ("rot_before", "rot_after", "trans_before", "trans_after"))
    ok = succeeded(ra, ta)
    return {
        "preset": name,
        "registrations": len(runs),
        "rotation before mean / max (rad)": f"{rb.mean():.3f} / {rb.max():.3f}",
        "rotation after mean / max (rad)": f"{ra.mean():.3f} / {ra.max():.3f}",
        "translation before mean / max (mm)": f"{tb.mean():.2f} / {tb.max():.2f}",
        "translation after mean / max (mm)": f"{ta.mean():.2f} / {ta.max():.2f}",
        "fan TRE after mean (mm)": f"{col('fan_tre_after').mean():.2f}",
        "success": f"{100 * ok.mean():.0f} %",
        "s / registration": f"{col('seconds').mean():.2f}",
        "note": note,
        "_numbers": {"rotation_before_mean": rb.mean(), "rotation_before_max": rb.max(),
                     "rotation_after_mean": ra.mean(), "rotation_after_max": ra.max(),
                     "translation_before_mean": tb.mean(), "translation_before_max": tb.max(),
                     "translation_after_mean": ta.mean(), "translation_after_max": ta.max(),
                     "fan_tre_after_mean": col("fan_tre_after").mean(),
                     "success_rate": ok.mean(), "seconds_mean": col("seconds").mean()},
    }


def run_slice_benchmark(pairs: int = 15, starts: int = 3, size: str = "paper",
                        presets=("fast", "paper"), paper_registrations: int | None = None,
                        seed: int = 0, device="cpu", similarity: str = "ssd",
                        progress=None) -> tuple[list[dict], dict, list[dict]]:
    """Seed 003 §V-B on the digital abdomen; returns (table rows, settings, per-run records).

    ``pairs`` pairs come from ``ceil(pairs / 3)`` phantom anatomies (three probe
    poses each); every pair gets ``starts`` starts. ``paper_registrations``
    limits the paper preset to that many registrations spread evenly over the
    run (it takes tens of minutes each on a CPU); the fast preset also runs on
    exactly those, so the speed ratio compares the same registrations.
    """
    from fusion import mrf, slicing
    from fusion.slice_pairs import make_slice_pairs

    if pairs < 1 or starts < 1:
        raise ValueError(f"benchmark: pairs and starts must be positive, got {pairs}, {starts}")
    for p in presets:
        if p not in mrf.PRESETS:
            raise ValueError(f"--presets: unknown preset {p!r} (have {sorted(mrf.PRESETS)})")
    say = progress or (lambda text: None)
    records: list[dict] = []
    sim_seconds = pyramid_seconds = 0.0
    n_anatomies = math.ceil(pairs / 3)
    total = pairs * starts
    if paper_registrations is None or paper_registrations >= total:
        paper_set = set(range(total))
    else:  # spread over the pairs
        paper_set = {int(round(i)) for i in np.linspace(0, total - 1, max(paper_registrations, 0))}
    index = 0
    for a in range(n_anatomies):
        t0 = time.perf_counter()
        made = make_slice_pairs(seed + 3 + a, poses=min(3, pairs - 3 * a), size=size,
                                breath_hold_s=0.5 * (a % 4), device=device)
        sim_seconds += time.perf_counter() - t0
        t0 = time.perf_counter()
        # One pyramid per distinct volume_axes, with every factor the presets need.
        by_axes: dict = {}
        for p in presets:
            by_axes.setdefault(mrf.PRESETS[p].volume_axes, set()).update(
                lv.factor for lv in mrf.PRESETS[p].levels)
        built = {axes: slicing.volume_pyramid(made[0].us3d,
                                              tuple(sorted(f | {1}, reverse=True)), device,
                                              axes=axes) for axes, f in by_axes.items()}
        pyramids = {p: built[mrf.PRESETS[p].volume_axes] for p in presets}
        pyramid_seconds += time.perf_counter() - t0
        full = next(lv for lv in pyramids[presets[0]] if lv.factor == 1)
        for pair in made:
            fan_idx = np.flatnonzero(pair.fan.reshape(-1))
            cols = pair.fan.shape[1]
            v, u = np.divmod(fan_idx, cols)
            fan_points = np.column_stack([u * pair.spacing[0], v * pair.spacing[1]])
            rng = np.random.default_rng([seed, 6, pair.seed, pair.pose])
            for s in range(starts):
                init, tries = _start(rng, pair.params, full, fan_points[::7])
                rec = {"pair": index, "phantom_seed": pair.seed, "pose": pair.pose, "start": s,
                       "start_draws": tries, "truth": pair.params.tolist(),
                       "init": init.tolist()}
                for preset in presets:
                    if preset == "paper" and len(records) not in paper_set:
                        continue
                    res = mrf.register_slice(pyramids[preset], pair.us2d, pair.spacing, init,
                                             preset=preset, similarity=similarity,
                                             mask=pair.fan, seed=len(records), device=device)
                    rec[preset] = {
                        "params": res.params.tolist(),
                        "rot_before": float(np.linalg.norm(init[:3] - pair.params[:3])),
                        "trans_before": float(np.linalg.norm(init[3:] - pair.params[3:])),
                        "rot_after": float(np.linalg.norm(res.params[:3] - pair.params[:3])),
                        "trans_after": float(np.linalg.norm(res.params[3:] - pair.params[3:])),
                        "fan_tre_after": _fan_tre(fan_points, res.us2d_from_us3d,
                                                  pair.us2d_from_us3d),
                        "seconds": res.seconds, "iterations": res.iterations,
                        "slices": res.slices, "similarity_before": res.similarity_before,
                        "similarity_after": res.similarity_after}
                    r = rec[preset]
                    say(f"pair {index} start {s} {preset}: {r['rot_before']:.3f} rad "
                        f"{r['trans_before']:.1f} mm → {r['rot_after']:.4f} rad "
                        f"{r['trans_after']:.2f} mm in {r['seconds']:.2f} s")
                records.append(rec)
            index += 1
    rows = []
    n_paper = len([r for r in records if "paper" in r])
    for preset in presets:
        runs = [r[preset] for r in records if preset in r]
        if not runs:
            continue
        note = ""
        if preset == "paper" and n_paper < len(records):
            note = f"{n_paper} of the {len(records)} registrations only (run time)"
        rows.append(_row(preset, runs, note))
    if "paper" in presets and "fast" in presets and 0 < n_paper < len(records):
        same = [r["fast"] for r in records if "paper" in r]
        rows.append(_row("fast", same, f"the paper preset's {n_paper} registrations"))
    speed = None
    both = [r for r in records if "paper" in r and "fast" in r]
    if both:
        speed = (np.mean([r["paper"]["seconds"] for r in both])
                 / np.mean([r["fast"]["seconds"] for r in both]))
    rows.append({"preset": "seed 003 (paper's figures)", "registrations": 45,
                 "rotation before mean / max (rad)": "0.526 / —",
                 "rotation after mean / max (rad)": "0.016 / —",
                 "translation before mean / max (mm)": "13.39 / —",
                 "translation after mean / max (mm)": "1.94 / —",
                 "fan TRE after mean (mm)": "—", "success": "—",
                 "s / registration": "≈120", "note": "CIRS 057A phantom, 8-core i7-9700K"})
    settings = {
        "protocol": "seed 003 §V-B: starts = truth + U(±0.6 rad) and U(±15 mm) per parameter, "
                    "redrawn while under a quarter of the fan falls in the volume",
        "pairs": pairs, "starts": starts, "size": size, "presets": list(presets),
        "paper_registrations": n_paper, "similarity": similarity, "device": str(device),
        "success": SUCCESS, "rotation_error": "Euclidean distance of (rx, ry, rz) (seed 003)",
        "translation_error": "Euclidean distance of (tx, ty, tz) (seed 003)",
        "fan_tre": "mean distance in us3d between true and registered fan pixel positions",
        "seconds": "per registration, with the 2D image's pyramid; the volume's pyramid is "
                   "built once per 3D US (before the breath-hold)",
        "speedup_paper_over_fast": speed, "simulation_seconds": sim_seconds,
        "volume_pyramid_seconds": pyramid_seconds,
    }
    return rows, settings, records


COLUMNS = ["preset", "registrations", "rotation before mean / max (rad)",
           "rotation after mean / max (rad)", "translation before mean / max (mm)",
           "translation after mean / max (mm)", "fan TRE after mean (mm)", "success",
           "s / registration", "note"]


def _bench(args: argparse.Namespace) -> int:
    import sys

    import torch

    from calib.benchmarking import report

    if args.threads < 1:
        raise ValueError(f"--threads: expected a positive integer, got {args.threads}")
    torch.set_num_threads(args.threads)
    presets = tuple(p.strip() for p in args.presets.split(",") if p.strip())
    pairs = args.pairs if args.pairs is not None else (3 if args.quick else 15)
    starts = args.starts if args.starts is not None else (1 if args.quick else 3)
    size = args.size if args.size is not None else ("small" if args.quick else "paper")
    paper_n = args.paper_registrations
    if paper_n is None:
        paper_n = 1 if args.quick else 3
    rows, settings, records = run_slice_benchmark(
        pairs, starts, size, presets, paper_n if paper_n >= 0 else None, args.seed,
        args.device, args.similarity,
        progress=None if args.quiet else (lambda t: print(t, file=sys.stderr, flush=True)))
    settings["threads"] = args.threads
    numbers = [{k: v for k, v in r.items() if k != "_numbers"} | r.get("_numbers", {})
               for r in rows]
    table_rows = [{k: v for k, v in r.items() if k != "_numbers"} for r in rows]
    out = args.out
    report("slice-registration", table_rows, None, settings, COLUMNS)
    if settings["speedup_paper_over_fast"] is not None:
        print(f"\npaper preset / fast preset time on the same registrations: "
              f"{settings['speedup_paper_over_fast']:.0f}×")
    if out is not None:
        from calib.benchmarking import write_benchmark_json

        target = Path(out)
        target = target / "slice-registration.json" if target.suffix != ".json" else target
        write_benchmark_json(target, "slice-registration", numbers,
                             settings | {"registrations": records})
        print(f"\nwrote {target}")
    return 0


def add_benchmarks(bench: argparse._SubParsersAction) -> None:
    """``usnav bench slice-registration``."""
    p = bench.add_parser(
        "slice-registration", help="2D US–3D US registration, seed 003 §V-B protocol",
        description="Seed 003 §V-B on the digital abdomen: 15 pairs of a 3D US (460×375×128 at "
        "0.34×0.34×0.66 mm) and a 2D US (600×500 at 0.25 mm) with independent speckle, 3 "
        "starts each within 15 mm and 0.6 rad; both presets in the same run, beside the "
        "paper's 0.526 → 0.016 rad, 13.39 → 1.94 mm, ≈120 s.")
    p.add_argument("--quick", action="store_true",
                   help="3 pairs, 1 start, the small phantom, 1 paper-preset registration")
    p.add_argument("--pairs", type=int, help="pairs (15; quick 3)")
    p.add_argument("--starts", type=int, help="starts per pair (3; quick 1)")
    p.add_argument("--size", choices=("paper", "small"), help="phantom size (paper; quick small)")
    p.add_argument("--presets", default="fast,paper", help="comma list (fast,paper)")
    p.add_argument("--paper-registrations", type=int,
                   help="run the paper preset on the first N registrations only (3; quick 1; "
                   "-1 for all: hours on a CPU)")
    p.add_argument("--similarity", choices=("ssd", "ncc"), default="ssd")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (1)")
    p.add_argument("--device", default="cpu", help="cpu (default), cuda or auto")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--out", metavar="DIR", help="folder (or .json file) for the JSON report")
    p.set_defaults(func=_bench)
