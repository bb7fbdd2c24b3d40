"""``usnav bench cpd --protocol partial``: today's rigid CPD on partial-overlap vessel pairs.

Issue 16's protocol (:mod:`fusion.phantoms.vessel_pairs`): for each tree
generator (``abdomen``: the digital abdomen's CT vessels; ``coral``: an
independent random-walk tree) and each US field holding 30, 50 and 70 % of
the CT tree, ``cases`` pairs with 20–40 % of the US branches missing, 5–15 %
clutter, anisotropic noise (0.4, 0.8, 0.4 mm lateral, axial, elevation) and
starts up to 20° / 20 mm from the truth. Ours
(:func:`fusion.cpd.rigid_cpd` with ``usnav register points``'s defaults:
w = 0.1, at most 200 iterations, tolerance 1e-8, the given start only) and
pycpd (``method="pycpd"``) from the same start. A case succeeds when the
rotation error is at most 1° and the mean landmark TRE at most 1.5 mm.
"""

from __future__ import annotations

import sys
import time

__all__ = ["run_partial_benchmark"]

OVERLAPS = (0.3, 0.5, 0.7)
SUCCESS_DEG, SUCCESS_MM = 1.0, 1.5


def _say(text: str) -> None:
    print(f"[bench cpd partial] {text}", file=sys.stderr, flush=True)


def _score(pair, m):
    import numpy as np

    from calib import transforms as tf

    rot, trans = tf.pose_error(m, pair.fixed_from_moving)
    tre = np.linalg.norm(tf.apply(m, pair.landmarks_moving) - pair.landmarks_fixed, axis=1)
    return float(np.degrees(rot)), float(trans), float(tre.mean()), float(tre.max())


def _row(generator: str, overlap: float, method: str, scores: list, seconds: list,
         failures: int) -> dict:
    import numpy as np

    s = np.array(scores, float).reshape(-1, 4)
    ok = (s[:, 0] <= SUCCESS_DEG) & (s[:, 2] <= SUCCESS_MM)
    return {"generator": generator, "overlap": f"{overlap:.0%}", "method": method,
            "cases": len(s) + failures, "rotation ° mean": s[:, 0].mean(),
            "rotation ° max": s[:, 0].max(), "translation mm mean": s[:, 1].mean(),
            "TRE mm mean": s[:, 2].mean(), "TRE mm max": s[:, 3].max(),
            "success": f"{ok.sum()}/{len(s) + failures}", "seconds mean": float(np.mean(seconds)),
            **({"note": f"{failures} failed"} if failures else {})}


def run_partial_benchmark(cases: int = 20, seed: int = 0, threads: int | None = None,
                          generators=("abdomen", "coral"), overlaps=OVERLAPS,
                          methods=("torch", "pycpd"), peer_cases: int | None = None
                          ) -> tuple[list[dict], dict]:
    """Rows (generator × overlap × method) and the settings of the partial-overlap protocol.

    ``peer_cases``: pycpd runs on the first this many cases of each row only
    (it takes tens of seconds a case on a CPU); default all.
    """
    import numpy as np

    from fusion.cpd import rigid_cpd
    from fusion.phantoms.vessel_pairs import abdomen_tree, coral_tree, make_vessel_pair

    if not isinstance(cases, int) or cases < 1:
        raise ValueError(f"cases: expected a positive integer, got {cases!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 16, 2]))
    results = {(g, o, m): ([], [], 0) for g in generators for o in overlaps for m in methods}
    start_errors = []
    for g in generators:
        for i in range(cases):
            _say(f"{g} tree {i + 1}/{cases}")
            tree = abdomen_tree(seed + i + 3) if g == "abdomen" else coral_tree(seed + i)
            for o in overlaps:
                pair = make_vessel_pair(overlap=o, missing=float(rng.uniform(0.2, 0.4)),
                                        clutter=float(rng.uniform(0.05, 0.15)),
                                        seed=seed * 1000 + i, tree=tree)
                start_errors.append(_score(pair, pair.start))
                for m in methods:
                    if m == "pycpd" and peer_cases is not None and i >= peer_cases:
                        continue
                    scores, seconds, failed = results[(g, o, m)]
                    t = time.perf_counter()
                    try:
                        r = rigid_cpd(pair.fixed, pair.moving, w=0.1, method=m, init=pair.start,
                                      max_iterations=200, tolerance=1e-8, threads=threads,
                                      seed=0)
                        scores.append(_score(pair, r.fixed_from_moving))
                    except ValueError:
                        failed += 1
                    seconds.append(time.perf_counter() - t)
                    results[(g, o, m)] = (scores, seconds, failed)
    rows = [_row(g, o, m, *results[(g, o, m)]) for g in generators for o in overlaps
            for m in methods if results[(g, o, m)][1]]
    s = np.array(start_errors)
    settings = {
        "protocol": "partial (issue 16)", "cases per row": cases, "seed": seed,
        "pycpd cases per row": cases if peer_cases is None else min(cases, peer_cases),
        "generators": {"abdomen": "digital abdomen CT vessel mask surface points (small size), "
                       "branches from its tree segments",
                       "coral": "random-walk tree of tubes, sampled on the wall (0.6 points/mm²)"},
        "overlap": "fraction of the CT tree's surface points inside the US field (a box)",
        "missing": "uniform 20-40 % of the in-field tree points, removed as whole branches",
        "clutter": "uniform 5-15 % of the moving points, uniform in the field",
        "CT-only": "cava-like tube (radius 10-12 mm) and portal-trunk-like extension of the "
                   "largest root, outside the field",
        "noise_mm": "0.4, 0.8, 0.4 (lateral, axial = beam, elevation)",
        "points": "2,500 fixed (CT), 1,200 moving (US, clutter included)",
        "start": "truth composed with a rotation of 0-20 degrees about the moving centroid and "
                 "a 0-20 mm shift of it",
        "start error": {"rotation ° mean": float(s[:, 0].mean()),
                        "TRE mm mean": float(s[:, 2].mean())},
        "options": "rigid_cpd(w=0.1, init=start, max_iterations=200, tolerance=1e-8): usnav "
                   "register points' defaults with --init",
        "success": f"rotation <= {SUCCESS_DEG} degree and mean landmark TRE <= {SUCCESS_MM} mm",
        "landmarks": "up to 10 bifurcations in the field and 3 targets in its core",
    }
    return rows, settings
