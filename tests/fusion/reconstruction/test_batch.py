"""`usnav reconstruct batch`: many scans, resume, recorded failures, local processes and Dask."""

import json

import pytest

from fusion.phantoms.femur import make_femur_case, write_femur_case
from fusion.reconstruction.batch import read_manifest, run_batch
from planning.cli import main


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    root = tmp_path_factory.mktemp("scans")
    out = {}
    for name, seed in (("left", 11), ("right", 12)):
        files = write_femur_case(make_femur_case(seed=seed, size="tiny", n_slices=10),
                                 root / name)
        out[name] = files
    return root, out


def _csv(path, rows):
    lines = ["sequence,image_to_probe,name"] + [",".join(r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_batch_records_a_missing_scan_goes_on_and_resumes(scans, tmp_path, capsys):
    root, files = scans
    manifest = _csv(tmp_path / "scans.csv", [
        (str(files["left"]["sequence"]), str(files["left"]["image_to_probe"]), "left"),
        (str(root / "nowhere.igs.mha"), "", "lost"),
        (str(files["right"]["sequence"]), "", "right"),   # calibration from the sequence
    ])
    out = tmp_path / "out"
    rc = main(["reconstruct", "batch", str(manifest), "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 1
    assert captured.err.count("\n") == 1 and "1 of 3 scans failed" in captured.err
    summary = json.loads((out / "summary.json").read_text())["scans"]
    status = {r["scan"]: r for r in summary}
    assert status["left"]["status"] == "done" and status["right"]["status"] == "done"
    assert status["lost"]["status"] == "failed" and "no such file" in status["lost"]["error"]
    assert "| lost | failed |" in captured.out
    for name in ("left", "right"):
        assert (out / name / "femur.stl").is_file() and (out / name / "report.png").is_file()
        assert json.loads((out / name / "result.json").read_text())["status"] == "done"
    assert not (out / "lost").exists() or not any((out / "lost").iterdir())
    # resume: finished scans are skipped, the failed one is tried (and fails) again
    stamp = (out / "left" / "femur.stl").stat().st_mtime_ns
    rc = main(["reconstruct", "batch", str(manifest), "--out", str(out)])
    rows = {r["scan"]: r["status"] for r in
            json.loads((out / "summary.json").read_text())["scans"]}
    assert rc == 1 and rows == {"left": "skipped", "lost": "failed", "right": "skipped"}
    assert (out / "left" / "femur.stl").stat().st_mtime_ns == stamp


def test_manifest_problems_are_one_clear_error(tmp_path, capsys):
    bad = tmp_path / "m.csv"
    bad.write_text("scan,calibration\na,b\n")
    rc = main(["reconstruct", "batch", str(bad), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 1 and "'sequence' column" in err and err.count("\n") == 1
    dup = tmp_path / "d.json"
    dup.write_text(json.dumps([{"sequence": "a/x.igs.mha"}, {"sequence": "b/x.igs.mha"}]))
    with pytest.raises(ValueError, match="two scans are named 'x'"):
        read_manifest(dup, tmp_path / "o")


def test_batch_in_local_processes(scans, tmp_path):
    root, files = scans
    manifest = tmp_path / "m.json"
    manifest.write_text(json.dumps({"scans": [
        {"sequence": str(files[n]["sequence"]), "name": n} for n in ("left", "right")]}))
    rows = run_batch(read_manifest(manifest, tmp_path / "out"), workers=2, progress=False)
    assert [r["status"] for r in rows] == ["done", "done"]
    assert all(r["triangles"] > 100 for r in rows)


def test_batch_on_a_local_dask_cluster(scans, tmp_path):
    distributed = pytest.importorskip("distributed")
    root, files = scans
    manifest = _csv(tmp_path / "m.csv", [(str(files["left"]["sequence"]), "", "left"),
                                          (str(root / "missing.igs.mha"), "", "gone")])
    events = []
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        from fusion.reconstruction import batch

        original = batch._Progress.event

        def spy(self, msg):
            events.append(tuple(msg))
            original(self, msg)

        batch._Progress.event = spy
        try:
            rows = run_batch(read_manifest(manifest, tmp_path / "out"),
                             dask=cluster.scheduler_address, progress=False)
        finally:
            batch._Progress.event = original
    assert [r["status"] for r in rows] == ["done", "failed"]
    assert "no such file" in rows[1]["error"]
    stages = {e[1] for e in events if e[0] == "left"}
    assert {"denoise", "segment", "mesh"} <= stages   # per-stage progress came back
