"""Simulators of the planning layer: the puncture digital twin of seed 003 §V-C."""
