"""A line of progress at least every few seconds while long work runs.

Stages that compute for a long time without a natural loop to report from
(a vessel segmentation, a volume pyramid, a CPD run inside a pipeline) are
wrapped in :func:`heartbeat`: a background thread prints
``label: still working (N s)`` on stderr every ``every_s`` seconds until the
block ends, so a person at the terminal knows the program is alive and
where it is. Loops that know their progress use tqdm instead.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from collections.abc import Iterator

__all__ = ["heartbeat"]


@contextlib.contextmanager
def heartbeat(label: str, every_s: float = 5.0, stream=None, enabled: bool = True
              ) -> Iterator[None]:
    """Print ``label: still working (N s)`` every ``every_s`` seconds until the block ends."""
    if not enabled:
        yield
        return
    if not every_s > 0:
        raise ValueError(f"every_s: must be a positive number of seconds, got {every_s}")
    out = sys.stderr if stream is None else stream
    done = threading.Event()
    t0 = time.monotonic()

    def beat() -> None:
        while not done.wait(every_s):
            print(f"{label}: still working ({time.monotonic() - t0:.0f} s)", file=out,
                  flush=True)

    thread = threading.Thread(target=beat, name="usnav-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join(1.0)
