"""Seed 003 Algorithm 1: exact MRF minimiser, slice reuse, presets, and registration vs truth."""

import itertools

import numpy as np
import pytest
import SimpleITK as sitk
import torch

from fusion import mrf
from fusion.mrf.levels import _Problem
from fusion.phantoms.slice_pairs import make_synthetic_pair

torch.set_num_threads(1)

SMALL = mrf.SearchSettings("test", labels=5, shrink=0.15, levels=(
    mrf.LevelSettings(4, 0.1, 3.0, max_iterations=30, patience=8, pixels=300,
                      min_radius_voxels=0.25),
    mrf.LevelSettings(2, 0.05, 1.0, max_iterations=30, patience=8, pixels=600,
                      min_radius_voxels=0.25),
    mrf.LevelSettings(1, 0.02, 0.5, max_iterations=0, pixels=2000, refine_iterations=8)))


@pytest.fixture(scope="module")
def pair():
    return make_synthetic_pair(4)


class _Quadratic:
    """A stand-in cost (x − x0)ᵀ A (x − x0) that counts the slices it is asked for."""

    class volume:  # noqa: N801 - mimics VolumeLevel's attribute
        spacing = (1.0, 1.0, 1.0)

    def __init__(self, a, x0):
        self.a, self.x0, self.slices, self.calls = a, x0, 0, []

    def costs(self, z):
        z = np.atleast_2d(z)
        self.slices += len(z)
        self.calls.append(len(z))
        d = z - self.x0
        return np.einsum("bi,ij,bj->b", d, self.a, d), np.ones(len(z))

    def cost(self, z):
        return float(self.costs(z)[0][0])


@pytest.mark.parametrize("k", [3, 4])
def test_exact_minimiser_equals_brute_force(rng, k):
    for _ in range(3):
        tables = rng.normal(size=(15, k, k))
        tables[rng.random(tables.shape) < 0.1] = np.inf
        labels, energy = mrf.minimise_pairwise(tables)
        ref_labels, ref_energy = mrf.brute_force_pairwise(tables)
        assert energy == pytest.approx(ref_energy)
        np.testing.assert_array_equal(labels, ref_labels)
        recomputed = sum(tables[e, labels[i], labels[j]] for e, (i, j) in enumerate(mrf.EDGES))
        assert recomputed == pytest.approx(energy)


def test_distinct_slices_per_iteration():
    assert mrf.distinct_slices(5) == 265  # 1 + 6·4 + 15·4², not 15·25 = 375
    assert mrf.distinct_slices(3) == 73
    assert mrf.distinct_slices(4) == 15 * 16  # even k: no zero label to share
    plan = mrf.slice_plan(5)
    # Every table entry reads the slice that changes exactly its two labels (zero = unchanged).
    for e, (i, j) in enumerate(mrf.EDGES):
        for a, b in itertools.product(range(5), repeat=2):
            s = plan.table_index[e, a, b]
            changed = {(n, lab) for n, lab in zip(plan.nodes[s], plan.labels[s], strict=True)
                       if n >= 0}
            assert changed == {(n, lab) for n, lab in ((i, a), (j, b)) if lab != plan.zero}


def test_one_iteration_samples_264_new_slices(rng):
    m = rng.normal(size=(6, 6))
    problem = _Quadratic(m @ m.T + np.eye(6), np.array([0.3, -0.2, 0.1, 4.0, -3.0, 2.0]))
    start = np.zeros(6)
    level = mrf.LevelSettings(4, 0.2, 5.0, max_iterations=1, patience=30)
    mrf.mrf_level(problem, start, problem.cost(start), level, 5, 0.1)
    tables, *candidate = problem.calls[1:]
    assert tables == 264  # the unchanged slice's cost is the current one: reused
    assert sum(candidate) <= 1  # the chosen labelling: looked up when it changes ≤ 2 values


