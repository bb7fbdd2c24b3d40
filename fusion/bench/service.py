"""``usnav bench service``: stream simulated frames at 10 Hz through the running service.

Seed 003 (§II-C) runs its modules at 10 Hz over OpenIGTLink. This benchmark
builds a simulated case (:mod:`fusion.phantoms.service_case`: the digital
abdomen's 3D US, frames from the slice simulator, a breathing liver), starts
the real service as its own process (``python -m fusion.cli.service``), streams
a flange pose and an IMAGE every 1/rate seconds from a raw OpenIGTLink
client and measures, per answered frame, the time from the frame's last
byte sent to the ``CTToPunctureBase`` TRANSFORM received (p50/p95/max), how
many frames the service dropped (newest frame wins), its CPU use (process
CPU seconds from ``/status`` over the streaming time; 100 % = one core) and
the target error in the puncture base against the simulation's truth.

The reference, measured in the same run, is the registration called
directly on a few frames spread over the same stream, warm-started the same
way (no network, no store, no pairing, no waiting for a busy worker): the
service's overhead is the difference.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from fusion.bench.service_process import start_service, stop_service

__all__ = ["add_benchmarks", "run_service_benchmark"]


def add_benchmarks(bench: argparse._SubParsersAction) -> None:
    p = bench.add_parser(
        "service", help="registration service: latency at 10 Hz, drops, CPU",
        description="Stream simulated frames and flange poses at --rate Hz to the registration "
        "service over OpenIGTLink; report p50/p95 latency from frame in to transform out, the "
        "drop count, CPU use and the target error, beside the registration called directly.")
    p.add_argument("--quick", action="store_true",
                   help="small phantom, 6 s of frames (default: seed 003's sizes, 20 s)")
    p.add_argument("--rate", type=float, default=10.0, help="frames per second (10)")
    p.add_argument("--seconds", type=float, help="streaming time (default 20, quick 6)")
    p.add_argument("--preset", choices=("fast", "paper", "small"), default="fast",
                   help="registration preset (fast; small = the reduced search the tests use, "
                   "fusion.phantoms.service_case.SMALL_SEARCH)")
    p.add_argument("--seed", type=int, default=3, help="phantom seed (3)")
    p.add_argument("--faults", action="store_true",
                   help="instead, the fault suite: fuzz, kill -9, concurrent clients and each "
                   "attack the service has met (fusion.bench.service_faults); --quick: its short "
                   "form")
    p.add_argument("--plus", action="store_true",
                   help="instead, frames from a stand-in PlusServer that restarts twice, taken "
                   "by `usnav serve --plus` (fusion.bench.service_plus): 60 s at --rate (quick: "
                   "12 s, small phantom), none may be lost or processed twice")
    p.add_argument("--out", help="JSON file or folder for the results")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from calib.bench.report import report

    if args.faults:
        from fusion.bench import cli_faults, service_defects
        from fusion.bench.service_faults import FLOORS, run_fault_suite

        rows, settings = run_fault_suite([*FLOORS, *service_defects.CASES, *cli_faults.CASES],
                                         quick=args.quick)
        shown = [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows]
        report("service-faults", shown, args.out, {**settings, "rows": rows})
        failed = [r["case"] for r in rows if r["ok"] != "yes"]
        if failed:
            print(f"usnav bench service --faults: {len(failed)} case(s) not handled: "
                  f"{', '.join(failed)}")
        return 1 if failed else 0
    if args.plus:
        from fusion.bench.service_plus import run_plus_benchmark

        seconds = args.seconds if args.seconds is not None else (12.0 if args.quick else 60.0)
        rows, settings = run_plus_benchmark(quick=args.quick, rate_hz=args.rate,
                                            seconds=seconds, preset=args.preset, seed=args.seed)
        report("service-plus", rows, args.out, settings)
        total = rows[-1]
        mispaired = settings["registered_at_another_frames_pose"]
        if total["lost"] or total["repeated"] or settings["stored_not_sent"] or mispaired:
            print(f"usnav bench service --plus: {total['lost']} frame(s) lost, "
                  f"{total['repeated']} processed twice, {mispaired} paired with another "
                  "frame's pose")
            return 1
        return 0
    seconds = args.seconds if args.seconds is not None else (6.0 if args.quick else 20.0)
    rows, settings = run_service_benchmark(quick=args.quick, rate_hz=args.rate, seconds=seconds,
                                           preset=args.preset, seed=args.seed)
    report("service", rows, args.out, settings)
    return 0


def _get_json(url: str, token: str) -> dict:
    import urllib.request  # here, not at the top: every usnav command's parser imports this module

    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"})
    with urllib.request.urlopen(req, timeout=10) as r:  # noqa: S310 - loopback URL we built
        return json.loads(r.read())


def _hostport(text: str) -> tuple[str, int]:
    host, port = text.rsplit(":", 1)
    return host, int(port)


def run_service_benchmark(quick: bool = True, rate_hz: float = 10.0, seconds: float = 6.0,
                          preset: str = "fast", seed: int = 3) -> tuple[list[dict], dict]:
    """Run the benchmark; returns ``(rows, settings)`` for :func:`calib.bench.report.report`."""
    import numpy as np

    from calib import transforms as tf
    from fusion.phantoms.service_case import CONSISTENCY_OFF, SMALL_SEARCH, make_service_case
    from fusion.service.client import RecordingClient
    from fusion.service.protocol import pack_image, pack_transform, parse_string
    from fusion.service.registration import SliceRegistration
    from fusion.service.session import load_session

    n_frames = max(2, int(round(rate_hz * seconds)))
    registration = dict(SMALL_SEARCH) if preset == "small" else {"preset": preset}
    size = "small" if quick else "paper"
    with tempfile.TemporaryDirectory(prefix="usnav-bench-service-") as tmp:
        t0 = time.perf_counter()
        case = make_service_case(Path(tmp) / "session", seed=seed, size=size,
                                 poses=4 if quick else 8, n_frames=n_frames, rate_hz=rate_hz,
                                 settings={"registration": registration, **CONSISTENCY_OFF})
        build_s = time.perf_counter() - t0
        session = load_session(case.session)
        shape = case.frames[0].pixels.shape

        # Reference: the registration alone, warm-started as the engine does.
        reg = SliceRegistration(session.volume, session.settings["registration"], session.fan,
                                session.settings["image"]["ignore_zero"])
        ib_from_us3d = session.ib_from_us3d
        direct_s, direct_err = [], []
        # Frames spread over the stream, so the reference sees the same range of liver motion.
        picks = np.unique(np.linspace(0, len(case.frames) - 1, 3 if quick else 5).astype(int))
        for f in (case.frames[i] for i in picks):
            init = tf.invert(f.ib_from_if @ session.if_from_us2d) @ ib_from_us3d
            t = time.perf_counter()
            us2d_from_us3d, _, _ = reg(f.pixels, f.spacing, init)
            direct_s.append(time.perf_counter() - t)
            ib_from_us3d = f.ib_from_if @ session.if_from_us2d @ us2d_from_us3d
            pb_from_ct = session.pb_from_ib @ ib_from_us3d @ session.us3d_from_ct
            direct_err.append(float(np.linalg.norm(
                tf.apply(pb_from_ct, session.target_ct)[0] - f.target_pb)))
        del reg

        proc, hello = start_service(case.session)
        try:
            host, port = _hostport(hello["igtl"])
            http_host, http_port = _hostport(hello["http"])
            http = f"http://{http_host}:{http_port}"
            out = session.settings["outputs"]
            client = RecordingClient(host, port)
            before = _get_json(f"{http}/status", session.token)
            wall0 = time.perf_counter()
            sent: dict[float, tuple[float, int]] = {}
            base = time.time()
            for k, f in enumerate(case.frames):
                delay = wall0 + k / rate_hz - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                ts = round(base + k / rate_hz, 6)
                ijk = np.diag([f.spacing[0], f.spacing[1], 1.0, 1.0])
                client.send(pack_transform("FlangeToBase", f.ib_from_if, ts)
                            + pack_image("Image", f.pixels, ijk, ts))
                sent[ts] = (time.perf_counter(), k)
            stream_s = time.perf_counter() - wall0
            deadline = time.perf_counter() + 120.0
            while time.perf_counter() < deadline:
                st = _get_json(f"{http}/status", session.token)
                c = st["counters"]
                if not st["busy"] and c["registered"] + c["errors"] + c["dropped"] >= n_frames:
                    break
                time.sleep(0.2)
            wall = time.perf_counter() - wall0
            after = _get_json(f"{http}/status", session.token)
            time.sleep(0.2)  # the last answer's bytes
            client.close()
        finally:
            stop_service(proc)

    ct_at, target_at = {}, {}
    for t_recv, msg in client.received:
        h = msg.header
        if h.message_type == "TRANSFORM" and h.device_name == out["ct"]:
            ct_at[round(h.timestamp, 6)] = t_recv
        elif h.message_type == "STRING" and h.device_name == out["status"]:
            doc = json.loads(parse_string(msg))
            if doc.get("target_pb") is not None:
                flip = [-1, -1, 1] if doc.get("coordinates") == "RAS" else [1, 1, 1]
                target_at[round(h.timestamp, 6)] = np.array(doc["target_pb"]) * flip
    errors = [d.get("error", "") for d in client.strings(out["error"])]
    lat, err = [], []
    for ts, (t_sent, k) in sent.items():
        if ts in ct_at:
            lat.append(ct_at[ts] - t_sent)
        if ts in target_at:
            err.append(float(np.linalg.norm(target_at[ts] - case.frames[k].target_pb)))
    counters = after["counters"]
    cpu = (after["cpu_s"] - before["cpu_s"]) / wall
    rows = [
        {"path": "registration alone (direct call)", "frames": len(direct_s),
         "answered": len(direct_s), "dropped": 0,
         "p50 ms": 1000 * float(np.median(direct_s)),
         "p95 ms": 1000 * float(np.percentile(direct_s, 95)),
         "max ms": 1000 * float(np.max(direct_s)), "CPU %": float("nan"),
         "target err mm (mean)": float(np.mean(direct_err)),
         "target err mm (max)": float(np.max(direct_err))},
        {"path": f"service, OpenIGTLink at {rate_hz:g} Hz", "frames": n_frames,
         "answered": len(lat), "dropped": int(counters["dropped"]),
         "p50 ms": 1000 * float(np.median(lat)) if lat else float("nan"),
         "p95 ms": 1000 * float(np.percentile(lat, 95)) if lat else float("nan"),
         "max ms": 1000 * float(np.max(lat)) if lat else float("nan"),
         "CPU %": 100.0 * cpu,
         "target err mm (mean)": float(np.mean(err)) if err else float("nan"),
         "target err mm (max)": float(np.max(err)) if err else float("nan")},
    ]
    settings = {
        "quick": quick, "size": size, "rate_hz": rate_hz, "seconds": seconds,
        "frames": n_frames, "frame_shape_rows_cols": list(shape), "preset": preset,
        "seed": seed, "case_build_s": build_s, "stream_s": stream_s, "wall_s": wall,
        "errors": counters["errors"], "error_messages": errors[:5],
        "server_latency_s": after["latency_s"], "server_registration_s": after["registration_s"],
        "cpus": os.cpu_count(),
        "latency": "frame's last byte sent → CTToPunctureBase received, client clock",
        "cpu": "service process CPU seconds / wall seconds while streaming (100 = one core)",
        "reference": "seed 003: 10 Hz transport, ~120 s per 2D-3D registration (8 cores)",
    }
    return rows, settings
