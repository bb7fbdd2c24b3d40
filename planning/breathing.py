"""Seed 003's breathing model (eq. 7) for the planner: where the liver is at a breath hold.

``P(t) = a cos²(π t / T − π/2)``: zero at the CT's breath hold (``t = 0``)
and the full amplitude ``a`` at ``t = T/2``. Seed 003 punctures at
``t = 0.5, 1, 1.5, 2 s`` with ``T = 4 s``, i.e. at deviations of 0.15a, 0.5a,
0.85a and a (:func:`breathing_fraction`). The displacement itself is the one
the digital abdomen moves its liver by
(:func:`fusion.phantoms.abdomen.breathing_displacement`); it is re-exported
here, not re-implemented, so the phantom and the planner cannot disagree.
"""

from __future__ import annotations

import math

import numpy as np

from fusion.phantoms.abdomen import (
    BREATHING_AMPLITUDE_MM,
    BREATHING_AXES_LPS,
    BREATHING_PERIOD_S,
    breathing_displacement,
)

__all__ = [
    "BREATHING_AMPLITUDE_MM",
    "BREATHING_AXES_LPS",
    "BREATHING_PERIOD_S",
    "breathing_displacement",
    "breathing_fraction",
    "liver_shift_mm",
]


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