def test_search_converges_on_a_coupled_quadratic(rng):
    m = rng.normal(size=(6, 6))
    x0 = np.array([0.3, -0.2, 0.4, 8.0, -5.0, 10.0])
    a = np.eye(6) + 0.15 * (m + m.T)  # coupled, well conditioned
    assert np.linalg.eigvalsh(a).min() > 0.1
    scale = np.diag([20.0, 20.0, 20.0, 1.0, 1.0, 1.0])  # 0.05 rad weighs like 1 mm
    problem = _Quadratic(scale @ a @ scale, x0)
    level = mrf.LevelSettings(4, 0.2, 5.0, max_iterations=200, patience=30)
    z, cost, n = mrf.mrf_level(problem, np.zeros(6), problem.cost(np.zeros(6)), level, 5, 0.1)
    np.testing.assert_allclose(z[:3], x0[:3], atol=0.005)
    np.testing.assert_allclose(z[3:], x0[3:], atol=0.05)
    assert cost < 1e-2 and n <= 200


def test_paper_preset_is_seed_003s_settings():
    paper = mrf.PRESETS["paper"]
    assert paper.labels == 5 and paper.shrink == 0.1
    assert [lv.factor for lv in paper.levels] == [4, 2, 1]
    assert [(lv.translation_radius, lv.rotation_radius) for lv in paper.levels] == [
        (5.0, 0.2), (3.0, 0.15), (1.0, 0.1)]
    assert all(lv.patience == 30 and lv.max_iterations == 200 and lv.pixels is None
               and lv.refine_iterations == 0 and lv.global_candidates == 0
               and lv.min_radius_voxels == 0 for lv in paper.levels)


def test_search_frame_round_trip(rng):
    params = np.column_stack([rng.uniform(-1, 1, (10, 3)), rng.uniform(-50, 50, (10, 3))])
    centre, anchor = np.array([40.0, 60.0, 0.0]), rng.normal(0, 30, 3)
    z = mrf.search_from_params(params, centre, anchor)
    np.testing.assert_allclose(mrf.params_from_search(z, centre, anchor), params, atol=1e-9)


def test_registration_recovers_the_truth(pair, rng):
    for _ in range(2):
        init = pair.params + np.concatenate([rng.uniform(-0.08, 0.08, 3),
                                             rng.uniform(-3, 3, 3)])
        res = mrf.register_slice(pair.us3d, pair.us2d, pair.spacing, init, preset=SMALL,
                                 mask=pair.fan, seed=1, device="cpu")
        assert np.linalg.norm(res.params[:3] - pair.params[:3]) < 0.015
        assert np.linalg.norm(res.params[3:] - pair.params[3:]) < 0.3
        assert res.similarity_after < res.similarity_before
        assert len(res.iterations) == 3 and res.iterations[2] == 0
        np.testing.assert_allclose(res.us2d_from_us3d[:3, 3], res.params[3:])


def test_fast_preset_from_a_far_start_and_ncc_under_gain(pair):
    init = pair.params + np.array([0.25, -0.2, 0.3, 8.0, -6.0, 7.0])
    res = mrf.register_slice(pair.us3d, 1.7 * pair.us2d + 20.0, pair.spacing, init,
                             preset="fast", similarity="ncc", mask=pair.fan, seed=0,
                             device="cpu")
    assert np.linalg.norm(res.params[:3] - pair.params[:3]) < 0.02
    assert np.linalg.norm(res.params[3:] - pair.params[3:]) < 0.5
    assert res.global_candidates[0] == 4096


