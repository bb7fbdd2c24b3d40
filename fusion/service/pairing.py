"""The flange poses a frame can be paired with: one buffer per source, robust to clock steps.

Frames (IMAGE) and flange poses (TRANSFORM) carry their senders' timestamps,
and a sender's clock is not the service's: it steps back when NTP corrects
it, when a robot driver restarts, when a recording is replayed, and two
senders' clocks need not agree at all. So poses are kept per *source*, one
``(connection id, device name)`` pair, each source holding its newest
``maxlen`` poses sorted by timestamp:

- a pose older than its source's newest by more than ``clock_step_s`` means
  that the sender's clock stepped back: the source's buffer is emptied and
  starts again from that pose (and the step is counted), instead of the pose
  being sorted into the past, where no new frame would find it;
- a frame is paired with the poses of its own connection only, so a lone
  IMAGE on one connection never takes another connection's TRANSFORM and
  one sender's clock never hides another's poses; with ``across_connections``
  (setting ``pairing.across_connections``) the pose nearest in time among
  all sources is taken;
- the number of sources is bounded (``max_devices`` per connection,
  ``max_sources`` in all; the least recently updated goes first), so a client
  inventing device names cannot grow the buffer without bound or push the
  robot's own poses out.

:meth:`PoseBuffer.clear` (the service's ``reset`` command) forgets every pose.
"""

from __future__ import annotations

import bisect
import itertools
import logging
import math
import threading
from dataclasses import dataclass

import numpy as np

__all__ = ["Pose", "PoseBuffer"]

log = logging.getLogger(__name__)


@dataclass
class Pose:
    """A received flange pose ``ib_from_if`` (usnav's LPS convention) with its timestamp.

    ``client_id`` is the connection it came on (None: not from a connection,
    e.g. an HTTP upload or a test) and ``device`` the sender's device name.
    """

    request_id: int
    ib_from_if: np.ndarray
    timestamp: float
    checksum: str
    client_id: int | None = None
    device: str = ""


class _Source:
    """The poses of one (connection, device), sorted by timestamp."""

    def __init__(self):
        self.times: list[float] = []
        self.poses: list[Pose] = []
        self.used = 0  # when it last received a pose (the buffer's add counter)


class PoseBuffer:
    """The last poses of every source, with a condition to wait for a new one.

    Callers of :meth:`nearest` hold :attr:`cond`; :meth:`add` and :meth:`clear`
    take it themselves and wake the waiters.
    """

    def __init__(self, maxlen: int = 512, clock_step_s: float = 1.0,
                 across_connections: bool = False, max_devices: int = 8,
                 max_sources: int = 64):
        self.maxlen = int(maxlen)
        self.clock_step_s = float(clock_step_s)
        self.across_connections = bool(across_connections)
        self.max_devices = int(max_devices)
        self.max_sources = int(max_sources)
        self._sources: dict[tuple[int | None, str], _Source] = {}
        self._ticks = itertools.count(1)
        self.clock_steps = 0
        self.cond = threading.Condition()

    def __len__(self) -> int:
        with self.cond:
            return sum(len(s.times) for s in self._sources.values())

    def _evict(self, keys) -> None:
        oldest = min(keys, key=lambda k: self._sources[k].used)
        del self._sources[oldest]

    def _source(self, key: tuple[int | None, str]) -> _Source:
        source = self._sources.get(key)
        if source is None:
            same = [k for k in self._sources if k[0] == key[0]]
            if len(same) >= self.max_devices:
                self._evict(same)
            if len(self._sources) >= self.max_sources:
                self._evict(list(self._sources))
            source = self._sources[key] = _Source()
        return source

    def add(self, pose: Pose) -> bool:
        """Keep ``pose``; True when it showed that its sender's clock stepped back."""
        key = (pose.client_id, str(pose.device))
        t = float(pose.timestamp)
        stepped = False
        with self.cond:
            source = self._source(key)
            source.used = next(self._ticks)
            if source.times and t < source.times[-1] - self.clock_step_s:
                log.warning("pairing: the clock of %s stepped back %.3f s; its earlier poses "
                            "are forgotten", key, source.times[-1] - t)
                source.times.clear()
                source.poses.clear()
                self.clock_steps += 1
                stepped = True
            i = bisect.bisect_right(source.times, t)  # out of order (rare): keep it sorted
            source.times.insert(i, t)
            source.poses.insert(i, pose)
            if len(source.times) > self.maxlen:
                del source.times[0], source.poses[0]
            self.cond.notify_all()
        return stepped

    def clear(self) -> None:
        """Forget every pose of every source."""
        with self.cond:
            self._sources.clear()
            self.cond.notify_all()

    def others_have_poses(self, client_id: int | None) -> bool:
        """Whether a connection other than ``client_id`` has poses (caller holds cond)."""
        return any(k[0] != client_id and s.times for k, s in self._sources.items())

    def nearest(self, t: float, client_id: int | None = None) -> tuple[Pose | None, float]:
        """The pose nearest in time to ``t`` and the newest pose's timestamp (caller holds cond).

        Among the sources of connection ``client_id``, or of every connection
        with ``across_connections``; ``(None, -inf)`` when they have no pose.
        """
        best, best_dt, newest = None, math.inf, -math.inf
        for (cid, _), source in self._sources.items():
            if not source.times or (cid != client_id and not self.across_connections):
                continue
            times = source.times
            newest = max(newest, times[-1])
            i = bisect.bisect_left(times, t)
            for j in (i - 1, i):
                if 0 <= j < len(times) and abs(times[j] - t) < best_dt:
                    best, best_dt = source.poses[j], abs(times[j] - t)
        return best, newest
