"""The strided 3D US pyramid (fusion.mrf.pyramid) and its cache beside the volume."""

import json

import numpy as np
import pytest
import SimpleITK as sitk
import torch

from fusion import mrf, slicing
from fusion.mrf import cache, pyramid
from fusion.phantoms.slice_pairs import make_synthetic_pair
from planning.cli import main

torch.set_num_threads(1)


def _volume(shape, spacing, seed=0):
    rng = np.random.default_rng(seed)
    v = sitk.GetImageFromArray(rng.normal(size=shape).astype(np.float32))
    v.SetSpacing(spacing)
    v.SetOrigin((1.0, -2.0, 3.5))
    v.SetDirection((0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0))
    return v


@pytest.mark.parametrize("shape, spacing, factors, axes, smoothing", [
    ((37, 41, 29), (0.34, 0.5, 0.66), (8, 4, 2, 1), (0, 1, 2), None),
    ((30, 33, 27), (0.3, 0.3, 0.6), (4, 3, 2, 1), (0, 1), None),
    ((20, 24, 22), (0.4, 0.4, 0.4), (4, 2, 1), (0, 1, 2), (0.0, 1.0, 0.5)),
    ((6, 40, 40), (0.4, 0.4, 0.4), (4, 1), (0, 1, 2), None),  # z too short: the old path
])
def test_levels_match_the_simpleitk_pyramid(shape, spacing, factors, axes, smoothing):
    v = _volume(shape, spacing)
    old = slicing.volume_pyramid(v, factors, "cpu", smoothing, axes)
    new = pyramid.build_pyramid(v, factors, "cpu", smoothing, axes)
    scale = float(np.abs(sitk.GetArrayViewFromImage(v)).max())
    for a, b in zip(old, new, strict=True):
        assert (a.factor, a.smoothing_mm, a.size) == (b.factor, b.smoothing_mm, b.size)
        assert np.allclose(a.spacing, b.spacing, rtol=1e-12)
        assert np.allclose(a.norm_from_us3d, b.norm_from_us3d, rtol=1e-12, atol=1e-12)
        assert b.data.dtype == torch.float32 and b.data.shape == a.data.shape
        # float32 rounding of a different summation order: ~1e-7 of the range
        assert float((a.data - b.data).abs().max()) <= 1e-5 * scale


def test_kernel_is_itks_discrete_gaussian():
    k = pyramid.gaussian_kernel((8 / 3) ** 2)
    assert len(k) % 2 == 1 and np.isclose(k.sum(), 1.0) and np.allclose(k, k[::-1])
    assert np.array_equal(pyramid.gaussian_kernel(0.0), [1.0])


def test_prepare_volume_checks_its_input():
    with pytest.raises(ValueError, match="volume"):
        mrf.prepare_volume(sitk.Image([4, 4], sitk.sitkFloat32))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    pair = make_synthetic_pair(7)
    d = tmp_path_factory.mktemp("cache")
    sitk.WriteImage(pair.us3d, str(d / "us3d.nrrd"))
    image = sitk.GetImageFromArray(pair.us2d)
    image.SetSpacing(pair.spacing)
    sitk.WriteImage(image, str(d / "us2d.mha"))
    sitk.WriteImage(sitk.GetImageFromArray(pair.fan.astype(np.uint8)), str(d / "fan.mha"))
    init = ",".join(f"{v:.6f}" for v in pair.params + np.array([0.05, -0.04, 0.03, 2, -2, 1]))
    return pair, d, init


def _run(d, init, out, *extra):
    code = main(["register", "slice", "--us3d", str(d / "us3d.nrrd"), "--us2d",
                 str(d / "us2d.mha"), "--fan-mask", str(d / "fan.mha"), f"--init={init}",
                 "--out", str(out), "--device", "cpu", *extra])
    assert code == 0
    return json.loads(out.read_text())


def _caches(d):
    return sorted(d.glob("us3d.nrrd.usnav-pyramid-*.npz"))