def test_carry_start_keeps_the_start_s_descendant_beside_the_best(pair):
    """From a far start the screen's best outrank the start's own refinement: with
    carry_start it goes on too, one hypothesis more a level while outranked, and the
    judge still picks the truth among them."""
    from dataclasses import replace

    init = pair.params + np.array([0.25, -0.2, 0.3, 8.0, -6.0, 7.0])
    two = replace(mrf.PRESETS["fast"], levels=tuple(
        replace(lv, keep=2) for lv in mrf.PRESETS["fast"].levels))
    runs = {carry: mrf.register_slice(pair.us3d, pair.us2d, pair.spacing, init,
                                      preset=replace(two, carry_start=carry),
                                      mask=pair.fan, seed=0, device="cpu")
            for carry in (False, True)}
    assert runs[False].hypotheses == [2, 2, 2, 2]
    assert runs[True].hypotheses[:2] == [3, 3]  # the best two and the start's descendant
    assert all(n in (2, 3) for n in runs[True].hypotheses)
    for res in runs.values():
        assert np.linalg.norm(res.params[:3] - pair.params[:3]) < 0.01
        assert np.linalg.norm(res.params[3:] - pair.params[3:]) < 0.2


def test_fast_preset_carries_hypotheses_from_starts_as_far_as_seed_003s(pair):
    # Starts of the §V-B range (±0.5 rad, ±12 mm per parameter); on this pair one single
    # search path (keep = 1) ends 0.5 rad away from the third of them.
    rng = np.random.default_rng(0)
    for i in range(4):
        init = pair.params + np.concatenate([rng.uniform(-0.5, 0.5, 3),
                                             rng.uniform(-12, 12, 3)])
        res = mrf.register_slice(pair.us3d, pair.us2d, pair.spacing, init, preset="fast",
                                 mask=pair.fan, seed=i, device="cpu")
        assert np.linalg.norm(res.params[:3] - pair.params[:3]) < 0.01
        assert np.linalg.norm(res.params[3:] - pair.params[3:]) < 0.2
        assert res.hypotheses == [lv.keep for lv in mrf.PRESETS["fast"].levels]
        assert res.to_dict()["hypotheses"] == res.hypotheses


def test_the_screen_runs_where_the_start_misses_the_volume(pair):
    from fusion import slicing

    level = slicing.volume_pyramid(pair.us3d, (1,), "cpu")[0]
    pixels, sp, fan = slicing.check_image(pair.us2d, pair.spacing, pair.fan)
    img = slicing.image_pyramid(pixels, sp, fan, (1,))[0]
    idx = np.flatnonzero(img.mask.reshape(-1))
    centre = np.append(img.points(idx).mean(axis=0), 0.0)
    start = pair.params + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 60.0])  # 60 mm off the plane
    half_width = np.array([0.3, 0.3, 0.3, 70.0, 70.0, 70.0])
    problem = _Problem(level, img.points(idx), img.pixels.reshape(-1)[idx], "ncc",
                       slicing.MIN_OVERLAP, start - half_width, start + half_width,
                       centre, mrf.search_frame(start, centre))
    z0 = np.concatenate([start[:3], np.zeros(3)])
    assert not np.isfinite(problem.cost(z0))
    screen = mrf.LevelSettings(1, 0.1, 1.0, global_candidates=256, global_keep=4,
                               refine_iterations=2)
    hypotheses, screened, steps, own = mrf.global_level(
        problem, z0, problem.cost(z0), screen, half_width, np.random.default_rng(0))
    assert screened == 256 and len(hypotheses) == 4 and steps > 0
    assert own is None  # the start itself was not refined (it misses the volume)
    costs = [c for _, c in hypotheses]
    assert np.all(np.isfinite(costs)) and costs == sorted(costs)


