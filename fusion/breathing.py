"""Seed 003's breathing model (eq. 7): where the liver is at a breath hold.

``P(t) = a cos²(π t / T − π/2)``: zero at the CT's breath hold (``t = 0``)
and the full amplitude ``a`` at ``t = T/2``, a rigid translation of the
liver along the inferior, anterior and medial axes. Seed 003 punctures at
``t = 0.5, 1, 1.5, 2 s`` with ``T = 4 s``, i.e. at deviations of 0.15a, 0.5a,
0.85a and a (:func:`breathing_fraction`).

One model for everyone who needs it: the digital abdomen moves its liver by
:func:`breathing_displacement` (:mod:`fusion.phantoms.abdomen`), the planner
and the puncture twin ask it where the target is. It lives in the fusion
layer, the lowest layer that uses it, so the phantom can import it without
importing upwards.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "BREATHING_AMPLITUDE_MM",
    "BREATHING_AXES_LPS",
    "BREATHING_PERIOD_S",
    "breathing_displacement",
    "breathing_fraction",
    "liver_shift_mm",
]

BREATHING_AMPLITUDE_MM = (15.0, 7.5, 10.0)  # seed 003 eq. 7
BREATHING_PERIOD_S = 4.0
# Unit directions (LPS) the three amplitudes act along: inferior, anterior, medial (left).
BREATHING_AXES_LPS = np.array([[0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])


def breathing_displacement(t, amplitude=BREATHING_AMPLITUDE_MM,
                           period: float = BREATHING_PERIOD_S) -> np.ndarray:
    """Liver displacement (LPS, mm) at breath hold ``t`` seconds, seed 003 eq. 7.

    ``P(t) = a cos²(π t / T − π/2)`` = ``a sin²(π t / T)``: zero at ``t = 0``
    (the CT's breath hold), ``a`` at ``t = T/2``. The amplitudes act along
    :data:`BREATHING_AXES_LPS` (inferior, anterior, medial).
    """
    fraction = breathing_fraction(t, period)
    a = np.asarray(amplitude, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"amplitude: expected 3 finite values (mm), got {a.tolist()}")
    return fraction * (a @ BREATHING_AXES_LPS)


def breathing_fraction(t, period: float = BREATHING_PERIOD_S) -> float:
    """``cos²(π t / T − π/2)``: the fraction of the amplitude reached at breath hold ``t`` (s)."""
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"breath_hold_s: must be a finite number of seconds, got {t}")
    if not (period > 0 and math.isfinite(period)):
        raise ValueError(f"period: must be a positive number of seconds, got {period}")
    return math.cos(math.pi * t / period - math.pi / 2.0) ** 2


def liver_shift_mm(t, amplitude=BREATHING_AMPLITUDE_MM, period: float = BREATHING_PERIOD_S
                   ) -> float:
    """Length (mm) of the liver's displacement at breath hold ``t`` (s)."""
    return float(np.linalg.norm(breathing_displacement(t, amplitude, period)))
