"""``usnav bench cpd --protocol partial``: one small row runs and is scored against the truth."""

import pytest

from fusion.bench.cpd_partial import run_partial_benchmark


def test_partial_protocol_row():
    rows, settings = run_partial_benchmark(cases=1, generators=("coral",), overlaps=(0.5,),
                                           methods=("torch",), threads=1)
    assert len(rows) == 1
    row = rows[0]
    assert row["generator"] == "coral" and row["overlap"] == "50%" and row["cases"] == 1
    for key in ("rotation ° mean", "translation mm mean", "TRE mm mean", "seconds mean"):
        assert row[key] >= 0
    assert settings["start error"]["rotation ° mean"] <= 20.0
    with pytest.raises(ValueError, match="cases"):
        run_partial_benchmark(cases=0)