def test_refining_hypotheses_together_takes_each_ones_own_steps(pair):
    from fusion import slicing

    level = slicing.volume_pyramid(pair.us3d, (2,), "cpu")[0]
    pixels, sp, fan = slicing.check_image(pair.us2d, pair.spacing, pair.fan)
    img = slicing.image_pyramid(pixels, sp, fan, (2,))[0]
    idx = np.flatnonzero(img.mask.reshape(-1))[::3]
    centre = np.append(img.points(idx).mean(axis=0), 0.0)
    bound = np.array([0.3] * 3 + [10.0] * 3)
    problem = _Problem(level, img.points(idx), img.pixels.reshape(-1)[idx], "ncc",
                       slicing.MIN_OVERLAP, pair.params - bound, pair.params + bound,
                       centre, mrf.search_frame(pair.params, centre))
    rng = np.random.default_rng(3)
    seeds = [np.concatenate([pair.params[:3], np.zeros(3)])
             + np.concatenate([rng.uniform(-0.05, 0.05, 3), rng.uniform(-2, 2, 3)])
             for _ in range(3)]
    seeds = [(z, problem.cost(z)) for z in seeds]
    together = mrf.refine_many(problem, seeds, 4)
    for (z, c), (z_all, c_all, n_all) in zip(seeds, together, strict=True):
        z_one, c_one, n_one = mrf.refine_level(problem, z, c, 4)
        assert n_all == n_one and c_all < c
        np.testing.assert_allclose(z_all, z_one, rtol=0, atol=1e-9)
        assert c_all == pytest.approx(c_one, abs=1e-12)


def _level_problem(pair, similarity, step=3):
    from fusion import slicing

    level = slicing.volume_pyramid(pair.us3d, (2,), "cpu")[0]
    pixels, sp, fan = slicing.check_image(pair.us2d, pair.spacing, pair.fan)
    img = slicing.image_pyramid(pixels, sp, fan, (2,))[0]
    idx = np.flatnonzero(img.mask.reshape(-1))[::step]
    centre = np.append(img.points(idx).mean(axis=0), 0.0)
    bound = np.array([0.3] * 3 + [30.0] * 3)
    return _Problem(level, img.points(idx), img.pixels.reshape(-1)[idx], similarity,
                    slicing.MIN_OVERLAP, pair.params - bound, pair.params + bound, centre,
                    mrf.search_frame(pair.params, centre))


@pytest.mark.parametrize("similarity", ["ssd", "ncc"])
def test_batched_lm_step_is_each_hypothesis_own_step_on_its_own_pixels(pair, similarity):
    """The batch of Levenberg–Marquardt steps equals, per hypothesis, the step computed
    directly on the pixels that stay inside the volume in all its probes (its own mask)."""
    from fusion import slicing
    from fusion.mrf import lm_steps

    problem = _level_problem(pair, similarity)
    z0 = np.concatenate([pair.params[:3], np.zeros(3)])
    paras = [z0 + np.array([0.02, -0.01, 0.03, dx, 1.0, -0.5]) for dx in (0.0, 12.0, 20.0)]
    h = np.array([0.004] * 3 + [0.5] * 3)
    offsets = np.zeros((13, 6))
    for i in range(6):
        offsets[1 + 2 * i, i], offsets[2 + 2 * i, i] = h[i], -h[i]
    probe = np.concatenate([p[None] + offsets for p in paras])
    values, inside = slicing.sample_slices(problem.volume, problem.params(probe), problem.points)
    values, inside = values.reshape(3, 13, -1), inside.reshape(3, 13, -1)
    kept = inside.all(axis=1).mean(axis=1)
    assert 0.25 < kept[2] < kept[1] < kept[0]  # three different masks
    mus = [1e-3, 0.1, 10.0]
    systems = lm_steps._systems_of(3, lm_steps.difference_system(problem, values, inside, h))
    batch = lm_steps.damped_steps(paras, systems, mus)
    for p, v, m, mu, trials in zip(paras, values, inside, mus, batch, strict=True):
        keep = m.all(axis=0)
        s, t = v[:, keep].astype(np.float64), problem.target[keep].astype(np.float64)
        if similarity == "ncc":
            s = (s - s.mean(axis=1, keepdims=True)) / s.std(axis=1, keepdims=True)
            t = (t - t.mean()) / t.std()
        jac = np.stack([(s[1 + 2 * i] - s[2 + 2 * i]) / (2 * h[i]) for i in range(6)], axis=1)
        jtj, g = jac.T @ jac, jac.T @ (s[0] - t)
        d = np.sqrt(np.diag(jtj))
        for k, damping in enumerate((0.1 * mu, mu, 10 * mu, 100 * mu)):
            step = np.linalg.solve(jtj / np.outer(d, d) + damping * np.eye(6), g / d) / d
            assert trials[k][0] == pytest.approx(damping)
            np.testing.assert_allclose(trials[k][1], p - step, rtol=0, atol=1e-9)


