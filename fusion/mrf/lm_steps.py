"""One Levenberg–Marquardt iteration of the slice search: normal equations and trial steps.

:func:`fusion.mrf.levels.refine_many` takes the hypotheses of a level in
lockstep; each iteration asks :func:`normal_equations` for the ``JᵀJ`` and
``Jᵀr`` of every hypothesis whose pose moved (one that stayed put after a
rejected step keeps its system: the same pose gives the same slice), from
the residual of the slice against the image and its Jacobian: by central or
forward differences of probe slices, or from the volume's gradient
(:mod:`fusion.mrf.jacobian`); :func:`damped_steps` turns a system into four
damped steps (Marquardt's diagonal scaling, μ/10 … 100μ). SSD and NCC take
every hypothesis in one batch of array operations; local NCC one hypothesis
at a time. ``problem`` is a level's ``levels._Problem`` (volume, points,
target, similarity, min_overlap, params). Written here because the steps are
this search's own (SciPy's least_squares takes one problem at a time, with
its own sampling).
"""

from __future__ import annotations

import numpy as np

from fusion import slicing
from fusion.mrf import jacobian as slice_jacobian
from fusion.mrf import local_ncc

__all__ = ["normal_equations", "damped_steps", "difference_system", "analytic_system"]


def normal_equations(problem, paras, analytic: bool, offsets, h) -> list:
    """Each hypothesis' ``(JᵀJ (6, 6), Jᵀr (6,))`` at its pose ``paras[i]`` (None: it stops)."""
    zs = np.array(paras)
    if analytic:
        values, grads, inside = slice_jacobian.sample_with_gradient(
            problem.volume, problem.params(zs), problem.points)
        dv = slice_jacobian.residual_derivatives(
            grads, slice_jacobian.map_derivatives(problem.volume, zs, problem.params),
            problem.points)
        return _systems_of(len(paras), analytic_system(problem, values, dv, inside))
    rows = len(offsets)
    probe = (zs[:, None] + offsets[None]).reshape(-1, 6)
    values, inside = slicing.sample_slices(problem.volume, problem.params(probe),
                                           problem.points, "zeros")
    if problem.similarity == "lncc":
        return [_lncc_system(problem, values[rows * a:rows * (a + 1)],
                             inside[rows * a:rows * (a + 1)], h)
                for a in range(len(paras))]
    # every hypothesis' system in one batch of array operations
    return _systems_of(len(paras), difference_system(
        problem, values.reshape(len(paras), rows, -1), inside.reshape(len(paras), rows, -1), h))


def _systems_of(n: int, system) -> list:
    """Per hypothesis ``(JᵀJ, Jᵀr)`` from (sel, residuals (a, P), Jacobian (a, 6, P)), or None."""
    out: list = [None] * n
    if system is None:
        return out
    sel, r, jac = system
    jtj = jac @ jac.transpose(0, 2, 1)
    g = (jac @ r[..., None])[..., 0]
    for k, i in enumerate(sel):
        out[i] = (jtj[k], g[k])
    return out


def damped_steps(paras, systems, mus) -> list[list[tuple[float, np.ndarray]]]:
    """The four trial steps ``(μ, para)`` of each hypothesis from its ``(JᵀJ, Jᵀr)``.

    The normal equations are scaled by the diagonal of ``JᵀJ`` (Marquardt's
    scaling) and damped by ``μ/10, μ, 10μ, 100μ``; every hypothesis in one batch.
    """
    if not len(paras):
        return []
    jtj = np.stack([s[0] for s in systems])  # (A, 6, 6)
    g = np.stack([s[1] for s in systems])  # (A, 6)
    scale = np.sqrt(np.maximum(np.diagonal(jtj, axis1=1, axis2=2), 1e-30))  # (A, 6)
    a = jtj / (scale[:, :, None] * scale[:, None, :])
    b = g / scale
    damping = np.asarray(mus, dtype=np.float64)[:, None] * np.array([0.1, 1.0, 10.0, 100.0])
    steps = np.linalg.solve(a[:, None] + damping[..., None, None] * np.eye(6),
                            np.broadcast_to(b[:, None, :, None], damping.shape + (6, 1)))
    moved = np.asarray(paras)[:, None] - steps[..., 0] / scale[:, None]  # (A, 4, 6)
    return [[(float(m), p) for m, p in zip(dm, pm, strict=True)]
            for dm, pm in zip(damping, moved, strict=True)]


