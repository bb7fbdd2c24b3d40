"""Bone surface from the compounded mask: marching cubes, smoothing, decimation, files, picture.

Seed 002 §IV renders an isosurface of the segmented slices with marching
cubes (W. E. Lorensen and H. E. Cline, SIGGRAPH 1987). Here scikit-image's
``marching_cubes`` extracts the 0.5 level of the compounded bone-fraction
volume, vertices are mapped through the grid to the reference frame (LPS
mm), pyvista/VTK smooth it (Taubin's λ|μ filter, which does not shrink) and
decimate it, and write it as STL, VTK or PLY by the file name. The picture is
drawn with matplotlib so it needs no OpenGL context.

Scores against a true surface use VTK's ``vtkImplicitPolyDataDistance``
(exact point-to-triangle distance), through pyvista.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calib.io.atomic import atomic_path, full_suffix
from fusion.reconstruction.compounding import VolumeGrid

__all__ = [
    "MESH_SUFFIXES",
    "marching_cubes_mesh",
    "smooth_mesh",
    "decimate_mesh",
    "facing_surface",
    "surface_distances",
    "write_mesh",
    "read_mesh",
    "mesh_picture",
]

MESH_SUFFIXES = (".stl", ".vtk", ".ply", ".vtp")


def _pv():
    import pyvista as pv

    return pv


def marching_cubes_mesh(volume_zyx, grid: VolumeGrid, level: float = 0.5):
    """Triangle mesh (pyvista PolyData) of the ``level`` isosurface, in the grid's reference mm.

    Faces are oriented with normals pointing out of the region above ``level``.
    """
    from skimage.measure import marching_cubes

    pv = _pv()
    vol = np.asarray(volume_zyx, dtype=np.float32)
    if vol.shape != grid.shape:
        raise ValueError(f"volume: shape {vol.shape} is not the grid's {grid.shape}")
    if not (vol.min() < level < vol.max()):
        raise ValueError(f"volume: no {level} isosurface (values span {vol.min():.3g} to "
                         f"{vol.max():.3g}); nothing was segmented")
    # pad so the surface closes at the grid's faces
    padded = np.pad(vol, 1, mode="constant", constant_values=min(0.0, float(vol.min())))
    verts, faces, _, _ = marching_cubes(padded, level=level)
    ijk = verts[:, ::-1] - 1.0                       # (z, y, x) → (i, j, k), undo the pad
    pts = ijk @ grid.reference_from_index()[:3, :3].T + grid.reference_from_index()[:3, 3]
    mesh = pv.PolyData(pts, np.hstack([np.full((len(faces), 1), 3), faces]).ravel())
    return _orient_outward(mesh, padded, grid)


def _orient_outward(mesh, padded, grid: VolumeGrid):
    """Flip all faces if their normals point into the region (skimage's winding + axis swap)."""
    if mesh.n_cells == 0:
        return mesh
    mesh = mesh.compute_normals(cell_normals=True, point_normals=False, auto_orient_normals=False,
                                consistent_normals=False, split_vertices=False)
    normals = np.asarray(mesh.cell_data["Normals"])
    centres = np.asarray(mesh.cell_centers().points)
    # value gradient at the face centres (index space, through the padded array)
    idx = (centres - grid.reference_from_index()[:3, 3]) @ np.linalg.inv(
        grid.reference_from_index()[:3, :3]).T + 1.0
    gz, gy, gx = np.gradient(padded)
    k = np.clip(np.rint(idx).astype(int), 0, np.array(padded.shape[::-1]) - 1)
    grad_ijk = np.stack([gx[k[:, 2], k[:, 1], k[:, 0]], gy[k[:, 2], k[:, 1], k[:, 0]],
                         gz[k[:, 2], k[:, 1], k[:, 0]]], axis=1)
    grad = grad_ijk @ np.linalg.inv(grid.reference_from_index()[:3, :3])
    if float(np.sum(normals * grad)) > 0:             # normals along increasing value: inward
        faces = mesh.faces.reshape(-1, 4)[:, [0, 1, 3, 2]]
        mesh = _pv().PolyData(mesh.points, faces.ravel())
    else:
        mesh = _pv().PolyData(mesh.points, mesh.faces)
    return mesh


def smooth_mesh(mesh, iterations: int = 20, pass_band: float = 0.1):
    """Taubin smoothing (no shrinkage); ``iterations`` 0 returns the mesh unchanged."""
    if iterations <= 0 or mesh.n_points == 0:
        return mesh
    return mesh.smooth_taubin(n_iter=int(iterations), pass_band=float(pass_band))


def decimate_mesh(mesh, reduction: float = 0.0):
    """Remove a fraction ``reduction`` (0 ≤ r < 1) of the triangles, keeping the topology."""
    if not 0.0 <= reduction < 1.0:
        raise ValueError(f"decimate: expected a fraction in [0, 1), got {reduction}")
    if reduction == 0.0 or mesh.n_cells < 10:
        return mesh
    return mesh.decimate_pro(reduction, preserve_topology=True)


def facing_surface(mesh, towards, min_cos: float = 0.3):
    """The part of ``mesh`` whose outward normals point ``towards`` (e.g. the probe: −beam).

    For a bone region rebuilt from ultrasound this is the visible upper
    surface; the walls and floor of the region (made by the image's edges
    and the mask's thickness) are left out.
    """
    d = np.asarray(towards, dtype=np.float64).reshape(3)
    d = d / np.linalg.norm(d)
    if mesh.n_cells == 0:
        return mesh
    m = mesh.compute_normals(cell_normals=True, point_normals=False, auto_orient_normals=False,
                             consistent_normals=False, split_vertices=False)
    keep = np.asarray(m.cell_data["Normals"]) @ d >= min_cos
    return mesh.extract_cells(np.flatnonzero(keep)).extract_surface(algorithm="dataset_surface")


def surface_distances(points, surface) -> np.ndarray:
    """Unsigned distance (mm) of (N, 3) points (or a mesh's vertices) to a triangle mesh."""
    pv = _pv()
    pts = np.asarray(points.points if hasattr(points, "points") else points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points: expected (N, 3), got {pts.shape}")
    if len(pts) == 0:
        return np.zeros(0)
    cloud = pv.PolyData(pts)
    res = cloud.compute_implicit_distance(surface)
    return np.abs(np.asarray(res.point_data["implicit_distance"]))


def _check_mesh_suffix(path: Path) -> str:
    suffix = full_suffix(path).lower()
    ext = path.suffix.lower()
    if ext not in MESH_SUFFIXES:
        raise ValueError(f"{path}: mesh file must end in {', '.join(MESH_SUFFIXES)} "
                         f"(got {suffix or 'no suffix'})")
    return ext


def write_mesh(path, mesh) -> Path:
    """Write a mesh (LPS mm) as STL, VTK, VTP or PLY by extension; atomically."""
    path = Path(path)
    _check_mesh_suffix(path)
    if mesh.n_points == 0:
        raise ValueError(f"{path}: the mesh is empty, nothing to write")
    with atomic_path(path) as tmp:
        mesh.save(str(tmp), binary=True)
    return path


def read_mesh(path):
    """Read an STL/VTK/VTP/PLY mesh (pyvista)."""
    path = Path(path)
    _check_mesh_suffix(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    return _pv().read(str(path))


def mesh_picture(ax, mesh, color="#d9c9a3", towards=None, max_faces: int = 6000,
                 title: str | None = None) -> None:
    """Draw a shaded triangle mesh on a matplotlib 3D axis (no OpenGL needed).

    ``towards``: the direction the viewer looks from (e.g. the probe, −beam);
    the view is tilted 35° from it so the surface's relief shows.
    """
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    if mesh.n_cells == 0:
        ax.set_title(title or "(empty mesh)")
        return
    m = mesh
    if m.n_cells > max_faces:
        m = m.decimate_pro(1.0 - max_faces / m.n_cells)
    faces = m.faces.reshape(-1, 4)[:, 1:]
    tris = np.asarray(m.points)[faces]
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    view = np.array([0.0, -1.0, 0.0]) if towards is None else np.asarray(towards, float)
    view = view / np.linalg.norm(view)
    light = view + np.array([0.3, 0.0, 0.4])
    light /= np.linalg.norm(light)
    shade = 0.3 + 0.7 * np.clip(n @ light, 0, 1)
    base = np.array(__import__("matplotlib").colors.to_rgb(color))
    coll = Poly3DCollection(tris, facecolors=np.clip(shade[:, None] * base, 0, 1),
                            edgecolors="none")
    ax.add_collection3d(coll)
    lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
        setter(c - half, c + half)
    ax.set_box_aspect((1, 1, 1))
    # matplotlib's camera: elevation above the x–y plane, azimuth about z
    elev = float(np.degrees(np.arcsin(np.clip(view[2], -1, 1)))) + 35.0
    azim = float(np.degrees(np.arctan2(view[1], view[0])))
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    if title:
        ax.set_title(title)