def test_analytic_refinement_reaches_the_truth_and_local_ncc_keeps_differences(pair):
    from fusion import slicing
    from fusion.mrf import local_ncc

    problem = _level_problem(pair, "ncc")
    truth = np.concatenate([pair.params[:3], np.zeros(3)])
    z = truth + np.array([0.04, -0.03, 0.03, 2.0, -1.5, 1.0])
    c = problem.cost(z)
    z_a, c_a, _ = mrf.refine_many(problem, [(z, c)], 15, "analytic")[0]
    assert c_a < c
    assert np.abs(z_a[:3] - truth[:3]).max() < 0.01 and np.abs(z_a[3:]).max() < 0.5
    # local NCC has no analytic form here: "analytic" takes its central differences
    pixels, sp, fan = slicing.check_image(pair.us2d, pair.spacing, pair.fan)
    img = slicing.image_pyramid(pixels, sp, fan, (2,))[0]
    idx = local_ncc.patch_indices(img.mask, 40, np.random.default_rng(0)).reshape(-1)
    lncc = _Problem(problem.volume, img.points(idx), img.pixels.reshape(-1)[idx], "lncc",
                    slicing.MIN_OVERLAP, problem.lo, problem.hi, problem.centre,
                    problem.anchor)
    c = lncc.cost(z)
    central = mrf.refine_many(lncc, [(z, c)], 3, "central")[0]
    fallback = mrf.refine_many(lncc, [(z, c)], 3, "analytic")[0]
    assert central[1] < c
    np.testing.assert_array_equal(central[0], fallback[0])


def test_lm_forward_differences_and_step_tolerance(pair):
    problem = _level_problem(pair, "ncc")
    z = np.concatenate([pair.params[:3], np.zeros(3)]) + np.array([0.03, -0.02, 0.02, 1.5, -1.0,
                                                                  0.8])
    c = problem.cost(z)
    tight = mrf.refine_many(problem, [(z, c)], 10, "central", 0.0)[0]
    loose = mrf.refine_many(problem, [(z, c)], 10, "central", 0.5)[0]
    forward = mrf.refine_many(problem, [(z, c)], 10, "forward", 0.05)[0]
    assert tight[2] == 10 and loose[2] < tight[2]  # a coarser tolerance stops sooner
    for _, cost, _ in (tight, loose, forward):
        assert cost < c
    with pytest.raises(ValueError, match="jacobian"):
        mrf.refine_many(problem, [(z, c)], 2, "backward")
    for bad in ({"jacobian": "backward"}, {"step_tolerance": -1.0}):
        with pytest.raises(ValueError, match="level 1"):
            mrf.SearchSettings("x", 5, 0.1, (mrf.LevelSettings(4, 0.1, 1.0, **bad),)).check()


