"""Tables and the figure of a puncture simulation (:mod:`planning.sim.puncture`).

The errors per breath hold beside seed 003's Table III, the error split by
stage, and a box plot in the style of seed 003 Fig. 14.
"""

from __future__ import annotations

import math

import numpy as np

from planning.sim.puncture import (
    STAGES,
    TABLE_III,
    TABLE_III_MAX,
    TABLE_III_MEAN,
    PunctureSimulation,
)

__all__ = ["summary_rows", "stage_rows", "puncture_figure"]


def summary_rows(sim: PunctureSimulation) -> list[dict]:
    """One row per breath hold and one for all punctures, beside seed 003's Table III."""
    from fusion.slice_io import succeeded

    rows = []
    groups = [(t, [p for p in sim.punctures if p["breath_hold_s"] == t])
              for t in sim.settings.breath_holds]
    groups.append(("all", sim.punctures))
    for t, ps in groups:
        e = np.array([p["error_mm"] for p in ps])
        rot = np.array([p["slice_rotation_error_rad"] for p in ps])
        tra = np.array([p["slice_translation_error_mm"] for p in ps])
        n_ok = int(np.sum(succeeded(rot, tra)))
        rows.append({
            "breath hold (s)": t if t == "all" else f"{t:g}",
            "deviation": "" if t == "all" else f"{ps[0]['deviation']:.2f}a",
            "liver shift (mm)": "" if t == "all" else ps[0]["liver_shift_mm"],
            "punctures": len(ps),
            "error mean (mm)": float(e.mean()), "error max (mm)": float(e.max()),
            "seed 003 Table III mean (mm)": TABLE_III_MEAN if t == "all" else
            TABLE_III.get(float(t), float("nan")),
            "without the 2D update, mean (mm)": float(np.mean(
                [p["error_without_2d_update_mm"] for p in ps])),
            "2D US–3D US error (rad / mm)": f"{rot.mean():.3f} / {tra.mean():.2f}",
            "2D US–3D US max (rad / mm)": f"{rot.max():.3f} / {tra.max():.2f}",
            "2D US–3D US success": f"{n_ok}/{len(ps)}",
            "s / 2D registration": float(np.mean([p["slice_seconds"] for p in ps])),
        })
    rows[-1]["seed 003 Table III max (mm)"] = TABLE_III_MAX
    return rows


def stage_rows(sim: PunctureSimulation) -> list[dict]:
    """Error at the target with only one stage wrong, over all punctures; and the total."""
    rows = []
    total = np.array([p["error_mm"] for p in sim.punctures])
    for s in STAGES:
        e = np.array([p["stage_errors_mm"][s] for p in sim.punctures])
        rows.append({"stage (only it wrong)": s, "mean (mm)": float(e.mean()),
                     "max (mm)": float(e.max()),
                     "mean square / total's": float(np.mean(e**2) / np.mean(total**2))})
    rss = math.sqrt(sum(np.mean([p["stage_errors_mm"][s] ** 2 for p in sim.punctures])
                        for s in STAGES))
    rows.append({"stage (only it wrong)": "all stages together", "mean (mm)": float(total.mean()),
                 "max (mm)": float(total.max()),
                 "mean square / total's": f"root-sum-square of the stages {rss:.2f} mm"})
    return rows


def puncture_figure(path, sim: PunctureSimulation) -> None:
    """Seed 003 Fig. 14: box plot of puncture errors per breath hold, Table III's means marked."""
    # A Figure of its own, not pyplot: no backend switch, no global state for callers
    # (a notebook keeps showing its figures).
    from matplotlib.figure import Figure

    from calib.io.atomic import atomic_path

    holds = list(sim.settings.breath_holds)
    data = [[p["error_mm"] for p in sim.punctures if p["breath_hold_s"] == t] for t in holds]
    fig = Figure(figsize=(11, 4.2))
    axes = fig.subplots(1, 2)
    ax = axes[0]
    ax.boxplot(data)
    ax.set_xticks(range(1, len(holds) + 1), [f"{t:g}" for t in holds])
    paper = [TABLE_III.get(float(t), np.nan) for t in holds]
    ax.plot(range(1, len(holds) + 1), paper, "r^", label="seed 003 Table III mean")
    ax.plot(range(1, len(holds) + 1), [np.mean(d) for d in data], "ko", label="simulated mean")
    ax.set_xlabel("breath-holding state (s)")
    ax.set_ylabel("puncture error (mm)")
    ax.set_title("puncture error per breath hold")
    ax.legend(loc="upper left", fontsize=8)
    ax = axes[1]
    means = [np.mean([p["stage_errors_mm"][s] for p in sim.punctures]) for s in STAGES]
    ax.barh(range(len(STAGES)), means, color="tab:blue")
    ax.set_yticks(range(len(STAGES)), STAGES, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("mean error at the target with only this stage wrong (mm)")
    ax.set_title("where the error comes from")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
