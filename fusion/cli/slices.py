"""``usnav register slice`` and ``usnav register fuse``: the 2D US–3D US registration.

The intraoperative half of seed 003's decoupled registration (§IV-C,
Algorithm 1; :mod:`fusion.mrf`): ``register slice`` finds ``us2d_from_us3d``
for one 2D US image and the 3D US volume, ``register fuse`` chains it with
the preoperative ``us3d_from_ct`` into ``us2d_from_ct = us2d_from_us3d @
us3d_from_ct``.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from calib.io.numbers import parse_numbers
from fusion.choices import DEFAULT_MAX_MOTION, SIMILARITIES, SLICE_PRESETS

if TYPE_CHECKING:
    import numpy as np

__all__ = ["add_register_commands"]



# --------------------------------------------------------------------------- inputs


def _spacing_arg(text: str | None) -> np.ndarray | None:
    import numpy as np

    if text is None:
        return None
    sp = parse_numbers(text, "--spacing", (1, 2), positive=True)
    return np.repeat(sp, 2) if sp.size == 1 else sp


def _read_volume(path: str):
    from calib.io.images import read_image

    return read_image(path, "3D US volume")


def _rigid_arg(path: str, flag: str, name: str) -> np.ndarray:
    """A rigid transform from the file given as ``flag``; errors name the flag and the file."""
    from calib import transforms as tf
    from calib.io import about_flag
    from fusion.slice_io import read_named_transform

    with about_flag(flag):
        matrix = read_named_transform(path, name)
    return tf.check_rigid(matrix, f"{flag} {path}")


def _euler_start(path: str) -> np.ndarray:
    """``--init-transform``: the start parameters of a rigid us2d_from_us3d file."""
    from calib import transforms as tf

    return tf.euler_from_transform(_rigid_arg(path, "--init-transform", "us2d_from_us3d"))


# --------------------------------------------------------------------------- register


def _register_slice(args: argparse.Namespace) -> int:
    import sys

    import numpy as np
    import torch

    from calib.io import atomic_write, check_output
    from calib.io.json_text import dumps, jsonable
    from fusion import mrf, slicing
    from fusion.slice_io import overlay_figure, read_fan_mask, read_us2d

    if args.init is not None and args.init_transform is not None:
        raise ValueError("--init and --init-transform: give one or the other")
    for flag, path in (("--out", args.out), ("--overlay", args.overlay)):
        if path:
            check_output(path, flag)  # fail now, not after the registration
    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f"--threads: expected a positive integer, got {args.threads}")
        torch.set_num_threads(args.threads)
    spacing = _spacing_arg(args.spacing)
    pixels, sp = read_us2d(args.us2d, args.frame, spacing)
    fan = read_fan_mask(args.fan_mask, pixels.shape) if args.fan_mask else None
    volume = slicing.check_volume(_read_volume(args.us3d), str(args.us3d))
    if args.init_transform is not None:
        init = _euler_start(args.init_transform)
    elif args.init is not None:
        init = parse_numbers(args.init, "--init", 6)
    else:
        init = np.zeros(6)
    if args.max_motion.strip().lower() == "none":
        max_motion = None
    else:
        max_motion = parse_numbers(args.max_motion, "--max-motion", 2)
    from calib.progress import heartbeat

    with heartbeat("register slice"):  # the pyramid and the search: a line every 5 s
        if args.no_cache:
            levels, how = mrf.prepare_volume(volume, args.preset, args.device), "off"
        else:
            from fusion.mrf.cache import cached_pyramid

            levels, how = cached_pyramid(volume, args.us3d, args.preset, args.device,
                                         warn=lambda text: print(text, file=sys.stderr))
        result = mrf.register_slice(levels, pixels, sp, init, preset=args.preset,
                                    similarity=args.similarity, mask=fan,
                                    max_motion=max_motion, seed=args.seed, device=args.device)
    doc = result.to_dict()
    doc = {"transforms": {"us2d_from_us3d": {"matrix": result.us2d_from_us3d.tolist(),
                                             "units": "mm"}},
           **doc, "us3d": str(args.us3d), "us2d": str(args.us2d), "frame": args.frame,
           "pixel_spacing": list(sp), "pyramid_cache": how}
    text = dumps(jsonable(doc)) + "\n"
    if args.overlay:
        mask = np.ones(pixels.shape, bool) if fan is None else fan
        level = next(lv for lv in levels if lv.key == (1, 0.0))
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
    from calib.io import check_output, write_transforms_json
    from calib.io.json_text import dumps

    if args.out:
        check_output(args.out, "--out")
    a = _rigid_arg(args.us2d_from_us3d, "--us2d-from-us3d", "us2d_from_us3d")
    b = _rigid_arg(args.us3d_from_ct, "--us3d-from-ct", "us3d_from_ct")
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
    s.add_argument("--preset", choices=sorted(SLICE_PRESETS), default="fast",
                   help="fast (default) or paper (seed 003's settings exactly; minutes to hours)")
    s.add_argument("--similarity", choices=SIMILARITIES,
                   help="ssd (seed 003), ncc (images whose gain differs) or lncc (local 3x3-"
                   "patch NCC); default the preset's own: fast ncc, paper ssd")
    s.add_argument("--max-motion", default=",".join(str(v) for v in DEFAULT_MAX_MOTION),
                   help="prior: farthest each parameter may move from the start, ROT_RAD,"
                   "TRANS_MM (default %(default)s), or 'none'")
    s.add_argument("--seed", type=int, default=0, help="seed of the pixel subsets (0)")
    s.add_argument("--device", default="auto", help="auto (cuda if available), cpu or cuda")
    s.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    s.add_argument("--no-cache", action="store_true",
                   help="build the volume's pyramid afresh and write no cache file (default: "
                   "reuse or write <us3d>.usnav-pyramid-<key>.npz beside the volume, the key "
                   "a hash of its pixels, geometry and the preset's pyramid)")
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