@pytest.mark.parametrize("jacobian", ["central", "analytic"])
def test_a_rejected_step_keeps_its_normal_equations(pair, monkeypatch, jacobian):
    """Each pose's normal equations are sampled once: after a rejected step the hypothesis
    steps again, more damped, from the system it has, which is the one sampled afresh at
    that pose (alone or beside other hypotheses: the same to float32 rounding of the grid)."""
    from fusion.mrf import lm_steps

    problem = _level_problem(pair, "ncc")
    z0 = np.concatenate([pair.params[:3], np.zeros(3)])
    seeds = [z0 + np.array(d) for d in ([0.03, -0.02, 0.02, 1.5, -1.0, 0.8],
                                         [-0.02, 0.01, 0.03, -1.0, 2.0, 0.5])]
    seeds = [(z, problem.cost(z)) for z in seeds]
    real = lm_steps.normal_equations
    asked = []

    def spy(problem, paras, *args):
        out = real(problem, paras, *args)
        for p, system in zip(paras, out, strict=True):
            asked.append(p.tobytes())
            alone = real(problem, [p], *args)[0]
            np.testing.assert_allclose(alone[0], system[0], rtol=1e-6, atol=1e-9)
            np.testing.assert_allclose(alone[1], system[1], rtol=1e-6, atol=1e-9)
        return out

    monkeypatch.setattr(lm_steps, "normal_equations", spy)
    refined = mrf.refine_many(problem, seeds, 15, jacobian, 0.0)
    assert len(set(asked)) == len(asked)  # no pose sampled twice
    steps = sum(n for *_, n in refined)
    assert len(asked) < steps  # rejected steps (tolerance 0 runs to the end) sampled nothing
    for (_, c), (_, c_r, _) in zip(seeds, refined, strict=True):
        assert c_r < c


def test_the_two_pass_screen_scores_only_its_best_on_every_pixel(pair, monkeypatch):
    """With screen_pixels the screen scores every candidate on every k-th pixel, then its
    screen_keep best on all; kept as wide as the candidates it is the one-pass screen."""
    from dataclasses import replace

    from fusion.mrf import levels

    problem = _level_problem(pair, "ncc", step=2)
    z0 = np.concatenate([pair.params[:3], np.zeros(3)]) + np.array([0.1, 0, 0, 3.0, 0, 0])
    half_width = np.array([0.2] * 3 + [8.0] * 3)
    one = mrf.LevelSettings(8, 0.1, 1.0, max_iterations=0, global_candidates=256,
                            global_keep=4, refine_iterations=2)
    scored = []  # (pixels, candidates) of each costs call

    def spy(self, z):
        scored.append((len(self.points), len(np.atleast_2d(z))))
        return real(self, z)

    real = levels._Problem.costs
    monkeypatch.setattr(levels._Problem, "costs", spy)
    runs, c0 = {}, problem.cost(z0)
    for name, lv in (("one pass", one),
                     ("all kept", replace(one, screen_pixels=50, screen_keep=256)),
                     ("two pass", replace(one, screen_pixels=50, screen_keep=32))):
        scored.clear()
        counted = replace(problem, slices=5)
        runs[name] = mrf.global_level(counted, z0, c0, lv, half_width,
                                      np.random.default_rng(0))[0]
        runs[name + " calls"] = list(scored)
        assert counted.slices == 5 + sum(b for _, b in scored)  # every slice counted once
    n = len(problem.points)
    k = n // 50
    assert runs["two pass calls"][:2] == [(len(problem.points[::k]), 256), (n, 32)]
    assert runs["one pass calls"][0] == (n, 256)
    for (za, ca), (zb, cb) in zip(runs["one pass"], runs["all kept"], strict=True):
        np.testing.assert_array_equal(za, zb)
        assert ca == cb
    best_one = runs["one pass"][0][1]
    assert runs["two pass"][0][1] <= best_one + 0.05  # the rough pass keeps the good poses
    for bad, match in (({"screen_pixels": 8}, "screen_pixels"),
                       ({"screen_keep": 2}, "screen_keep")):
        with pytest.raises(ValueError, match=match):
            mrf.SearchSettings("x", 5, 0.1, (replace(one, **bad),)).check()


