"""``usnav archive``: seed 003's image archiving module, frame-grabber JPGs to archived DICOM.

Takes the JPG/PNG frames of ``--frames`` in name order, each once, turns them
into DICOM US images carrying the tags of the scanner's ``--template``
(:mod:`calib.io.dicom_frames`), archives them under ``--out``
(:mod:`calib.io.dicom_archive`: ``<out>/<SeriesUID>/<n>.dcm`` and the journal
``archive-state.jsonl``) and with ``--send HOST:PORT[:AET]`` sends them on by
C-STORE (:mod:`calib.io.dicom_send`), frames the node has not acknowledged
staying queued in the archive until it has. ``--watch`` keeps polling the
folder until Ctrl-C (or ``--stop-after N`` frames). A corrupt frame is one
line on stderr and is skipped; a template that is not DICOM stops the command
before any frame.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["add_commands"]


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``usnav archive``."""
    p = sub.add_parser(
        "archive", help="frame-grabber JPG/PNG frames to archived DICOM, sent on by C-STORE",
        description="Seed 003's image archiving module: turn the frame grabber's JPG/PNG frames "
        "(in name order, each once) into DICOM US images carrying the patient, study and "
        "equipment tags of one DICOM from the scanner, archive them as OUT/SERIES_UID/N.dcm and "
        "optionally send them by C-STORE. The archive's journal (OUT/archive-state.jsonl) "
        "remembers what was taken and sent, so a restart neither redoes nor skips a frame, and "
        "frames a node did not acknowledge go out when it is back.")
    p.add_argument("--frames", required=True, metavar="DIR",
                   help="folder of the frame grabber's .jpg/.jpeg/.png files")
    p.add_argument("--template", required=True, metavar="T.dcm",
                   help="one DICOM image from the scanner: its patient, study and equipment tags "
                        "(and ultrasound region spacing) go into every frame")
    p.add_argument("--out", required=True, metavar="DIR", help="the archive folder")
    p.add_argument("--send", metavar="HOST:PORT[:AET]",
                   help="C-STORE every archived frame to this node (called AE title default "
                        "ANY-SCP), retrying while it is down")
    p.add_argument("--watch", action="store_true",
                   help="keep polling --frames for new frames until Ctrl-C")
    p.add_argument("--stop-after", type=int, metavar="N",
                   help="stop after N frames (archived or skipped) in this run")
    p.add_argument("--spacing", metavar="SX,SY",
                   help="pixel spacing in mm (default: the template's ultrasound region)")
    p.add_argument("--colour", choices=("auto", "grey", "rgb"), default="auto",
                   help="MONOCHROME2 for grey frames and RGB for colour ones (auto, default), "
                        "or one of them for all")
    p.add_argument("--poll", type=float, default=0.1, metavar="S",
                   help="with --watch, seconds between looks at the folder (default 0.1)")
    p.add_argument("--send-wait", type=float, default=30.0, metavar="S",
                   help="at the end, wait up to S seconds for the node to acknowledge the queued "
                        "frames (default 30); the rest go out on the next run")
    p.add_argument("--calling-aet", default="USNAV", metavar="AET",
                   help="our AE title for --send (default USNAV)")
    p.set_defaults(func=_archive)


def _checked(args: argparse.Namespace):
    from calib.io.dicom_send import parse_node
    from calib.io.numbers import parse_numbers

    spacing = None
    if args.spacing is not None:
        spacing = tuple(parse_numbers(args.spacing, "--spacing", 2, positive=True))
    node = parse_node(args.send, "--send") if args.send is not None else None
    if node is not None:
        parse_node(f"h:1:{args.calling_aet}", "--calling-aet")
    if args.stop_after is not None and args.stop_after < 1:
        raise ValueError(f"--stop-after: expected a positive number of frames, got "
                         f"{args.stop_after}")
    for flag, value in (("--poll", args.poll), ("--send-wait", args.send_wait)):
        if not value >= 0 or (flag == "--poll" and not value > 0):
            raise ValueError(f"{flag}: expected a positive number of seconds, got {value}")
    return spacing, node


def _archive(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from calib.io.dicom_archive import FrameArchive, run_archive
    from calib.io.dicom_send import CStoreSender

    spacing, node = _checked(args)
    archive = FrameArchive(args.out, args.frames, args.template, spacing_mm=spacing,
                           colour=args.colour)
    bar = None

    def say(text: str) -> None:
        line = f"usnav archive: {text}"
        if bar is not None:
            bar.write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr)

    sender = None
    try:
        if node is not None:
            sender = CStoreSender(node, lambda path: archive.mark_sent(path, node.key()),
                                  on_message=say, calling_aet=args.calling_aet)
            earlier = archive.unsent(node.key())
            for path in earlier:
                sender.put(path)
            if earlier:
                say(f"{len(earlier)} archived frames from earlier runs queued for {node.key()}")
            sender.start()
        total = None if args.watch else len(archive.ready_frames())
        if total is not None and args.stop_after is not None:
            total = min(total, args.stop_after)
        bar = tqdm(total=total, desc="archive", unit="frame", file=sys.stderr, disable=None,
                   leave=False)

        counts = [0, 0]  # archived, skipped

        def on_result(result) -> None:
            counts[result.error is not None] += 1
            if result.error is not None:
                say(f"skipped {result.error}")
            bar.update(1)
            if sender is not None:
                bar.set_postfix(queued=sender.queued, sent=sender.sent, refresh=False)

        try:
            run_archive(archive, sender=sender, watch=args.watch,
                                 stop_after=args.stop_after, poll_s=args.poll,
                                 on_result=on_result)
        except KeyboardInterrupt:
            bar.close()
            bar = None
            _finish(archive, sender, node, 0.0, counts)
            sender = None
            raise
        bar.close()
        bar = None
        _finish(archive, sender, node, args.send_wait, counts)
        sender = None
    finally:
        if sender is not None:
            sender.close(0.0)
        archive.close()
    return 0


def _finish(archive, sender, node, wait_s: float, counts) -> None:
    archived, skipped = counts
    where = Path(archive.out) / archive.series_uid if archived else Path(archive.out)
    print(f"archived {archived} frame{'s' * (archived != 1)} into {where}"
          + (f" ({skipped} corrupt, skipped)" if skipped else ""))
    if sender is None:
        return
    if sender.queued and wait_s > 0:
        print(f"waiting up to {wait_s:g} s for {node.key()} to acknowledge {sender.queued} "
              f"frames", file=sys.stderr)
    left = sender.close(wait_s)
    print(f"sent {sender.sent} to {node.key()}" + (f", {len(sender.refused)} refused by it"
                                                    if sender.refused else ""))
    if left or sender.refused:
        print(f"usnav archive: {left + len(sender.refused)} frames not acknowledged by "
              f"{node.key()}: they stay queued in {archive.out} and go out on the next run "
              f"with --send {node.key()}", file=sys.stderr)
