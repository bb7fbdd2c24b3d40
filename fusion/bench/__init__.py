"""Benchmarks of the fusion layer: ``usnav bench cpd``, ``slice-registration``, ``femur``,
``service``.

Each measures our method beside its reference (pycpd, the paper-faithful
preset, the paper's figures) in one run.
"""
