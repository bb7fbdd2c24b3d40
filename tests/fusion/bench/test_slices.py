"""``usnav bench slice-registration`` runs the seed 003 §V-B protocol end to end."""

import json

import torch

from planning.cli import main

torch.set_num_threads(1)


def test_bench_quick_runs_on_the_abdomen_phantom(tmp_path, capsys):
    code = main(["bench", "slice-registration", "--quick", "--pairs", "1", "--presets", "fast",
                 "--quiet", "--out", str(tmp_path)])
    assert code == 0
    out = capsys.readouterr().out
    assert "| fast | 1 |" in out and "seed 003 (paper's figures)" in out
    doc = json.loads((tmp_path / "slice-registration.json").read_text())
    rec = doc["settings"]["registrations"][0]
    assert rec["fast"]["rot_before"] > 0 and len(rec["truth"]) == 6
    assert doc["rows"][0]["registrations"] == 1
