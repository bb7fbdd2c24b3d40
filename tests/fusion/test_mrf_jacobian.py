"""The LM steps' Jacobian from the volume's gradient (fusion.mrf.jacobian, lm_steps)."""

import numpy as np
import pytest
import SimpleITK as sitk
import torch

from fusion import slicing
from fusion.mrf import jacobian, lm_steps
from fusion.mrf.levels import _Problem

torch.set_num_threads(1)


def _linear_level():
    """A volume whose voxels are an affine function of the physical point (tilted, anisotropic)."""
    size, spacing = (40, 36, 30), (0.7, 0.9, 1.3)
    img = sitk.Image(list(size), sitk.sitkFloat32)
    img.SetSpacing(spacing)
    img.SetOrigin((-14.0, -16.0, -19.0))
    c, s = np.cos(0.3), np.sin(0.3)
    img.SetDirection((c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0))
    k, j, i = np.meshgrid(*(np.arange(n) for n in size[::-1]), indexing="ij")
    index = np.stack([i, j, k], axis=-1).reshape(-1, 3).astype(np.float64)
    direction = np.array(img.GetDirection()).reshape(3, 3)
    physical = np.array(img.GetOrigin()) + (index * spacing) @ direction.T
    slope = np.array([1.5, -2.0, 0.8])
    arr = (physical @ slope + 50.0).reshape(size[::-1]).astype(np.float32)
    volume = sitk.GetImageFromArray(arr)
    volume.CopyInformation(img)
    return slicing.volume_level(volume, "cpu"), slope


def _points():
    u, v = np.meshgrid(np.linspace(-6.0, 6.0, 9), np.linspace(-5.0, 5.0, 7))
    return np.column_stack([u.ravel(), v.ravel()])


def test_gradient_volume_is_central_differences_in_normalised_units():
    rng = np.random.default_rng(0)
    arr = rng.normal(size=(5, 6, 7)).astype(np.float32)
    volume = sitk.GetImageFromArray(arr)
    volume.SetSpacing((0.5, 2.0, 3.0))
    level = slicing.volume_level(volume, "cpu")
    g = jacobian.gradient_volume(level)[0].numpy()
    np.testing.assert_array_equal(g[0], arr)
    for channel, axis in ((1, 2), (2, 1), (3, 0)):  # normalised x, y, z = array axes 2, 1, 0
        expected = np.gradient(arr.astype(np.float64), axis=axis) * (arr.shape[axis] - 1) / 2
        np.testing.assert_allclose(g[channel], expected, rtol=1e-6, atol=1e-5)
    assert jacobian.gradient_volume(level) is jacobian.gradient_volume(level)  # built once


def test_chain_rule_gives_the_exact_derivative_on_an_affine_volume():
    """On an affine field trilinear sampling is exact, so the analytic derivative of every pixel's
    value equals the change of a·p under each parameter (checked by central differences)."""
    level, slope = _linear_level()
    pts = _points()
    params = np.array([[0.1, -0.2, 0.15, 1.0, -2.0, 0.5], [-0.05, 0.1, 0.3, -1.5, 0.5, 2.0]])
    values, grads, inside = jacobian.sample_with_gradient(level, params, pts)
    assert inside.all()
    dv = jacobian.residual_derivatives(grads, jacobian.map_derivatives(level, params,
                                                                       lambda p: p), pts)
    q = np.column_stack([pts, np.zeros(len(pts)), np.ones(len(pts))])
    for b, p in enumerate(params):
        m = slicing.matrices_from_params(p[None])[0]
        np.testing.assert_allclose(values[b], (q @ np.linalg.inv(m).T)[:, :3] @ slope + 50.0,
                                   rtol=0, atol=1e-3)
        for k in range(6):
            e = np.zeros(6)
            e[k] = 1e-5
            plus, minus = (np.linalg.inv(slicing.matrices_from_params((p + d)[None])[0])
                           for d in (e, -e))
            exact = ((q @ plus.T)[:, :3] - (q @ minus.T)[:, :3]) @ slope / 2e-5
            np.testing.assert_allclose(dv[b, k], exact, rtol=1e-4, atol=1e-3 * np.abs(
                exact).max())


