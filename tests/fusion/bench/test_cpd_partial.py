"""``usnav bench cpd --protocol partial``: one small row runs, is scored, peers are skipped."""

import pytest

from fusion.bench.cpd_partial import run_partial_benchmark
from fusion.bench.cpd_peers import peer_missing


def test_partial_protocol_row():
    rows, settings, confidence = run_partial_benchmark(
        cases=1, generators=("coral",), overlaps=(0.5,),
        methods=("partial", "partial-dense", "open3d-icp"), threads=1)
    ours, dense = rows[0], rows[1]
    assert ours["generator"] == "coral" and ours["overlap"] == "50%" and ours["cases"] == 1
    assert ours["method"] == "partial" and ours["success"] == "1/1"
    assert ours["rotation ° mean"] <= 1.0 and ours["TRE mm mean"] <= 1.5
    assert ours["doubtful"] == "0/1"
    # The dense engine (what "partial" ran before the sparse one) lands on the same answer.
    assert dense["method"] == "partial-dense" and dense["success"] == "1/1"
    assert abs(dense["rotation ° mean"] - ours["rotation ° mean"]) < 0.05
    if peer_missing("open3d-icp"):
        assert rows[-1]["method"] == "open3d-icp" and "skipped" in rows[-1]["note"]
        assert "open3d-icp" in settings["skipped"]
    else:
        assert rows[2]["method"] == "open3d-icp" and rows[2]["cases"] == 1
    assert settings["start error"]["rotation ° mean"] <= 20.0
    pooled = [r for r in confidence if r["method"] == "all"][0]
    assert pooled["runs"] == 2 and pooled["right flagged"] in ("0/2", "0/0")
    with pytest.raises(ValueError, match="cases"):
        run_partial_benchmark(cases=0)
    with pytest.raises(ValueError, match="methods"):
        run_partial_benchmark(cases=1, methods=("nope",))
    with pytest.raises(ValueError, match="peer"):
        peer_missing("nope")
