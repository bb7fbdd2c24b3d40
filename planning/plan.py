"""The preoperative planning script behind ``usnav plan``.

Takes an entry and a target on the CT (LPS millimetres, as SimpleITK reads
the image, or RAS), checks the straight path against the marked structures
(:mod:`planning.path_safety`), and — when a transform chain is given — maps
the plan into the puncture robot's base and computes the needle pose, the
flange pose and the UR pose (:mod:`planning.needle_pose`, seed 003 eq. 8–11).

Whatever the chain, the plan carries the needle in the CT: the unit axis
entry → target, the depth and the eq. 9–11 frame ``ct_from_needle``
(:data:`NEEDLE_FRAME`). Masks are turned into distance maps only around the
path (``reach_mm``, by default the margin + 20 mm): a clearance up to that
distance is exact, a larger one is reported as that distance, "at least".
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk

from calib.frames import FrameGraph
from calib.io.atomic import atomic_path, atomic_write
from calib.io.images import read_image as _read_image
from calib.io.markups import read_markups
from calib.transforms import as_points
from planning.needle_pose import (
    NeedlePose,
    flange_from_needle_pose,
    map_plan,
    needle_pose,
    ur_pose,
    urscript_movel,
)
from planning.path_safety import (
    PathSafety,
    Structure,
    assess_path,
    check_path,
    physical_to_index,
    structure_from_mask,
)

__all__ = ["Plan", "read_image", "plan_from_markups", "make_plan", "plan_to_dict",
           "write_plan_json", "plan_figure", "NEEDLE_FRAME", "REACH_BEYOND_MARGIN_MM"]

RAS_FLIP = np.array([-1.0, -1.0, 1.0])  # RAS ↔ LPS for points
REACH_BEYOND_MARGIN_MM = 20.0
"""Default reach of the distance maps beyond the margin (``make_plan``'s ``reach_mm``)."""
NEEDLE_FRAME = (
    "seed 003 eq. 9-11 (planning.needle_pose.needle_pose) applied in the CT frame (LPS mm): "
    "origin at the entry; +y points from the target back to the entry, so the needle "
    "advances along -y (needle_axis) and the target is at (0, -depth_mm, 0); "
    "x = cross(entry, target) / |cross(entry, target)|, normal to the plane of the CT "
    "origin, entry and target (a fixed fallback when they are collinear); z = cross(x, y)")


@dataclass
class Plan:
    entry: np.ndarray  # CT, LPS mm
    target: np.ndarray
    safety: PathSafety
    margin_mm: float
    robot: NeedlePose | None = None
    pb_from_pf: np.ndarray | None = None

    @property
    def needle(self) -> NeedlePose:
        """The eq. 9–11 needle frame in the CT: ``needle.pb_from_nt`` is ``ct_from_needle``."""
        return needle_pose(self.entry, self.target)

    @property
    def needle_axis(self) -> np.ndarray:
        """Unit vector entry → target in the CT (LPS)."""
        return (self.target - self.entry) / np.linalg.norm(self.target - self.entry)


def read_image(path, what: str = "CT") -> sitk.Image:
    """A 3D image, or a one-line error naming the file (:func:`calib.io.images.read_image`)."""
    return _read_image(path, what, dimension=3)


def plan_from_markups(path) -> tuple[np.ndarray, np.ndarray]:
    """Entry and target from a Slicer point list: labels 'entry'/'target', else points 1 and 2."""
    points, labels = read_markups(path)
    lower = [str(label).strip().lower() for label in labels]
    if "entry" in lower and "target" in lower:
        return points[lower.index("entry")], points[lower.index("target")]
    if len(points) != 2:
        raise ValueError(f"{path}: expected control points labelled 'entry' and 'target', "
                         f"or exactly two points; found {len(points)}")
    return points[0], points[1]


def _check_inside(ct: sitk.Image, point: np.ndarray, name: str) -> None:
    idx = physical_to_index(ct, point)[0]
    size = np.asarray(ct.GetSize())
    if np.any(idx < -0.5) or np.any(idx > size - 0.5):
        raise ValueError(f"{name}: point {np.round(point, 2).tolist()} (LPS mm) lies outside "
                         "the CT")


def make_plan(ct: sitk.Image, entry, target,
              structures: list[tuple[str, sitk.Image] | Structure],
              margin_mm: float = 5.0, chain: FrameGraph | None = None,
              body: sitk.Image | None = None, reach_mm: float | None = None) -> Plan:
    """Assess and (with a chain) map a planned path; raises if it violates the margin.

    Masks get distance maps within ``reach_mm`` of the path (default the margin
    + :data:`REACH_BEYOND_MARGIN_MM`; ``math.inf``: over the whole CT).
    """
    p_e = as_points(entry, "entry")[0]
    p_t = as_points(target, "target")[0]
    _check_inside(ct, p_e, "entry")
    _check_inside(ct, p_t, "target")
    if np.linalg.norm(p_e - p_t) < 1e-3:
        raise ValueError("entry and target: they are the same point")
    if not margin_mm >= 0:
        raise ValueError(f"margin: must be non-negative, got {margin_mm}")
    reach = margin_mm + REACH_BEYOND_MARGIN_MM if reach_mm is None else float(reach_mm)
    if not reach >= margin_mm:
        raise ValueError(f"reach: {reach:g} mm is less than the margin {margin_mm:g} mm")
    # A Structure already carries its distance map: planning many paths builds it once.
    prepared: list[Structure] = [
        item if isinstance(item, Structure)
        else structure_from_mask(item[1], item[0], around=[p_e, p_t], reach_mm=reach)
        for item in structures]
    if prepared:
        safety = check_path(assess_path(p_e, p_t, prepared, body=body), margin_mm)
    else:
        length = float(np.linalg.norm(p_t - p_e))
        safety = PathSafety(p_e, p_t, length, {}, {}, notes=["no structures given"])
    plan = Plan(p_e, p_t, safety, margin_mm)
    if chain is not None:
        plan.robot = map_plan(p_e, p_t, chain)
        if "pf" in chain.frames and "nt" in chain.frames:
            plan.pb_from_pf = flange_from_needle_pose(plan.robot.pb_from_nt, chain.get("pf", "nt"))
    return plan


def plan_to_dict(plan: Plan) -> dict:
    """The JSON document written by ``usnav plan``."""
    needle = plan.needle
    doc = {
        "coordinate_system": "LPS",
        "units": "mm",
        "entry": plan.entry.tolist(),
        "target": plan.target.tolist(),
        "depth_mm": plan.safety.length_mm,
        "needle_axis": plan.needle_axis.tolist(),
        "ct_from_needle": needle.pb_from_nt.tolist(),
        "needle_frame": NEEDLE_FRAME,
        "needle_frame_collinear_fallback": needle.collinear_fallback,
        "margin_mm": plan.margin_mm,
        "clearance_mm": plan.safety.clearance_mm,
        "clearance_limit_mm": plan.safety.clearance_limit_mm,
        "clearance_at_least": plan.safety.at_least,
        "closest_point": {k: v.tolist() for k, v in plan.safety.closest_point.items()},
        "tissue_length_mm": plan.safety.tissue_length_mm,
        "skin_angle_deg": plan.safety.skin_angle_deg,
    }
    if plan.robot is not None:
        doc["robot"] = {
            "entry_pb": plan.robot.entry.tolist(),
            "target_pb": plan.robot.target.tolist(),
            "depth_mm": plan.robot.depth,
            "pb_from_nt": plan.robot.pb_from_nt.tolist(),
            "collinear_fallback": plan.robot.collinear_fallback,
        }
        if plan.pb_from_pf is not None:
            pose = ur_pose(plan.pb_from_pf)
            doc["robot"].update({"pb_from_pf": plan.pb_from_pf.tolist(),
                                 "ur_pose": pose.tolist(), "urscript": urscript_movel(pose)})
    return doc


def write_plan_json(path, plan: Plan) -> None:
    with atomic_write(path) as fh:
        json.dump(plan_to_dict(plan), fh, indent=2)


def plan_figure(path, ct: sitk.Image, plan: Plan, structures: list[tuple[str, sitk.Image]]
                ) -> None:
    """Three orthogonal CT slices through the target with the path and the structures."""
    # A Figure of its own, not pyplot: no backend switch, no global state for callers
    # (a notebook keeps showing its figures).
    from matplotlib.figure import Figure

    arr = sitk.GetArrayViewFromImage(ct)  # z, y, x
    spacing = np.asarray(ct.GetSpacing())
    t_idx = np.clip(np.round(physical_to_index(ct, plan.target)[0]).astype(int), 0,
                    np.asarray(ct.GetSize()) - 1)
    e_idx = physical_to_index(ct, plan.entry)[0]
    t_c = physical_to_index(ct, plan.target)[0]
    views = [("axial", 2, (0, 1)), ("coronal", 1, (0, 2)), ("sagittal", 0, (1, 2))]
    fig = Figure(figsize=(13, 4.6))
    axes = fig.subplots(1, 3)
    colours = ["tab:red", "tab:orange", "tab:purple", "tab:cyan", "tab:olive"]
    for ax, (title, fixed, (h, v)) in zip(axes, views, strict=True):
        sl = [slice(None)] * 3
        sl[2 - fixed] = t_idx[fixed]
        image = np.asarray(arr[tuple(sl)], dtype=np.float32)
        extent = (-0.5, ct.GetSize()[h] - 0.5, ct.GetSize()[v] - 0.5, -0.5)
        ax.imshow(image, cmap="gray", extent=extent, aspect=spacing[v] / spacing[h],
                  vmin=-200, vmax=300)
        for k, (name, mask) in enumerate(structures):
            m = np.asarray(sitk.GetArrayViewFromImage(mask)[tuple(sl)] > 0, dtype=float)
            if m.any():
                ax.contour(m, levels=[0.5], colors=colours[k % len(colours)], linewidths=1)
                ax.plot([], [], color=colours[k % len(colours)], label=name)
        ax.plot([e_idx[h], t_c[h]], [e_idx[v], t_c[v]], "-", color="lime", lw=2, label="path")
        ax.plot(t_c[h], t_c[v], "x", color="yellow", ms=9, mew=2, label="target")
        ax.set_title(f"{title} slice {t_idx[fixed]}")
        ax.set_xticks([])
        ax.set_yticks([])
    name, clearance = (plan.safety.min_clearance if plan.safety.clearance_mm
                       else ("—", float("nan")))
    fig.suptitle(f"depth {plan.safety.length_mm:.1f} mm · closest structure {name} at "
                 f"{clearance:.1f} mm (margin {plan.margin_mm:g} mm)")
    axes[0].legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)


def ras_to_lps_point(point) -> np.ndarray:
    """A point given in RAS, as LPS."""
    return as_points(point)[0] * RAS_FLIP
