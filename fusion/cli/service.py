"""``usnav serve`` and ``usnav session create|show``: run the service, assemble its sessions.

Mounted by :mod:`fusion.cli`. Heavy
imports (torch, SimpleITK) happen when a command runs, not when the parser
is built.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from pathlib import Path

from calib.io.numbers import parse_numbers

__all__ = ["add_serve_command", "add_session_commands", "serve", "main"]


def _add_serve_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--session", required=True, metavar="DIR",
                   help="session folder (made by `usnav session create`)")
    p.add_argument("--host", help="OpenIGTLink bind address (session setting, default "
                   "127.0.0.1; 0.0.0.0 for every interface)")
    p.add_argument("--port", type=int, help="OpenIGTLink port (default 18944; 0 = any free)")
    p.add_argument("--http-host", help="HTTP bind address (default 127.0.0.1)")
    p.add_argument("--http-port", type=int, help="HTTP port (default 18980; 0 = any free)")
    p.add_argument("--no-http", action="store_true", help="serve OpenIGTLink only")
    p.add_argument("--plus", action="append", default=[], metavar="HOST:PORT",
                   help="also take frames and poses from this PlusServer, as its client "
                   "(repeatable, one source each; reconnects when it goes away); give the "
                   "service a --port other than PlusServer's (both default to 18944)")
    p.add_argument("--plus-image", metavar="DEVICE", help="IMAGE device taken from PlusServer "
                   "(default: the session's pairing.image_device, else any; PlusServer's is "
                   "e.g. Image_Reference)")
    p.add_argument("--plus-pose", metavar="DEVICE", help="TRANSFORM device from PlusServer that "
                   "is the flange pose, e.g. ProbeToReference (default: the session's "
                   "pairing.pose_device; needed when that is empty)")
    p.add_argument("--verbose", action="store_true", help="log every connection and rejection")
    p.set_defaults(func=serve)


def add_serve_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve", help="run the intraoperative registration service (OpenIGTLink + HTTP)",
        description="Receive live 2D US frames (IMAGE) and the imaging arm's flange pose "
        "(TRANSFORM) over OpenIGTLink, register each frame to the session's 3D US volume and "
        "send back the CT's and the target's pose in the puncture robot base (TRANSFORM, RAS "
        "'to parent' for 3D Slicer) with STRING status messages; HTTP offers /healthz, "
        "/status and POST /register. With --plus it also connects to PlusServer and takes "
        "its tracked frames. Prints one JSON line when listening; stops on SIGINT or "
        "SIGTERM. Every request and result is stored in DIR/store.sqlite.")
    _add_serve_arguments(p)


def serve(args: argparse.Namespace) -> int:
    """Run until SIGINT/SIGTERM; the signal handlers are installed here, not in the library."""
    from fusion.service.service import RegistrationService
    from fusion.service.session import load_session

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(message)s", stream=sys.stderr)
    if (args.plus_image or args.plus_pose) and not args.plus:
        raise ValueError("--plus-image, --plus-pose: only with --plus HOST:PORT")
    session = load_session(args.session)
    service = RegistrationService(session, igtl_host=args.host, igtl_port=args.port,
                                  http_host=args.http_host, http_port=args.http_port,
                                  http=False if args.no_http else None, plus=args.plus,
                                  plus_image_device=args.plus_image,
                                  plus_pose_device=args.plus_pose)
    warning = service.exposure_warning()
    if warning:  # serve anyway: the operator may mean it (a closed OR network)
        print(f"usnav serve: warning: {warning}", file=sys.stderr, flush=True)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT,
                                                                     signal.SIGTERM)}
    try:
        service.start()
        host, port = service.igtl_address
        http = service.http_address
        print(json.dumps({"event": "listening", "session": session.name,
                          "igtl": f"{host}:{port}",
                          "http": None if http is None else f"{http[0]}:{http[1]}",
                          "plus": [source.address for source in service.plus],
                          "resumed_from_request": service.engine.resumed_from}), flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        service.stop()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0


def add_session_commands(what: argparse._SubParsersAction) -> None:
    p = what.add_parser(
        "create", help="assemble a session folder from the preoperative files",
        description="Copy the 3D US volume, the transforms, the plan and the settings into a "
        "new session folder (checksummed; see `usnav serve`). Transforms are files "
        "`usnav` reads (ITK .tfm/.h5, .txt matrix, transforms .json), named <to>_from_<from>, "
        "LPS mm.")
    p.add_argument("--out", required=True, metavar="DIR", help="new session folder")
    p.add_argument("--us3d", required=True, help="3D US volume (NRRD, MHA, NIfTI, ...)")
    p.add_argument("--us3d-from-ct", required=True, metavar="T", help="3D US ← CT (vessel CPD)")
    p.add_argument("--if-from-us2d", required=True, metavar="T",
                   help="probe calibration: imaging flange ← 2D US image plane (mm, rigid)")
    p.add_argument("--pb-from-ib", required=True, metavar="T",
                   help="dual-arm calibration: puncture base ← imaging base")
    p.add_argument("--ib-from-us3d", metavar="T", help="the 3D US in the imaging base at the "
                   "reference breath-hold (the registration prior)")
    p.add_argument("--us2d-from-us3d", metavar="T", help="instead of --ib-from-us3d: the "
                   "reference 2D–3D transform T0, with --ib-from-if")
    p.add_argument("--ib-from-if", metavar="T", help="flange pose at which T0 holds")
    p.add_argument("--plan", metavar="MRK", help="Slicer point list with 'entry' and 'target'")
    p.add_argument("--entry", help="entry x,y,z in the CT (LPS mm; --entry=-1,2,3 for a "
                   "negative first value)")
    p.add_argument("--target", help="target x,y,z in the CT (LPS mm)")
    p.add_argument("--ras", action="store_true", help="--entry/--target are RAS")
    p.add_argument("--image-size", required=True, metavar="COLSxROWS",
                   help="size of the live frames, e.g. 600x500")
    p.add_argument("--spacing", required=True, metavar="SX[,SY]",
                   help="pixel spacing of the live frames in mm (x along columns)")
    p.add_argument("--fan", metavar="MASK", help="2D mask image of the ultrasound fan "
                   "(non-zero inside)")
    p.add_argument("--preset", choices=("fast", "paper"), default="fast",
                   help="registration preset (fusion.mrf; default fast)")
    p.add_argument("--similarity", choices=("ssd", "ncc"), default="ssd")
    p.add_argument("--settings", metavar="JSON", help="settings overrides, section by section "
                   "(see fusion.service.session.DEFAULT_SETTINGS)")
    p.add_argument("--host", help="OpenIGTLink bind address to store (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="OpenIGTLink port to store (default 18944)")
    p.add_argument("--http-port", type=int, help="HTTP port to store (default 18980)")
    p.add_argument("--name", help="session name (default: the folder name)")
    p.set_defaults(func=_session_create)

    s = what.add_parser("show", help="check a session folder and summarise it and its store",
                        description="Verify the checksums of a session folder and print its "
                        "settings, plan and what its store holds.")
    s.add_argument("session", metavar="DIR")
    s.set_defaults(func=_session_show)


def _session_create(args: argparse.Namespace) -> int:
    import SimpleITK as sitk

    from calib.io import check_output, read_markups, read_transform
    from fusion.service.session import create_session

    check_output(args.out, "--out", folder=True, parents=False)
    us3d_from_ct = read_transform(args.us3d_from_ct)
    if_from_us2d = read_transform(args.if_from_us2d)
    pb_from_ib = read_transform(args.pb_from_ib)
    if args.ib_from_us3d and (args.us2d_from_us3d or args.ib_from_if):
        raise ValueError("--ib-from-us3d: give it or --us2d-from-us3d with --ib-from-if, "
                         "not both")
    if args.ib_from_us3d:
        ib_from_us3d = read_transform(args.ib_from_us3d)
    elif args.us2d_from_us3d and args.ib_from_if:
        ib_from_us3d = (read_transform(args.ib_from_if) @ if_from_us2d
                        @ read_transform(args.us2d_from_us3d))
    else:
        raise ValueError("--ib-from-us3d: required (or --us2d-from-us3d with --ib-from-if)")
    if args.plan and (args.entry or args.target):
        raise ValueError("--plan: give either --plan or --entry/--target, not both")
    if args.plan:
        points, labels = read_markups(args.plan)
        where = dict(zip(labels, points, strict=True))
        if "entry" not in where or "target" not in where:
            raise ValueError(f"{args.plan}: needs points labelled 'entry' and 'target'")
        entry, target = where["entry"], where["target"]
    elif args.entry and args.target:
        entry = parse_numbers(args.entry, "--entry", 3)
        target = parse_numbers(args.target, "--target", 3)
        if args.ras:
            entry, target = entry * [-1, -1, 1], target * [-1, -1, 1]
    else:
        raise ValueError("--plan: required (or --entry and --target)")
    size = [int(v) for v in parse_numbers(args.image_size, "--image-size", 2)]
    spacing = parse_numbers(args.spacing, "--spacing", (1, 2), positive=True).tolist()
    spacing = spacing * 2 if len(spacing) == 1 else spacing
    fan = None
    if args.fan:
        try:
            fan_image = sitk.ReadImage(args.fan)
        except RuntimeError as exc:
            raise ValueError(f"{args.fan}: cannot read the fan mask ({str(exc).strip()})") \
                from None
        fan = sitk.GetArrayFromImage(fan_image).squeeze() != 0
    overrides: dict = {}
    if args.settings:
        try:
            overrides = json.loads(Path(args.settings).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{args.settings}: cannot read settings JSON ({exc})") from None
        if not isinstance(overrides, dict):
            raise ValueError(f"{args.settings}: expected a JSON object of sections")
    reg = overrides.setdefault("registration", {})
    reg.setdefault("preset", args.preset)
    reg.setdefault("similarity", args.similarity)
    if args.host is not None:
        overrides.setdefault("igtl", {})["host"] = args.host
    if args.port is not None:
        overrides.setdefault("igtl", {})["port"] = args.port
    if args.http_port is not None:
        overrides.setdefault("http", {})["port"] = args.http_port
    out = create_session(args.out, args.us3d, us3d_from_ct, if_from_us2d, pb_from_ib,
                         ib_from_us3d, entry, target, size, spacing, settings=overrides,
                         name=args.name, fan=fan)
    print(f"wrote session {out} (token in {out / 'token'})")
    return 0


def _session_show(args: argparse.Namespace) -> int:
    import sqlite3

    from fusion.service.session import load_session

    s = load_session(args.session)
    img = s.settings["image"]
    lines = [
        f"session {s.name!r} at {s.path} (checksums verified)",
        f"  3D US: size {list(s.volume.GetSize())}, spacing "
        f"{[round(v, 4) for v in s.volume.GetSpacing()]} mm",
        f"  frames: {img['size'][0]}x{img['size'][1]} at {img['spacing']} mm"
        f"{', with fan mask' if s.fan is not None else ''}",
        f"  plan (CT, LPS mm): entry {s.entry_ct.round(2).tolist()}, target "
        f"{s.target_ct.round(2).tolist()}",
        f"  registration: {json.dumps(s.settings['registration'])}",
        f"  OpenIGTLink {s.settings['igtl']['host']}:{s.settings['igtl']['port']} "
        f"({s.settings['igtl']['coordinates'].upper()}), HTTP "
        f"{s.settings['http']['host']}:{s.settings['http']['port']}",
    ]
    if s.store_path.is_file():
        db = sqlite3.connect(f"file:{s.store_path}?mode=ro", uri=True)
        try:
            req = db.execute("SELECT kind, status, COUNT(*) FROM requests GROUP BY kind, status"
                             ).fetchall()
            res = db.execute("SELECT status, COUNT(*) FROM results GROUP BY status").fetchall()
            last = db.execute("SELECT request_id, finished_at, similarity FROM results WHERE "
                              "status = 'ok' ORDER BY id DESC LIMIT 1").fetchone()
        finally:
            db.close()
        lines.append("  store: requests " + ", ".join(f"{k} {st}: {n}" for k, st, n in req)
                     + "; results " + ", ".join(f"{st}: {n}" for st, n in res))
        if last:
            lines.append(f"  last registration: request {last[0]}, similarity {last[2]:.4g}")
    else:
        lines.append("  store: none yet (the service has not run)")
    print("\n".join(lines))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m fusion.cli.service``: the serve command alone (used by the benchmark)."""
    parser = argparse.ArgumentParser(prog="python -m fusion.cli.service",
                                     description="Run the usnav registration service.")
    _add_serve_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return serve(args)
    except (ValueError, OSError) as exc:
        print(f"usnav serve: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