def test_register_slice_caches_the_pyramid(files, tmp_path, monkeypatch, capsys):
    pair, d, init = files
    for old in _caches(d):
        old.unlink()
    builds = []
    real = pyramid.build_pyramid

    def counting(*args, **kwargs):
        builds.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(pyramid, "build_pyramid", counting)
    first = _run(d, init, tmp_path / "a.json")
    assert first["pyramid_cache"] == "built" and len(builds) == 1
    (path,) = _caches(d)
    key = cache.pyramid_key(sitk.ReadImage(str(d / "us3d.nrrd")), "fast")
    assert path == cache.cache_path(d / "us3d.nrrd", key) and len(key) == 32
    second = _run(d, init, tmp_path / "b.json")
    assert second["pyramid_cache"] == "loaded" and len(builds) == 1
    plain = _run(d, init, tmp_path / "c.json", "--no-cache")
    assert plain["pyramid_cache"] == "off" and len(builds) == 1
    for doc in (second, plain):
        assert doc["params"] == first["params"]
        assert doc["similarity_after"] == first["similarity_after"]
    assert "warning" not in capsys.readouterr().err

    # A corrupt or truncated file is rebuilt with a one-line warning, never a crash.
    for damage in (lambda b: b[: len(b) // 2], lambda b: b[:-200] + bytes(200),
                   lambda b: b"not a zip",
                   lambda b: b[: len(b) // 2] + bytes([b[len(b) // 2] ^ 0xFF])
                   + b[len(b) // 2 + 1:]):
        path.write_bytes(damage(path.read_bytes()))
        again = _run(d, init, tmp_path / "d.json")
        err = capsys.readouterr().err.strip().splitlines()
        assert again["pyramid_cache"] == "built" and again["params"] == first["params"]
        assert len(err) == 1 and err[0].startswith("warning:") and "rebuilding" in err[0]
        assert _caches(d) == [path]
    assert len(builds) == 5


def test_a_changed_volume_gets_a_new_key(files, tmp_path):
    pair, d, init = files
    key = cache.pyramid_key(pair.us3d, "fast")
    moved = sitk.Image(pair.us3d)
    moved.SetOrigin(np.add(pair.us3d.GetOrigin(), (0.0, 0.0, 0.1)).tolist())
    changed = sitk.Image(pair.us3d)
    changed[0, 0, 0] = float(changed[0, 0, 0]) + 1.0
    keys = {key, cache.pyramid_key(moved, "fast"), cache.pyramid_key(changed, "fast"),
            cache.pyramid_key(pair.us3d, "paper")}
    assert len(keys) == 4
    assert cache.pyramid_key(sitk.Image(pair.us3d), "fast") == key
    _run(d, init, tmp_path / "a.json")
    sitk.WriteImage(changed, str(d / "us3d.nrrd"))
    try:
        doc = _run(d, init, tmp_path / "b.json")
        assert doc["pyramid_cache"] == "built"
        read = sitk.ReadImage(str(d / "us3d.nrrd"))
        assert _caches(d) == [cache.cache_path(d / "us3d.nrrd", cache.pyramid_key(read, "fast"))]
    finally:
        sitk.WriteImage(pair.us3d, str(d / "us3d.nrrd"))


def test_an_unwritable_folder_is_a_warning(files, tmp_path, monkeypatch, capsys):
    _, d, init = files

    def refuse(*args, **kwargs):
        raise ValueError("folder refuses the file")

    monkeypatch.setattr(cache, "save_pyramid", refuse)
    for old in _caches(d):
        old.unlink()
    doc = _run(d, init, tmp_path / "a.json")
    err = capsys.readouterr().err.strip().splitlines()
    assert doc["pyramid_cache"] == "built, not cached" and not _caches(d)
    assert len(err) == 1 and "cannot write the pyramid cache" in err[0]


def test_prepare_benchmark_refuses_bad_repeats(capsys):
    assert main(["bench", "slice-prepare", "--repeats", "0", "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--repeats" in err
