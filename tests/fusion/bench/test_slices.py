"""``usnav bench slice-registration`` runs the seed 003 §V-B protocol end to end."""

import json

import torch

from fusion.bench.slices import DIAGNOSES
from fusion.slice_io import succeeded
from planning.cli import main

torch.set_num_threads(1)


def test_bench_quick_runs_on_the_abdomen_phantom(tmp_path, capsys):
    code = main(["bench", "slice-registration", "--quick", "--pairs", "1", "--presets", "fast",
                 "--diagnose", "--quiet", "--out", str(tmp_path)])
    assert code == 0
    out = capsys.readouterr().out
    assert "| fast | 1 |" in out and "seed 003 (paper's figures)" in out
    doc = json.loads((tmp_path / "slice-registration.json").read_text())
    rec = doc["settings"]["registrations"][0]
    assert rec["fast"]["rot_before"] > 0 and len(rec["truth"]) == 6
    assert doc["rows"][0]["registrations"] == 1
    # --diagnose: a diagnosis for each failure of the fast preset, the counts in the settings
    failed = [r for r in doc["settings"]["registrations"]
              if not succeeded(r["fast"]["rot_after"], r["fast"]["trans_after"])]
    assert sum(doc["settings"]["diagnosis"]["counts"].values()) == len(failed)
    assert all(r["fast"]["diagnosis"]["kind"] in DIAGNOSES for r in failed)
    assert "failures: " in out and "registered again from the truth" in out
