"""Seed 003 eq. 7, the breathing model shared by the abdomen phantom and the planner."""

import math

import numpy as np
import pytest

from fusion import breathing
from fusion.phantoms import abdomen


def test_breath_holds_of_seed003_give_its_deviations():
    # Seed 003 §V-C: t = 0.5, 1, 1.5, 2 s are deviations 0.15a, 0.5a, 0.85a, a.
    fractions = [breathing.breathing_fraction(t) for t in (0.5, 1.0, 1.5, 2.0)]
    assert fractions == pytest.approx([0.1464, 0.5, 0.8536, 1.0], abs=1e-4)
    assert breathing.breathing_fraction(0.0) == pytest.approx(0.0)
    assert breathing.liver_shift_mm(2.0) == pytest.approx(math.hypot(15.0, 7.5, 10.0))
    # The phantom moves its liver by this model, not by a copy of it.
    assert breathing.breathing_displacement is abdomen.breathing_displacement
    d = breathing.breathing_displacement(1.0, amplitude=(2.0, 0.0, 0.0), period=2.0)
    assert np.linalg.norm(d) == pytest.approx(2.0)


def test_breathing_rejects_bad_time_and_period():
    with pytest.raises(ValueError, match="breath_hold_s"):
        breathing.breathing_fraction(float("nan"))
    with pytest.raises(ValueError, match="period"):
        breathing.breathing_fraction(1.0, period=0.0)
