"""When a registration is answered ``doubtful`` instead of ``ok``: the pose-consistency check.

The chain maps the CT into the puncture base through the flange pose
``ib_from_if`` the robot reports; the 2D–3D registration finds where the
image lies in the 3D US volume, not whether that pose is right. A wrong pose
(a glitch of the robot driver, a TRANSFORM of the wrong device, a forged
message) therefore gives a wrong target that can still look registered, and
that result would become the next frame's warm start. Two rules, the
session's ``consistency`` settings, catch it:

(a) **The flange moved too far since the last accepted pose.** Between the
    pose of a frame and the pose of the last ``ok`` result, the translation
    of the flange origin (mm) and the angle of the relative rotation (deg)
    may be at most ``max_pose_step_mm`` and ``max_pose_step_deg`` when the two
    poses are up to ``pose_step_s`` apart (one frame at seed 003's 10 Hz),
    and in proportion to the time between them beyond (a speed limit:
    ``max_pose_step_mm / pose_step_s`` mm/s). Times are the poses' own
    timestamps (absolute difference). No rule (a) for the first frame after
    a start or a ``reset``: there is no accepted pose to compare with.

(b) **The registration's similarity is much worse than recent good ones.**
    The similarity is the registration's cost (lower is better: mean SSD, or
    1 − NCC, as :class:`fusion.service.registration.SliceRegistration`
    reports it). Once at least :data:`MIN_HISTORY` accepted results are
    known, a cost above ``max_similarity_ratio`` × the median cost of the last
    ``similarity_history`` accepted results is doubtful. A median of 0 or
    less disables the rule. On the simulated case (small search), frames with
    a correct pose stayed within 5 % of each other's cost; a flange pose 20–40
    mm off raised it above 1.5× in 21 of 24 trials, 10–15 mm off in 7 of 16,
    10–20° off in 47 of 48, and 5 mm off not at all (a pose error the image
    cannot tell from the liver's breathing). Rule (a) is what catches a jump
    in a live stream; rule (b) also catches a wrong pose after a pause.

Either rule set to ``null`` is off. A doubtful result is never accepted:
neither its pose nor its cost enters the rules' references, and (in the
engine) it never becomes the warm start, so the next frame is compared with,
and starts from, the last good one. Rule (a) recovers by itself when the
probe really moved fast: the allowance grows with the time since the last
accepted pose. Rule (b) does not, when the similarity's level changes for
good (e.g. the ultrasound gain with SSD); the ``reset`` command clears both
references (:meth:`Consistency.reset`).
"""

from __future__ import annotations

import math
import threading
from collections import deque

import numpy as np

from calib.transforms import rotation_error

__all__ = ["Consistency", "DEFAULT_CONSISTENCY", "MIN_HISTORY", "check_consistency_settings"]

DEFAULT_CONSISTENCY = {"max_pose_step_mm": 15.0, "max_pose_step_deg": 15.0, "pose_step_s": 0.1,
                       "max_similarity_ratio": 1.5, "similarity_history": 8}
MIN_HISTORY = 3


def _number(value, name: str, minimum: float, optional: bool, integer: bool = False):
    if value is None and optional:
        return None
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    v = float(value) if ok else math.nan
    if not (math.isfinite(v) and v > 0 and v >= minimum) or (integer and v != int(v)):
        kind = ("a positive integer" if integer else
                f"a number >= {minimum:g}" if minimum > 0 else "a positive number")
        raise ValueError(f"settings consistency.{name}: expected {kind}"
                         f"{' or null (off)' if optional else ''}, got {value!r}")
    return int(v) if integer else v


def check_consistency_settings(section: dict) -> dict:
    """Validate a ``consistency`` settings section (raises ValueError); returns it."""
    _number(section["max_pose_step_mm"], "max_pose_step_mm", 0.0, True)
    _number(section["max_pose_step_deg"], "max_pose_step_deg", 0.0, True)
    _number(section["pose_step_s"], "pose_step_s", 0.0, False)
    _number(section["max_similarity_ratio"], "max_similarity_ratio", 1.0, True)
    _number(section["similarity_history"], "similarity_history", 1.0, False, integer=True)
    return section


class Consistency:
    """Rules (a) and (b) of the module docstring, with their references; thread-safe."""

    def __init__(self, settings: dict | None = None):
        self.settings = {**DEFAULT_CONSISTENCY, **(settings or {})}
        check_consistency_settings(self.settings)
        self._lock = threading.Lock()
        self._pose: tuple[np.ndarray, float] | None = None
        self._costs: deque[float] = deque(maxlen=int(self.settings["similarity_history"]))

    def doubts(self, ib_from_if, timestamp: float, similarity: float | None) -> list[str]:
        """Why a result at flange pose ``ib_from_if`` with cost ``similarity`` is doubtful."""
        c = self.settings
        with self._lock:
            last = self._pose
            costs = list(self._costs)
        out = []
        if last is not None:
            dt = abs(float(timestamp) - last[1])
            scale = max(1.0, dt / c["pose_step_s"]) if math.isfinite(dt) else math.inf
            a = np.asarray(ib_from_if, dtype=np.float64)
            moved_mm = float(np.linalg.norm(a[:3, 3] - last[0][:3, 3]))
            moved_deg = math.degrees(rotation_error(a, last[0]))
            for moved, limit, unit in ((moved_mm, c["max_pose_step_mm"], "mm"),
                                       (moved_deg, c["max_pose_step_deg"], "deg")):
                if limit is not None and moved > limit * scale:
                    out.append(f"flange pose moved {moved:.1f} {unit} in {1000 * dt:.0f} ms "
                               f"since the last accepted pose (at most {limit * scale:.1f} "
                               f"{unit})")
        ratio = c["max_similarity_ratio"]
        if (ratio is not None and similarity is not None and math.isfinite(similarity)
                and len(costs) >= MIN_HISTORY):
            median = float(np.median(costs))
            if median > 0 and similarity > ratio * median:
                out.append(f"similarity cost {similarity:.4g} is {similarity / median:.2f}× the "
                           f"median {median:.4g} of the last {len(costs)} accepted results (at "
                           f"most {ratio:g}×)")
        return out

    def accept(self, ib_from_if, timestamp: float | None, similarity: float | None) -> None:
        """Make an ``ok`` result the reference (a pose without a finite timestamp: cost only)."""
        with self._lock:
            if ib_from_if is not None and timestamp is not None and math.isfinite(timestamp):
                self._pose = (np.array(ib_from_if, dtype=np.float64), float(timestamp))
            if similarity is not None and math.isfinite(similarity):
                self._costs.append(float(similarity))

    def reset(self) -> None:
        """Forget the accepted pose and the similarity history."""
        with self._lock:
            self._pose = None
            self._costs.clear()
