"""Benchmark reporting shared by every ``usnav bench NAME``: a markdown table and a JSON file.

A benchmark measures our methods and its reference (a paper's figure, pycpd,
the paper-faithful preset) in the same run and hands the rows here.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Sequence
from pathlib import Path

from calib.io.atomic import atomic_write, check_output
from calib.io.json_text import jsonable
from calib.io.tables import markdown_table

__all__ = ["markdown_table", "write_benchmark_json", "report", "check_report_out", "jsonable"]


def check_report_out(out: str | os.PathLike | None) -> None:
    """Refuse an unusable benchmark ``--out`` before the benchmark runs (see :func:`report`).

    A name ending in ``.json`` is the file (missing folders are made), anything
    else the folder that receives ``NAME.json``; see
    :func:`calib.io.atomic.check_output`.
    """
    if out is None:
        return
    if Path(out).suffix == ".json":
        check_output(out, "--out", parents=True)
    else:
        check_output(out, "--out", folder=True)


def write_benchmark_json(path: str | os.PathLike, name: str, rows: Sequence[dict],
                         settings: dict | None = None) -> Path:
    """Write ``{"benchmark", "settings", "machine", "rows"}`` atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "benchmark": name,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": {"python": platform.python_version(), "processor": platform.machine(),
                    "cpus": os.cpu_count()},
        "settings": jsonable(settings or {}),
        "rows": jsonable(list(rows)),
    }
    with atomic_write(path) as fh:
        json.dump(doc, fh, indent=2)
    return path


def report(name: str, rows: Sequence[dict], out: str | os.PathLike | None,
           settings: dict | None = None, columns: Sequence[str] | None = None) -> str:
    """Print the table, write the JSON to ``out`` (a file or folder) if given; returns the table."""
    table = markdown_table(rows, columns)
    print(f"## usnav bench {name}\n\n{table}")
    if out is not None:
        out = Path(out)
        target = out / f"{name}.json" if out.suffix != ".json" else out
        write_benchmark_json(target, name, rows, settings)
        print(f"\nwrote {target}")
    return table
