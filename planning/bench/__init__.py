"""Benchmarks of the planning layer (``usnav bench puncture``)."""
