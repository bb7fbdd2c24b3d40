"""Simulators of the calib layer, each with its ground truth.

:mod:`calib.sim.tracking`: tracker and robot measurements for the pivot,
TCP, dual-arm, hand-eye and instrument-plane calibrations;
:mod:`calib.sim.ultrasound`: B-mode frames of any wire phantom.
"""
