"""pycpd's rigid CPD behind the interface of :func:`fusion.cpd.rigid_cpd` (the reference).

``method="pycpd"`` runs ``pycpd.RigidRegistration`` (an optional dependency,
imported only when it is asked for). pycpd has no fixed-scale mode, so for
``scale=False`` its scale update is disabled and its σ² formula replaced by
the exact one (its own then diverges on the vessel points: it goes
negative), which makes it the same EM as ours (:mod:`fusion.cpd.engine`).
"""

from __future__ import annotations

import numpy as np

from calib import transforms as tf
from fusion.cpd.engine import CPDProgress

__all__: list[str] = []


def _run_pycpd(fixed, moving, init, scale, w, sigma2, max_iterations, tolerance, callback,
               exact_variance: bool = True, sigma2_floor: float = 0.0):
    """pycpd.RigidRegistration from ``init``; returns (fixed_from_moving, s, σ², iterations, ok).

    pycpd always estimates the scale. For ``scale=False`` its scale update is
    disabled (s = 1, translation recomputed); its σ² formula ``(xPx − s·tr(AR))
    / (Np·D)`` is then no longer the maximiser and can go negative, so with
    ``exact_variance`` the exact ``(xPx − 2·tr(AR) + YPY) / (Np·D)`` replaces
    it, making pycpd compute the same EM as ours. ``exact_variance=False``
    keeps pycpd's formula (to show the difference). σ² is held above
    ``sigma2_floor`` as in ours.
    """
    from pycpd import RigidRegistration

    class _Reference(RigidRegistration):
        def update_transform(self):
            super().update_transform()
            if not scale:
                self.s = 1.0
                mu_x = np.sum(np.dot(self.P, self.X), axis=0) / self.Np
                mu_y = np.sum(np.dot(np.transpose(self.P), self.Y), axis=0) / self.Np
                self.t = np.transpose(mu_x) - np.dot(np.transpose(self.R), np.transpose(mu_y))

        def update_variance(self):
            if scale or not exact_variance:
                super().update_variance()
            else:
                qprev = self.q
                tr_ar = np.trace(np.dot(self.A, self.R))
                x_px = np.dot(np.transpose(self.Pt1), np.sum(self.X_hat * self.X_hat, axis=1))
                self.q = (x_px - 2 * tr_ar + self.YPY) / (2 * self.sigma2) + \
                    self.D * self.Np / 2 * np.log(self.sigma2)
                self.diff = np.abs(self.q - qprev)
                self.sigma2 = (x_px - 2 * tr_ar + self.YPY) / (self.Np * self.D)
                if self.sigma2 <= 0:
                    self.sigma2 = self.tolerance / 10
            self.sigma2 = max(self.sigma2, sigma2_floor)

    y0 = tf.apply(init, moving)  # pycpd starts from the identity on pre-mapped points
    reg = _Reference(X=np.ascontiguousarray(fixed), Y=np.ascontiguousarray(y0), sigma2=sigma2,
                     w=w, max_iterations=int(max_iterations), tolerance=float(tolerance))

    def hook(iteration, error, X, Y):
        if callback is not None:
            callback(CPDProgress("pycpd", int(iteration), float(reg.sigma2), float(error),
                                 float(reg.diff), np.eye(4)))

    with np.errstate(all="ignore"):
        try:
            reg.register(hook)
        except np.linalg.LinAlgError:
            raise ValueError("pycpd: the registration diverged (its variance update went to "
                             "zero and the correspondences became NaN)") from None
    s, r_p, t_p = reg.get_registration_parameters()
    if not (np.all(np.isfinite(r_p)) and np.all(np.isfinite(t_p)) and np.isfinite(s)):
        raise ValueError("pycpd: the registration diverged (non-finite transform)")
    # pycpd maps row vectors: T(y) = s·y·R + t, i.e. rotation Rᵀ in column form.
    refine = tf.make_transform(float(s) * np.asarray(r_p).T, np.asarray(t_p).reshape(-1))
    total = refine @ init
    s_total = float(np.cbrt(np.linalg.det(total[:3, :3])))
    return total, s_total, float(reg.sigma2), int(reg.iteration), bool(reg.diff <= tolerance)