def test_a_level_screens_or_runs_the_mrf_not_both(pair):
    both = mrf.SearchSettings("x", 5, 0.1, (mrf.LevelSettings(
        4, 0.1, 1.0, max_iterations=5, global_candidates=64),))
    with pytest.raises(ValueError, match="not both"):
        mrf.register_slice(pair.us3d, pair.us2d, pair.spacing, pair.params, preset=both)
    none_kept = mrf.SearchSettings("x", 5, 0.1, (mrf.LevelSettings(4, 0.1, 1.0, keep=0),))
    with pytest.raises(ValueError, match="keep"):
        mrf.register_slice(pair.us3d, pair.us2d, pair.spacing, pair.params, preset=none_kept)


def test_prior_bounds_every_parameter(pair):
    init = pair.params + np.array([0.05, 0.0, 0.0, 3.0, 0.0, 0.0])
    res = mrf.register_slice(pair.us3d, pair.us2d, pair.spacing, init, preset=SMALL,
                             mask=pair.fan, max_motion=(0.01, 0.5), device="cpu")
    assert np.all(np.abs(res.params[:3] - init[:3]) <= 0.01 + 1e-9)
    assert np.all(np.abs(res.params[3:] - init[3:]) <= 0.5 + 1e-9)


def test_bad_input_gets_clear_errors(pair):
    with pytest.raises(ValueError, match="misses the volume"):
        mrf.register_slice(pair.us3d, pair.us2d, pair.spacing,
                           pair.params + np.array([0, 0, 0, 0, 0, 300.0]), preset=SMALL)
    bad = pair.us2d.copy()
    bad[5, 5] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        mrf.register_slice(pair.us3d, bad, pair.spacing, pair.params, preset=SMALL)
    image = sitk.GetImageFromArray(pair.us2d)
    image.SetSpacing((0.8, 0.8))
    with pytest.raises(ValueError, match="mismatched spacing"):
        mrf.register_slice(pair.us3d, image, 0.5, pair.params, preset=SMALL)
    with pytest.raises(ValueError, match="at least 2 labels"):
        mrf.register_slice(pair.us3d, pair.us2d, pair.spacing, pair.params,
                           preset=mrf.SearchSettings("x", 0, 0.1, SMALL.levels))
    negative = mrf.SearchSettings("x", 5, 0.1, (mrf.LevelSettings(2, -0.1, 1.0),))
    with pytest.raises(ValueError, match="rotation_radius must be a non-negative"):
        mrf.register_slice(pair.us3d, pair.us2d, pair.spacing, pair.params, preset=negative)
    with pytest.raises(ValueError, match="no labels|positive number of labels"):
        mrf.label_offsets(0, np.ones(6))
    with pytest.raises(ValueError, match="non-negative"):
        mrf.label_offsets(5, [0.1, 0.1, -0.1, 1, 1, 1])
    with pytest.raises(ValueError, match="preset"):
        mrf.register_slice(pair.us3d, pair.us2d, pair.spacing, pair.params, preset="slow")


def test_prepare_volume_follows_the_preset_factors_and_axes():
    from dataclasses import replace

    from fusion.phantoms.slice_pairs import make_synthetic_pair

    pair = make_synthetic_pair(seed=1)
    levels = mrf.prepare_volume(pair.us3d, "fast", "cpu")
    assert sorted(lv.factor for lv in levels) == sorted(
        {lv.factor for lv in mrf.PRESETS["fast"].levels} | {1})
    in_plane = replace(mrf.PRESETS["fast"], volume_axes=(0, 1))
    coarse = {lv.factor: lv for lv in mrf.prepare_volume(pair.us3d, in_plane, "cpu")}
    assert coarse[8].spacing[2] == pytest.approx(pair.us3d.GetSpacing()[2])
    assert coarse[8].spacing[0] == pytest.approx(8 * pair.us3d.GetSpacing()[0])
    with pytest.raises(ValueError, match="axes"):
        mrf.register_slice(pair.us3d, pair.us2d, pair.spacing,
                           preset=replace(in_plane, volume_axes=(5,)))


