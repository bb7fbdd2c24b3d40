"""fusion.mrf.sobol: the same scrambled Sobol' points and generator use as scipy.stats.qmc."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest
from scipy.stats import qmc

from fusion.mrf import sobol


@pytest.mark.parametrize("d", [1, 2, 6])
@pytest.mark.parametrize("m", [0, 1, 5, 12])
def test_points_and_generator_state_equal_scipys(d, m):
    for seed in (0, 1, 20261213):
        ours, theirs = np.random.default_rng(seed), np.random.default_rng(seed)
        expected = qmc.Sobol(d, scramble=True, seed=theirs).random_base2(m)
        got = sobol.scrambled_sobol(d, m, ours)
        assert got.dtype == expected.dtype == np.float64 and got.shape == (2 ** m, d)
        assert np.array_equal(got, expected)
        # Both spawned one child and drew nothing from the parent: what follows is the same.
        assert (ours.bit_generator.seed_seq.n_children_spawned
                == theirs.bit_generator.seed_seq.n_children_spawned == 1)
        assert ours.random() == theirs.random()
        assert np.array_equal(sobol.scrambled_sobol(d, m, ours),
                              qmc.Sobol(d, scramble=True, seed=theirs).random_base2(m))


def test_every_supported_dimension_and_the_points_are_a_net():
    d = sobol.MAX_DIM
    rng = np.random.default_rng(7)
    got = sobol.scrambled_sobol(d, 6, rng)
    assert np.array_equal(got, qmc.Sobol(d, seed=np.random.default_rng(7)).random_base2(6))
    # A (0, m, 1)-net in each coordinate: one point in each of the 2^m equal intervals.
    for j in range(d):
        assert np.array_equal(np.sort(np.floor(got[:, j] * 64)), np.arange(64))


def test_direction_numbers_are_scipys():
    from scipy.stats._sobol import _initialize_v

    v = np.zeros((sobol.MAX_DIM, sobol.BITS), dtype=np.uint32)
    _initialize_v(v, dim=sobol.MAX_DIM, bits=sobol.BITS)
    assert np.array_equal(sobol.direction_numbers(sobol.MAX_DIM), v)


def test_bad_input_gets_clear_errors():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=f"d={sobol.MAX_DIM + 1}: must be between 1 and"):
        sobol.scrambled_sobol(sobol.MAX_DIM + 1, 3, rng)
    with pytest.raises(ValueError, match="d=0"):
        sobol.scrambled_sobol(0, 3, rng)
    with pytest.raises(ValueError, match="m=-1: m must be between 0 and 30"):
        sobol.scrambled_sobol(2, -1, rng)
    with pytest.raises(TypeError, match="numpy.random.Generator"):
        sobol.scrambled_sobol(2, 3, 0)
    assert rng.bit_generator.seed_seq.n_children_spawned == 0  # refused before spawning


def test_a_screened_registration_does_not_import_scipy_stats():
    code = textwrap.dedent("""
        import sys
        import numpy as np
        import torch
        torch.set_num_threads(1)
        import fusion.mrf as mrf
        import fusion.slice_io  # noqa: F401 - the command's own imports
        from fusion.phantoms.slice_pairs import make_synthetic_pair

        pair = make_synthetic_pair(4, shape=(40, 40, 40), image_shape=(36, 48))
        screen = mrf.SearchSettings("screen", 5, 0.1, (mrf.LevelSettings(
            2, 0.05, 1.0, max_iterations=0, pixels=300, global_candidates=64, global_keep=2,
            refine_iterations=2),))
        init = pair.params + np.array([0.02, 0.0, 0.0, 1.0, 0.0, 0.0])
        res = mrf.register_slice(pair.us3d, pair.us2d, pair.spacing, init, preset=screen,
                                 mask=pair.fan, device="cpu", seed=0)
        assert res.global_candidates[0] == 64, res.global_candidates
        print(sorted(m for m in sys.modules if m.startswith("scipy.stats")))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         encoding="utf-8", timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