def _kept(problem, mask):
    """The hypotheses with enough pixels in ``mask`` (A, P): (sel, weights, counts), or None."""
    n = mask.sum(axis=1)
    enough = n >= max(16, problem.min_overlap * len(problem.points))
    if not enough.any():
        return None
    sel = np.flatnonzero(enough)
    return sel, mask[sel].astype(np.float64), n[sel].astype(np.float64)


def _standardise(v, w, nn):
    """``v`` (A, …, P) centred and scaled over each hypothesis' pixels ``w``; (v̂, σ)."""
    shape = (len(w),) + (1,) * (v.ndim - 2) + (-1,)
    wb = w.reshape(shape)
    c = (v - (v.sum(axis=-1, keepdims=True) / nn.reshape(shape[:-1] + (1,)))) * wb
    sigma = np.maximum(np.sqrt((c * c).sum(axis=-1, keepdims=True)
                               / nn.reshape(shape[:-1] + (1,))), 1e-12)
    return c / sigma, sigma


def difference_system(problem, values, inside, h):
    """(sel, residuals (a, P), Jacobian (a, 6, P)) by differences of probe slices, or None.

    The pixels used are those inside the volume in all of a hypothesis' probes;
    outside them every term is zero, so the sums equal those over the pixels kept.
    """
    kept = _kept(problem, inside.all(axis=1))
    if kept is None:
        return None
    sel, w, nn = kept
    s = values[sel].astype(np.float64) * w[:, None]
    t = problem.target.astype(np.float64)[None] * w
    if problem.similarity == "ncc":  # standardised over each hypothesis' own pixels
        s, t = _standardise(s, w, nn)[0], _standardise(t, w, nn)[0]
    r = s[:, 0] - t  # (A, P), zero outside the pixels kept
    if s.shape[1] == 13:  # central differences
        jac = (s[:, 1::2] - s[:, 2::2]) / (2.0 * h[None, :, None])  # (A, 6, P)
    else:
        jac = (s[:, 1:] - s[:, :1]) / h[None, :, None]
    return sel, r, jac


def analytic_system(problem, values, dv, inside):
    """:func:`difference_system` from the values (A, P) and their derivatives ``dv`` (A, 6, P).

    The pixels used are those inside the volume at each hypothesis' pose. For
    NCC the residual is the standardised slice, whose derivative is
    ``(dv_c − v̂ ⟨v̂, dv_c⟩ / n) / σ`` with ``dv_c`` the centred derivative.
    """
    kept = _kept(problem, inside)
    if kept is None:
        return None
    sel, w, nn = kept
    s = values[sel].astype(np.float64) * w
    jac = dv[sel] * w[:, None]
    t = problem.target.astype(np.float64)[None] * w
    if problem.similarity == "ncc":
        s, sigma = _standardise(s, w, nn)
        t = _standardise(t, w, nn)[0]
        centred = (jac - jac.sum(axis=2, keepdims=True) / nn[:, None, None]) * w[:, None]
        along = (centred @ s[..., None]) / nn[:, None, None]  # (A, 6, 1)
        jac = (centred - along * s[:, None]) / sigma[:, None]
    return sel, s - t, jac


def _lncc_system(problem, values, inside, h):
    """``(JᵀJ, Jᵀr)`` of one LM iteration on local NCC (None: too few whole patches inside).

    ``values`` and ``inside`` hold the slice at ``para`` and then, per parameter,
    the slices at ``+h`` and ``−h`` (central differences) or at ``+h`` only
    (forward differences); the residual runs over the whole patches, each standardised.
    """
    k = local_ncc.PATCH
    whole = inside.reshape(len(inside), -1, k).all(axis=(0, 2))
    if whole.sum() < max(2, problem.min_overlap * len(whole)):
        return None
    s, _ = local_ncc.standardise_patches(
        values.reshape(len(values), -1, k)[:, whole].astype(np.float64))
    target, t_var = local_ncc.standardise_patches(
        problem.target.reshape(-1, k)[whole].astype(np.float64))
    s = (s * (t_var > 1e-6)[None, :, None]).reshape(len(s), -1)
    target = (target * (t_var > 1e-6)[:, None]).reshape(-1)
    r = s[0] - target
    if len(s) == 13:  # central differences
        jac = (s[1::2] - s[2::2]) / (2.0 * h[:, None])  # (6, P)
    else:
        jac = (s[1:] - s[0]) / h[:, None]
    return jac @ jac.T, jac @ r
