"""``usnav bench cpd --protocol partial``: rigid registration of partial-overlap vessel pairs.

Issue 16's protocol (:mod:`fusion.phantoms.vessel_pairs`): for each tree
generator (``abdomen``: the digital abdomen's CT vessels; ``coral``: an
independent random-walk tree) and each US field holding 30, 50 and 70 % of
the CT tree, ``cases`` pairs with 20–40 % of the US branches missing, 5–15 %
clutter, anisotropic noise (0.4, 0.8, 0.4 mm lateral, axial, elevation) and
starts up to 20° / 20 mm from the truth. Methods, all from the same start on
the same points:

- ``partial``: ours, :func:`fusion.cpd.partial.register_partial` (the
  default of ``usnav register points|vessels``), with its confidence;
- ``partial-dense`` (only when named in ``methods``): the same with
  ``engine="dense"``, the torch engine on all the points that it used
  before :mod:`fusion.cpd.sparse`, to time the two in one run;
- ``torch``: ours, plain rigid CPD (:func:`fusion.cpd.rigid_cpd`, w = 0.1,
  at most 200 iterations, tolerance 1e-8), scored by the same confidence
  check (:func:`fusion.cpd.partial.assess`) so that the check is measured on
  failures too;
- the peers of :mod:`fusion.bench.cpd_peers` (pycpd, probreg, Open3D,
  cpd-pytorch), each skipped with a note when it is not installed.

A case succeeds when the rotation error is at most 1° and the mean landmark
TRE at most 1.5 mm; the confidence check should flag the runs that end more
than 3° or 3 mm (mean TRE) from the truth and pass the others.
"""

from __future__ import annotations

import sys
import time

__all__ = ["run_partial_benchmark", "OURS", "OVERLAPS"]

OVERLAPS = (0.3, 0.5, 0.7)
GENERATOR_IDS = {"abdomen": 0, "coral": 1}
OURS = ("partial", "torch")
EXTRA = ("partial-dense",)  # run only when named
SUCCESS_DEG, SUCCESS_MM = 1.0, 1.5
WRONG_DEG, WRONG_MM = 3.0, 3.0  # a run this far from the truth should be flagged


def _say(text: str) -> None:
    print(f"[bench cpd partial] {text}", file=sys.stderr, flush=True)


def _score(pair, m):
    import numpy as np

    from calib import transforms as tf

    rot, trans = tf.pose_error(m, pair.fixed_from_moving)
    tre = np.linalg.norm(tf.apply(m, pair.landmarks_moving) - pair.landmarks_fixed, axis=1)
    return float(np.degrees(rot)), float(trans), float(tre.mean()), float(tre.max())


def _row(generator: str, overlap: float, method: str, scores: list, seconds: list,
         failures: int, flags: list) -> dict:
    import numpy as np

    s = np.array(scores, float).reshape(-1, 4)
    total = len(s) + failures
    row = {"generator": generator, "overlap": f"{overlap:.0%}", "method": method,
           "cases": total}
    if len(s):
        ok = (s[:, 0] <= SUCCESS_DEG) & (s[:, 2] <= SUCCESS_MM)
        row.update({"rotation ° mean": s[:, 0].mean(), "rotation ° max": s[:, 0].max(),
                    "translation mm mean": s[:, 1].mean(), "TRE mm mean": s[:, 2].mean(),
                    "TRE mm max": s[:, 3].max(), "success": f"{ok.sum()}/{total}",
                    "seconds mean": float(np.mean(seconds))})
    if flags:
        row["doubtful"] = f"{sum(flags)}/{len(flags)}"
    if failures:
        row["note"] = f"{failures} failed"
    return row


def _confidence_rows(records: list[dict]) -> list[dict]:
    """Detection rates of the confidence check, by method and generator, then pooled."""
    groups: dict = {}
    for r in records:
        for key in ((r["method"], r["generator"]), (r["method"], "all"), ("all", "all")):
            groups.setdefault(key, []).append(r)
    rows = []
    for (method, generator), rs in groups.items():
        wrong = [r for r in rs if r["wrong"]]
        right = [r for r in rs if not r["wrong"]]
        rows.append({
            "method": method, "generator": generator, "runs": len(rs),
            "wrong runs (> 3° or > 3 mm)": len(wrong),
            "wrong flagged": f"{sum(r['doubtful'] for r in wrong)}/{len(wrong)}",
            "right flagged": f"{sum(r['doubtful'] for r in right)}/{len(right)}",
            "right flagged %": 100.0 * sum(r["doubtful"] for r in right) / max(len(right), 1),
            "wrong flagged %": (100.0 * sum(r["doubtful"] for r in wrong) / len(wrong)
                                if wrong else None)})
    return rows


