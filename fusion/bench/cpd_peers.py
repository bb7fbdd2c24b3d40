"""Peers of our rigid CPD for ``usnav bench cpd --protocol partial`` (benchmark only).

Each peer registers the same moving points onto the same fixed points from
the same start (the moving points are mapped by the start first, and the
peer's answer is composed with it), with the settings of
:data:`PEER_OPTIONS`. They come from the optional ``bench`` dependency
group (``pip install -e .[bench]``), never from the runtime: a peer that is
not installed, or does not import, is skipped and the table says why
(:func:`peer_missing`).
"""

from __future__ import annotations

import numpy as np

from calib import transforms as tf

__all__ = ["PEERS", "PEER_OPTIONS", "peer_missing", "run_peer"]

W, ITERATIONS = 0.1, 200
ICP_DISTANCE_MM = 10.0  # Open3D ICP's correspondence distance: our start σ

PEER_OPTIONS = {
    "pycpd": f"pycpd.RigidRegistration (scale update off, exact sigma² update: "
             f"fusion.cpd.pycpd_adapter), w = {W}, {ITERATIONS} iterations, tolerance 1e-8",
    "probreg-cpd": f"probreg.cpd.registration_cpd(tf_type_name='rigid', w={W}, "
                   f"maxiter={ITERATIONS}, tol=1e-6)",
    "probreg-filterreg": f"probreg.filterreg.registration_filterreg(w={W}, "
                         f"maxiter={ITERATIONS}, tol=1e-6)",
    "probreg-bcpd": f"probreg.bcpd.registration_bcpd(w={W}, maxiter={ITERATIONS}, tol=1e-6): "
                    "its rigid part (BCPD also deforms)",
    "open3d-icp": f"open3d registration_icp point-to-point, {ICP_DISTANCE_MM:g} mm, "
                  f"{ITERATIONS} iterations",
    "open3d-icp-plane": f"open3d registration_icp point-to-plane (fixed normals from 10 "
                        f"neighbours), {ICP_DISTANCE_MM:g} mm, {ITERATIONS} iterations",
    "cpd-pytorch": f"cpd_pytorch.RigidRegistration(scale=False, w={W}, "
                   f"max_iterations={ITERATIONS}, tolerance=1e-8), CPU, float64",
}
PEERS = tuple(PEER_OPTIONS)
_MODULES = {"pycpd": "pycpd", "probreg-cpd": "probreg", "probreg-filterreg": "probreg",
            "probreg-bcpd": "probreg", "open3d-icp": "open3d", "open3d-icp-plane": "open3d",
            "cpd-pytorch": "cpd_pytorch"}
_import_errors: dict[str, str] = {}


def peer_missing(name: str) -> str:
    """Why peer ``name`` cannot run here ('' when it can)."""
    if name not in PEER_OPTIONS:
        raise ValueError(f"peer: expected one of {PEERS}, got {name!r}")
    module = _MODULES[name]
    if module not in _import_errors:
        try:
            _load(module)
            why = ""
        except ModuleNotFoundError as e:
            why = (f"{module} is not installed (pip install -e .[bench])"
                   if e.name == module else f"{module} does not import: {e}")
        except Exception as e:  # a broken build: say what it was and skip the peer
            why = f"{module} does not import: {type(e).__name__}: {e}"[:200]
        _import_errors[module] = why
    return _import_errors[module]


def _load(module: str) -> None:
    if module == "pycpd":
        import pycpd  # noqa: F401
    elif module == "probreg":
        from probreg import bcpd, cpd, filterreg  # noqa: F401
    elif module == "open3d":
        import open3d  # noqa: F401
    else:
        import cpd_pytorch  # noqa: F401


def _rigid(rot, t, scale=1.0) -> np.ndarray:
    return tf.make_transform(float(scale) * np.asarray(rot, float), np.asarray(t, float))


def _probreg(kind: str, fixed: np.ndarray, moved: np.ndarray) -> np.ndarray:
    from probreg import bcpd, cpd, filterreg

    if kind == "cpd":
        res = cpd.registration_cpd(moved, fixed, tf_type_name="rigid", w=W, maxiter=ITERATIONS,
                                   tol=1e-6)
        p = res.transformation
        return _rigid(p.rot, p.t, p.scale)
    if kind == "filterreg":
        res = filterreg.registration_filterreg(moved, fixed, w=W, maxiter=ITERATIONS, tol=1e-6)
        p = res.transformation
        return _rigid(p.rot, p.t, getattr(p, "scale", 1.0))
    p = bcpd.registration_bcpd(moved, fixed, w=W, maxiter=ITERATIONS, tol=1e-6).rigid_trans
    return _rigid(p.rot, p.t, p.scale)


def _open3d(fixed: np.ndarray, moving: np.ndarray, start: np.ndarray, plane: bool
            ) -> np.ndarray:
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(moving)))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(fixed)))
    if plane:
        dst.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(10))
        how = reg.TransformationEstimationPointToPlane()
    else:
        how = reg.TransformationEstimationPointToPoint()
    res = reg.registration_icp(src, dst, ICP_DISTANCE_MM, start, how,
                               reg.ICPConvergenceCriteria(max_iteration=ITERATIONS))
    return np.asarray(res.transformation, float)


def _cpd_pytorch(fixed: np.ndarray, moved: np.ndarray) -> np.ndarray:
    from cpd_pytorch import RigidRegistration

    reg = RigidRegistration(X=np.ascontiguousarray(fixed), Y=np.ascontiguousarray(moved),
                            scale=False, w=W, max_iterations=ITERATIONS, tolerance=1e-8,
                            device="cpu", dtype="float64")
    reg.register()
    s, r, t = reg.get_registration_parameters()
    # Row vectors as in pycpd: T(y) = s·y·R + t, i.e. rotation Rᵀ in column form.
    return _rigid(np.asarray(r).T, np.asarray(t).reshape(-1), float(np.asarray(s)))


def run_peer(name: str, fixed: np.ndarray, moving: np.ndarray, start: np.ndarray
             ) -> np.ndarray:
    """``fixed_from_moving`` from peer ``name``, started at ``start``."""
    why = peer_missing(name)
    if why:
        raise ValueError(f"peer {name}: {why}")
    moved = tf.apply(start, moving)
    if name == "pycpd":
        from fusion.cpd import rigid_cpd

        return rigid_cpd(fixed, moving, w=W, method="pycpd", init=start,
                         max_iterations=ITERATIONS, tolerance=1e-8).fixed_from_moving
    if name.startswith("probreg-"):
        return _probreg(name.split("-", 1)[1], fixed, moved) @ start
    if name.startswith("open3d-"):
        return _open3d(fixed, moving, start, plane=name.endswith("plane"))
    return _cpd_pytorch(fixed, moved) @ start