def test_image_reduction_bounds_the_pixels_but_not_below_the_voxel():
    from fusion.mrf import image_reduction

    # 820 × 616 at 0.085 mm against 0.5 mm voxels: 3, so 273 × 205 pixels are searched
    assert image_reduction((616, 820), (0.085, 0.085), (0.5, 0.5, 0.5), 80_000) == 3
    assert image_reduction((250, 300), (0.5, 0.5), (1.0, 1.0, 1.0), 80_000) == 1
    # 600 × 500 at 0.25 mm against 0.34 mm voxels: a reduced pixel would outgrow the voxel
    assert image_reduction((500, 600), (0.25, 0.25), (0.34, 0.34, 0.66), 80_000) == 1
    assert image_reduction((616, 820), (0.085, 0.085), (0.5, 0.5, 0.5), None) == 1
    assert mrf.PRESETS["paper"].max_image_pixels is None
    assert mrf.PRESETS["paper"].judge_pixels is None


def test_a_fine_image_is_reduced_and_still_registered(pair):
    from dataclasses import replace

    # the pair's image at 0.8 mm, upsampled 4 times (0.2 mm, 16× the pixels)
    big = np.kron(pair.us2d, np.ones((4, 4), np.float32))
    fan = np.kron(pair.fan, np.ones((4, 4), bool))
    # pixel (0, 0) of the fine image is 1.5 fine pixels before the coarse one's centre
    shift = np.array([0.0, 0.0, 0.0, 0.3, 0.3, 0.0])
    truth = pair.params + shift
    tight = replace(mrf.PRESETS["fast"], max_image_pixels=20_000)
    init = truth + np.array([0.05, -0.04, 0.05, 2.0, -2.0, 1.5])
    res = mrf.register_slice(pair.us3d, big, (0.2, 0.2), init, preset=tight, similarity="ncc",
                             mask=fan, device="cpu")
    assert res.settings["image_reduction"] == 2  # 320 × 240 over 20,000 pixels
    assert np.linalg.norm(res.params[:3] - truth[:3]) < 0.02
    assert np.linalg.norm(res.params[3:] - truth[3:]) < 0.6


def test_local_ncc_scores_the_truth_best_and_registers(pair):
    from fusion import slicing
    from fusion.mrf import local_ncc

    rng = np.random.default_rng(0)
    level = slicing.volume_level(pair.us3d, "cpu")
    idx = local_ncc.patch_indices(pair.fan, 300, rng)
    assert idx.shape == (300, 9) and pair.fan.reshape(-1)[idx].all()
    cols = pair.fan.shape[1]
    pts = np.column_stack([idx.reshape(-1) % cols, idx.reshape(-1) // cols]) * pair.spacing[0]
    target = pair.us2d.reshape(-1)[idx.reshape(-1)]
    offs = np.array([np.zeros(6), [0, 0, 0, 0, 0, 2.0], [0.05, 0, 0, 0, 0, 0]])
    costs, overlap = local_ncc.lncc_costs(level, pair.params + offs, pts, target)
    assert np.argmin(costs) == 0 and costs[0] < 0.7 and overlap[0] == 1.0
    # a gain and offset change nothing
    again, _ = local_ncc.lncc_costs(level, pair.params + offs, pts, 3.0 * target + 50.0)
    np.testing.assert_allclose(again, costs, rtol=1e-6)  # float32 pixels
    init = pair.params + np.array([0.06, -0.05, 0.04, 2.5, -2.0, 2.0])
    res = mrf.register_slice(pair.us3d, pair.us2d, pair.spacing, init, preset="fast",
                             similarity="lncc", mask=pair.fan, device="cpu")
    assert np.linalg.norm(res.params[:3] - pair.params[:3]) < 0.02
    assert np.linalg.norm(res.params[3:] - pair.params[3:]) < 0.5