def run_partial_benchmark(cases: int = 20, seed: int = 0, threads: int | None = None,
                          generators=("abdomen", "coral"), overlaps=OVERLAPS,
                          methods=None, peer_cases: int | None = None, first_case: int = 0
                          ) -> tuple[list[dict], dict, list[dict]]:
    """Rows (generator × overlap × method), the settings, and the confidence rows.

    ``methods``: default ours (:data:`OURS`) and every peer of
    :data:`fusion.bench.cpd_peers.PEERS`. ``peer_cases``: the peers run on
    the first this many cases of each row only (pycpd takes a minute a case
    on a CPU); default all. ``first_case``: run cases ``first_case`` to
    ``first_case + cases - 1`` (each case draws from its own seed, so a run
    can be split).
    """
    import numpy as np

    from fusion.bench.cpd_peers import PEERS, peer_missing, run_peer
    from fusion.cpd import rigid_cpd
    from fusion.cpd.partial import assess, register_partial
    from fusion.phantoms.vessel_pairs import abdomen_tree, coral_tree, make_vessel_pair

    if not isinstance(cases, int) or cases < 1:
        raise ValueError(f"cases: expected a positive integer, got {cases!r}")
    bad = [g for g in generators if g not in GENERATOR_IDS]
    if bad:
        raise ValueError(f"generators: unknown {bad} (expected {tuple(GENERATOR_IDS)})")
    methods = tuple(OURS + tuple(PEERS)) if methods is None else tuple(methods)
    ours = OURS + EXTRA
    unknown = [m for m in methods if m not in ours and m not in PEERS]
    if unknown:
        raise ValueError(f"methods: unknown {unknown} (expected {ours + tuple(PEERS)})")
    missing = {m: peer_missing(m) for m in methods if m not in ours}
    for m, why in missing.items():
        if why:
            _say(f"skipping {m}: {why}")
    run_methods = [m for m in methods if m in ours or not missing[m]]
    results = {(g, o, m): ([], [], 0, []) for g in generators for o in overlaps
               for m in run_methods}
    start_errors, records = [], []
    for g in generators:
        for i in range(first_case, first_case + cases):
            # One stream per case: runs of some generators or cases draw the same pairs.
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), 16, 2,
                                                                GENERATOR_IDS[g], i]))
            _say(f"{g} tree {i + 1 - first_case}/{cases}")
            tree = abdomen_tree(seed + i + 3) if g == "abdomen" else coral_tree(seed + i)
            for o in overlaps:
                pair = make_vessel_pair(overlap=o, missing=float(rng.uniform(0.2, 0.4)),
                                        clutter=float(rng.uniform(0.05, 0.15)),
                                        seed=seed * 1000 + i, tree=tree)
                start_errors.append(_score(pair, pair.start))
                for m in run_methods:
                    if m not in ours and peer_cases is not None \
                            and i - first_case >= peer_cases:
                        continue
                    scores, seconds, failed, flags = results[(g, o, m)]
                    t = time.perf_counter()
                    conf = None
                    try:
                        if m in ("partial", "partial-dense"):
                            engine = "dense" if m == "partial-dense" else "auto"
                            r = register_partial(pair.fixed, pair.moving, pair.start,
                                                 threads=threads, seed=0, engine=engine)
                            m_out, conf = r.fixed_from_moving, r.confidence
                        elif m == "torch":
                            r = rigid_cpd(pair.fixed, pair.moving, w=0.1, init=pair.start,
                                          max_iterations=200, tolerance=1e-8,
                                          threads=threads, seed=0)
                            m_out = r.fixed_from_moving
                        else:
                            m_out = run_peer(m, pair.fixed, pair.moving, pair.start)
                        seconds.append(time.perf_counter() - t)
                        if m == "torch":
                            conf = assess(pair.fixed, pair.moving, m_out, pair.start,
                                          sigma2=r.sigma2, threads=threads, seed=0).to_dict()
                        score = _score(pair, m_out)
                        scores.append(score)
                    except (ValueError, RuntimeError, np.linalg.LinAlgError):
                        seconds.append(time.perf_counter() - t)
                        failed += 1
                        score = None
                    if conf is not None and score is not None:
                        doubtful = not conf["trustworthy"]
                        flags.append(doubtful)
                        records.append({
                            "method": m, "generator": g, "overlap": o, "case": i,
                            "rotation_deg": score[0], "tre_mm": score[2],
                            "wrong": score[0] > WRONG_DEG or score[2] > WRONG_MM,
                            "doubtful": doubtful, "reasons": conf["reasons"],
                            **{k: conf[k] for k in ("check_spread_deg", "check_spread_mm",
                                                    "moved_deg", "moved_mm",
                                                    "inlier_fraction")}})
                    results[(g, o, m)] = (scores, seconds, failed, flags)
    rows = [_row(g, o, m, *results[(g, o, m)]) for g in generators for o in overlaps
            for m in run_methods if results[(g, o, m)][1]]
    rows += [{"method": m, "note": f"skipped: {why}"} for m, why in missing.items() if why]
    s = np.array(start_errors)
    settings = {
        "protocol": "partial overlap", "cases per row": cases, "seed": seed,
        "first case": first_case,
        "peer cases per row": cases if peer_cases is None else min(cases, peer_cases),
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
        "options": {"partial": "register_partial(init=start): usnav register points' default "
                    "(w = 0.1, sigma starts at 10 mm, floor 0.85 x spacing, at most 300 "
                    "iterations, tolerance 1e-8, 4 check runs; engine auto: sparse on the "
                    "CPU, dense on a GPU)",
                    "partial-dense": "the same with engine='dense' (the torch engine on all "
                    "the points)",
                    "torch": "rigid_cpd(w=0.1, init=start, max_iterations=200, "
                    "tolerance=1e-8): plain CPD", "peers": _peer_options()},
        "success": f"rotation <= {SUCCESS_DEG} degree and mean landmark TRE <= {SUCCESS_MM} mm",
        "wrong": f"rotation > {WRONG_DEG} degrees or mean landmark TRE > {WRONG_MM} mm",
        "landmarks": "up to 10 bifurcations in the field and 3 targets in its core",
        "skipped": {m: why for m, why in missing.items() if why},
        "confidence runs": records,
    }
    return rows, settings, _confidence_rows(records)


def _peer_options() -> dict:
    from fusion.bench.cpd_peers import PEER_OPTIONS

    return dict(PEER_OPTIONS)
