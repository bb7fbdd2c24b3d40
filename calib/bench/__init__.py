"""Benchmarks of the calib layer (``usnav bench calibration-methods``, ``probe-calibration``).

Each measures our methods beside their reference in one run and reports a
markdown table and a JSON file through :func:`calib.bench.report.report`.
"""
