import json

import numpy as np

from calib.bench.calibration import run_calibration_benchmark
from planning.cli import main


def test_noise_free_rows_recover_truth():
    rows = run_calibration_benchmark(levels=("none",), trials=1, seed=2)
    methods = {r["method"] for r in rows}
    for needle in ("pivot robust", "joint template (lm)", "tcp three points", "dual-arm",
                   "hand-eye tsai", "hand-eye li", "trajectory (seed 004, mean)",
                   "instrument-plane"):
        assert any(needle in m for m in methods), needle
    for r in rows:
        if "outliers" in r["method"] and "robust" not in r["method"]:
            continue  # the plain fit on outliers is meant to fail
        assert not r["translation error (mm)"] > 1e-6, r
        assert not r["rotation error (°)"] > 1e-6, r


def test_cli_quick_table_and_json(tmp_path, capsys, monkeypatch):
    import calib.bench.calibration as bench

    real = bench.run_calibration_benchmark
    monkeypatch.setattr(bench, "run_calibration_benchmark",
                        lambda **kw: real(levels=("typical",), trials=1, seed=kw["seed"]))
    assert main(["bench", "calibration-methods", "--quick", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| method | noise |" in out
    for figure in ("0.164 mm", "0.33 mm, 1.03°", "mean ≈ 0.6 mm, max < 2 mm"):
        assert figure in out
    doc = json.loads((tmp_path / "calibration-methods.json").read_text(encoding="utf-8"))
    rows = {r["method"]: r for r in doc["rows"]}
    plane = next(r for m, r in rows.items() if m.startswith("instrument-plane"))
    assert 0.2 < plane["fit_value"] < 1.5 and np.isfinite(plane["held_out_max_mm"])
