"""Rigid Coherent Point Drift in torch: chunked, exact, on the CPU or a GPU; pycpd as reference.

Seed 003 (§IV-B, Fig. 6) aligns the vessel-surface points of the 3D US and
the CT with rigid CPD (Myronenko & Song, IEEE TPAMI 32(12), 2010):

- :mod:`.engine` — the EM engine: chunked and truncated E-step, M-step with
  the exact σ² update, device and thread choice (:class:`CPDProgress`);
- :mod:`.starts` — the start transforms (:func:`initial_starts`);
- :mod:`.pycpd_adapter` — ``pycpd.RigidRegistration`` behind the same
  interface, as the reference (pycpd is imported only when used);
- :mod:`.registration` — :func:`rigid_cpd` (multi-start, coarse to fine,
  :class:`CPDResult`) and :func:`cpd_log_likelihood`;
- :mod:`.partial` — :func:`register_partial` for sets that overlap only
  partly (σ from the start's uncertainty, a floor at the point spacing)
  and :func:`assess`, the confidence of a result;
- :mod:`.sparse` — the EM ``register_partial`` runs on the CPU: dense on
  stratified subsets while σ is large, then CPD's posterior over the k-d
  tree's pairs within 5 σ, SQUAREM once σ settles.
"""

from fusion.cpd.engine import CPDProgress, default_threads, select_device
from fusion.cpd.partial import Confidence, assess, register_partial
from fusion.cpd.registration import CPDResult, cpd_log_likelihood, rigid_cpd
from fusion.cpd.starts import initial_starts

__all__ = [
    "CPDProgress",
    "CPDResult",
    "Confidence",
    "assess",
    "register_partial",
    "rigid_cpd",
    "cpd_log_likelihood",
    "initial_starts",
    "select_device",
    "default_threads",
]
