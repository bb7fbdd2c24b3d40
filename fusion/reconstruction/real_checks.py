"""Checks of a bone surface rebuilt from a real sweep, where no true mesh exists.

Each check would fail if the surface were wrong:

- :func:`ridge_distances` — the mesh cut by each frame's plane against the
  echo ridge of that frame: in every column where the job saw bone, the
  intensity maximum of the smoothed original frame along the beam (within a
  window around the cut, refined by a parabola), and its distance (mm, in
  the image plane) to the cut polyline. A surface off the echo by more than
  the window shows as ridge points stuck at the window's edge, counted too;
- :func:`split_half` — the surfaces rebuilt from the odd and from the even
  frames alone, each one's vertices against the other (mm): a surface made
  of noise or of a per-frame guess does not repeat;
- :func:`contour_picture` — every frame with the detected surface and the
  mesh cut drawn on it, for the eye (``usnav reconstruct femur --contours``).

The plane cut is VTK's (pyvista ``slice``); the distances are point to
segment in the image plane, written here because they are a few lines.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from calib.io.atomic import atomic_path
from fusion.reconstruction.bone_echo import imaging_field
from fusion.reconstruction.surface import surface_distances

__all__ = ["plane_cut", "ridge_distances", "split_half", "subsequence", "contour_picture"]


def plane_cut(mesh, reference_from_image) -> list[np.ndarray]:
    """Segments (K, 2, 2) of ``mesh`` cut by a frame's plane, in that frame's pixels (u, v)."""
    m = np.asarray(reference_from_image, dtype=np.float64)
    normal = np.cross(m[:3, 0], m[:3, 1])
    normal /= np.linalg.norm(normal)
    if mesh.n_cells == 0:
        return np.zeros((0, 2, 2))
    cut = mesh.slice(normal=normal, origin=m[:3, 3])
    if cut.n_points == 0 or cut.n_lines == 0:
        return np.zeros((0, 2, 2))
    pts = np.asarray(cut.points)
    # pixel coordinates: solve p = m[:3, :3] (u, v, w) + t (w ≈ 0 on the plane)
    uvw = np.linalg.solve(m[:3, :3], (pts - m[:3, 3]).T).T
    lines = np.asarray(cut.lines).reshape(-1)
    segs = []
    i = 0
    while i < lines.size:
        k = int(lines[i])
        ids = lines[i + 1:i + 1 + k]
        segs.extend(zip(ids[:-1], ids[1:], strict=True))
        i += k + 1
    segs = np.asarray(segs, dtype=np.int64).reshape(-1, 2)
    return uvw[segs][:, :, :2]


def _cut_row(segs: np.ndarray, u: float) -> float:
    """Top-most row (smallest v) where the cut crosses column ``u``; NaN if it does not."""
    if segs.size == 0:
        return np.nan
    u0, u1 = segs[:, 0, 0], segs[:, 1, 0]
    lo, hi = np.minimum(u0, u1), np.maximum(u0, u1)
    hit = (lo <= u) & (u <= hi) & (hi > lo)
    if not hit.any():
        return np.nan
    s = segs[hit]
    t = (u - s[:, 0, 0]) / (s[:, 1, 0] - s[:, 0, 0])
    return float(np.min(s[:, 0, 1] + t * (s[:, 1, 1] - s[:, 0, 1])))


def _point_segment_mm(p: np.ndarray, segs: np.ndarray, scale: np.ndarray) -> float:
    a = segs[:, 0] * scale
    b = segs[:, 1] * scale
    q = p * scale
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", q - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab),
                                                                1e-12), 0, 1)
    d = a + t[:, None] * ab - q
    return float(np.sqrt(np.einsum("ij,ij->i", d, d)).min())


def ridge_distances(result, frames, smooth_mm: float = 0.25, window_mm: float = 3.0) -> dict:
    """The mesh cut by each frame's plane against that frame's echo ridge (module docstring).

    ``result``: a :class:`~fusion.reconstruction.pipeline.FemurResult` (its
    poses with the alignment's correction, its surface rows and columns);
    ``frames``: the sequence's original frames. Returns the distances (mm)
    of every ridge point, per frame and overall (median, p95, mean), the
    columns checked, and how many ridge points sat on the window's edge.
    """
    frames = np.asarray(frames)
    m_all = result.reference_from_image
    su = float(np.linalg.norm(m_all[0, :3, 0]))
    sv = float(np.linalg.norm(m_all[0, :3, 1]))
    scale = np.array([su, sv])
    win = max(2, int(round(window_mm / sv)))
    dists, per_frame, edge, missing = [], [], 0, 0
    for j, k in enumerate(result.frame_index):
        rows_k = result.surface_rows[j]
        cols = np.rint(result.surface_columns[np.isfinite(rows_k)]).astype(int)
        if cols.size == 0:
            continue
        img = cv2.GaussianBlur(frames[k].astype(np.float32), (0, 0), max(smooth_mm / sv, 0.5))
        segs = plane_cut(result.upper, m_all[j])
        d_k = []
        for u in cols:
            vc = _cut_row(segs, float(u))
            if not np.isfinite(vc):
                missing += 1
                continue
            lo = max(0, int(round(vc)) - win)
            hi = min(img.shape[0], int(round(vc)) + win + 1)
            col = img[lo:hi, u].astype(np.float64)
            i = int(np.argmax(col))
            r = lo + i
            if 0 < i < col.size - 1:
                a, b, c = col[i - 1], col[i], col[i + 1]
                den = a - 2 * b + c
                if den < 0:
                    r += float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
            else:
                edge += 1
            d_k.append(_point_segment_mm(np.array([u, r], float), segs, scale))
        if d_k:
            per_frame.append({"frame": int(k), "median_mm": float(np.median(d_k)),
                              "columns": len(d_k)})
            dists.extend(d_k)
    d = np.asarray(dists)
    if d.size == 0:
        raise ValueError("ridge check: the mesh meets none of the frames' bone columns")
    return {"median_mm": float(np.median(d)), "p95_mm": float(np.percentile(d, 95)),
            "mean_mm": float(d.mean()), "points": int(d.size), "window_edge": int(edge),
            "columns_without_cut": int(missing), "frames": per_frame}


def subsequence(seq, keep):
    """The frames ``keep`` (indices or a bool mask) of a tracked sequence, with their poses."""
    idx = np.arange(len(seq))[keep]
    return replace(seq, frames=seq.frames[idx], timestamps=seq.timestamps[idx],
                   transforms={k: v[idx] for k, v in seq.transforms.items()},
                   statuses={k: v[idx] for k, v in seq.statuses.items()},
                   frame_fields={k: [v[i] for i in idx] for k, v in seq.frame_fields.items()})


def split_half(seq, probe_from_image, reference: str, settings=None) -> dict:
    """Surfaces from the even and the odd frames; each one's vertices to the other (mm)."""
    from fusion.reconstruction.pipeline import reconstruct_femur

    n = len(seq)
    if n < 4:
        raise ValueError(f"split half: need at least 4 frames, got {n}")
    even = reconstruct_femur(subsequence(seq, np.arange(0, n, 2)), probe_from_image, reference,
                             settings)
    odd = reconstruct_femur(subsequence(seq, np.arange(1, n, 2)), probe_from_image, reference,
                            settings)
    a = surface_distances(even.upper, odd.upper)
    b = surface_distances(odd.upper, even.upper)
    both = np.concatenate([a, b])
    return {"even_to_odd_median_mm": float(np.median(a)),
            "odd_to_even_median_mm": float(np.median(b)),
            "median_mm": float(np.median(both)), "p95_mm": float(np.percentile(both, 95)),
            "even_frames_found": int(even.found.sum()), "odd_frames_found": int(odd.found.sum())}


def contour_picture(result, frames, path, columns: int = 7) -> Path:
    """PNG: every frame (its imaging field) with the detected surface (red, wide) and the mesh
    cut by the frame's plane (cyan, thin, on top)."""
    from matplotlib.figure import Figure

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"{path}: the picture is a PNG (.png)")
    frames = np.asarray(frames)
    n = len(result.frame_index)
    cols_n = min(columns, n)
    rows_n = int(np.ceil(n / cols_n))
    u0, v0, u1, v1 = imaging_field(frames[result.frame_index])
    aspect = (v1 - v0 + 1) / (u1 - u0 + 1)
    fig = Figure(figsize=(2.6 * cols_n, 2.6 * aspect * rows_n + 0.3 * rows_n))
    u = result.surface_columns
    for j, k in enumerate(result.frame_index):
        ax = fig.add_subplot(rows_n, cols_n, j + 1)
        ax.imshow(frames[k], cmap="gray", vmin=0, vmax=255)
        found = bool(result.found[j])
        if found:
            ax.plot(u, result.surface_rows[j], "r-", lw=1.6)
        for s in plane_cut(result.upper, result.reference_from_image[j]):
            ax.plot(s[:, 0], s[:, 1], "c-", lw=0.6)
        conf = "" if result.confidence is None else f" c={result.confidence[j]:.2f}"
        ax.set_xlim(u0 - 0.5, u1 + 0.5)
        ax.set_ylim(v1 + 0.5, v0 - 0.5)
        ax.set_title(f"frame {k}{conf}" + ("" if found else " (no bone)"), fontsize=8)
        ax.set_axis_off()
    fig.subplots_adjust(left=0.01, right=0.99, top=0.95, bottom=0.01, wspace=0.05, hspace=0.15)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=60, format="png")
    return path