@pytest.mark.parametrize("similarity", ["ssd", "ncc"])
def test_analytic_system_equals_the_differences_where_both_are_exact(similarity):
    """On the affine volume the probes' differences are exact too (up to float32), so the
    residuals and Jacobian from the gradient equal those from central differences, NCC's
    standardisation included."""
    level, _ = _linear_level()
    pts = _points()
    target = np.random.default_rng(1).normal(50.0, 10.0, len(pts))
    problem = _Problem(level, pts, target, similarity, 0.25, np.full(6, -np.inf),
                       np.full(6, np.inf), np.zeros(3), np.zeros(3))
    zs = np.array([[0.1, -0.2, 0.15, 1.0, -2.0, 0.5], [-0.05, 0.1, 0.3, -1.5, 0.5, 2.0]])
    h = np.array([2e-3] * 3 + [2e-2] * 3)
    offsets = np.zeros((13, 6))
    for i in range(6):
        offsets[1 + 2 * i, i], offsets[2 + 2 * i, i] = h[i], -h[i]
    values, inside = slicing.sample_slices(level, (zs[:, None] + offsets).reshape(-1, 6), pts,
                                           "zeros")
    sel_c, r_c, jac_c = lm_steps.difference_system(problem, values.reshape(2, 13, -1),
                                                   inside.reshape(2, 13, -1), h)
    values, grads, inside = jacobian.sample_with_gradient(level, zs, pts)
    dv = jacobian.residual_derivatives(grads, jacobian.map_derivatives(level, zs, lambda p: p),
                                       pts)
    sel_a, r_a, jac_a = lm_steps.analytic_system(problem, values, dv, inside)
    np.testing.assert_array_equal(sel_a, sel_c)
    np.testing.assert_allclose(r_a, r_c, rtol=0, atol=1e-5 * np.abs(r_c).max())
    # per parameter (rad and mm differ); NCC's translation columns vanish on an affine field
    # (a shift only adds a constant, which the standardisation removes)
    scale = np.maximum(np.abs(jac_c).max(axis=2, keepdims=True), 1e-2 * np.abs(jac_c).max())
    np.testing.assert_allclose(jac_a / scale, jac_c / scale, rtol=0, atol=1e-2)  # float32


def test_stencil_gradient_equals_the_gradient_tensor_away_from_the_faces(monkeypatch):
    """A large level's 7-point stencil gives the tensor's gradient (trilinear interpolation
    commutes with whole-voxel shifts) at every point more than a voxel inside."""
    rng = np.random.default_rng(2)
    volume = sitk.GetImageFromArray(rng.normal(100.0, 30.0, (20, 24, 28)).astype(np.float32))
    volume.SetSpacing((0.8, 0.6, 1.1))
    volume.SetOrigin((-11.0, -7.0, -10.0))
    level = slicing.volume_level(volume, "cpu")
    pts = _points() * 1.4
    params = np.array([[0.2, -0.1, 0.3, 0.5, -1.0, 0.8], [-0.3, 0.25, -0.1, -1.0, 0.5, -2.0]])
    monkeypatch.setattr(jacobian, "STENCIL_VOXELS", level.data.numel() + 1)
    v_t, g_t, in_t = jacobian.sample_with_gradient(level, params, pts)
    monkeypatch.setattr(jacobian, "STENCIL_VOXELS", 0)
    v_s, g_s, in_s = jacobian.sample_with_gradient(level, params, pts)
    np.testing.assert_array_equal(in_s, in_t)
    q = np.column_stack([pts, np.ones(len(pts))])
    norm = np.einsum("bij,pj->bpi", slicing._norm_maps(level, params), q)
    margin = 1.0 - 2.0 / (np.array(level.size) - 1.0)  # a voxel from each face
    deep = np.all(np.abs(norm) < margin, axis=2)
    assert deep.sum() > 50 and (in_t & ~deep).any()  # both kinds of points are there
    np.testing.assert_allclose(v_s[in_t], v_t[in_t], rtol=1e-6, atol=1e-3)
    np.testing.assert_allclose(g_s[deep], g_t[deep], rtol=0, atol=1e-3 * np.abs(g_t).max())
