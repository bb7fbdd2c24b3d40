"""Point sets on vessel surfaces, evenly thinned, in physical millimetres; point-file I/O.

Seed 003 (§IV-B) "evenly extracts" points on the reconstructed vessel
surfaces of the CT and the 3D US before CPD. Here:

- :func:`surface_points`: the vertices of the mask's iso-surface from
  marching cubes (W. E. Lorensen, H. E. Cline, SIGGRAPH 1987,
  doi:10.1145/37402.37422; scikit-image's Lewiner variant) at level 0.5 of
  the lightly smoothed mask, mapped through the image's origin, spacing and
  direction into its physical (LPS) frame;
- :func:`thin_points`: voxel-grid thinning (one point per occupied cell, the
  one nearest the cell's centroid), with the cell size found by bisection so
  that the count reaches the requested one, then a seeded random choice of
  exactly that many. Written here because the libraries at hand offer it
  only on meshes (pyvista's ``clean`` merges by tolerance without a target
  count) and the bisection on the count is a dozen lines.

Point files (:func:`read_points`, :func:`write_points`): whitespace- or
comma-separated ``x y z`` text (``.xyz``, ``.txt``, ``.pts``), CSV with or
without a header (``x, y, z`` columns, else the first three), Slicer markups
(``.mrk.json``) and VTK/PLY/STL/OBJ/VTP meshes or clouds through pyvista.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from calib.io import (
    FileFormatError,
    atomic_path,
    atomic_write,
    read_markups,
    require_file,
    write_markups,
)
from calib.transforms import as_points

__all__ = [
    "surface_points",
    "thin_points",
    "vessel_points",
    "read_points",
    "write_points",
    "POINT_SUFFIXES",
]

TEXT_SUFFIXES = (".xyz", ".txt", ".pts", ".asc")
MESH_SUFFIXES = (".vtk", ".vtp", ".ply", ".stl", ".obj", ".vtu")
POINT_SUFFIXES = (*TEXT_SUFFIXES, ".csv", ".mrk.json", *MESH_SUFFIXES)


def _index_to_physical(image: sitk.Image, index_xyz: np.ndarray) -> np.ndarray:
    direction = np.array(image.GetDirection()).reshape(3, 3)
    spacing = np.array(image.GetSpacing())
    return np.array(image.GetOrigin()) + (index_xyz * spacing) @ direction.T


def surface_points(mask: sitk.Image, smooth_voxels: float = 0.7, name: str = "mask"
                   ) -> np.ndarray:
    """Vertices (N, 3) of the mask's surface in the image's physical frame (mm, LPS).

    The binary mask is smoothed by a Gaussian of ``smooth_voxels`` (0 for
    none) so the surface is not a staircase, then contoured at 0.5 by
    marching cubes.
    """
    from skimage.measure import marching_cubes

    if not isinstance(mask, sitk.Image) or mask.GetDimension() != 3:
        raise ValueError(f"{name}: expected a 3D SimpleITK image")
    arr = sitk.GetArrayViewFromImage(mask) > 0  # (z, y, x)
    if not arr.any():
        raise ValueError(f"{name}: has no foreground voxels (no vessels to take points from)")
    pad = 3
    nz = [np.nonzero(arr.any(axis=axes))[0] for axes in ((1, 2), (0, 2), (0, 1))]
    lo = np.array([n[0] for n in nz])
    hi = np.array([n[-1] for n in nz]) + 1
    crop = np.pad(arr[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].astype(np.float32), pad)
    if smooth_voxels > 0:
        crop = ndimage.gaussian_filter(crop, smooth_voxels)
    if crop.max() <= 0.5:
        raise ValueError(f"{name}: the structures are too small to have a surface "
                         f"(at most {int(arr.sum())} voxels, thinner than one voxel)")
    verts, _, _, _ = marching_cubes(crop, 0.5)
    index_zyx = verts + (lo - pad).astype(np.float64)
    return _index_to_physical(mask, index_zyx[:, ::-1])


def _occupied_cells(points: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    keys = np.floor((points - points.min(axis=0)) / cell).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    return inverse.reshape(-1), counts


def thin_points(points, count: int, seed: int | np.random.Generator = 0,
                name: str = "points") -> np.ndarray:
    """``count`` points spread evenly over ``points`` (voxel-grid thinning), in input order.

    Returns all points (a copy) when there are not more than ``count``. The
    cell size is bisected until the number of occupied cells is at least
    ``count`` and within 5 % of it; each cell keeps the point nearest its
    points' centroid; the surplus is dropped at random (``seed``).
    """
    p = as_points(points, name)
    if len(p) == 0:
        raise ValueError(f"{name}: is empty")
    if not isinstance(count, int | np.integer) or count < 1:
        raise ValueError(f"count: expected a positive integer, got {count!r}")
    if len(p) <= count:
        return p.copy()
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    extent = float(np.max(np.ptp(p, axis=0)))
    if extent == 0:
        return p[rng.choice(len(p), count, replace=False)]
    lo, hi = 0.0, extent  # cells of size hi give one cell; size -> 0 gives every point
    best = None
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        inverse, counts = _occupied_cells(p, mid)
        n = len(counts)
        if n >= count:
            best = (inverse, counts)
            lo = mid
            if n <= 1.05 * count:
                break
        else:
            hi = mid
    if best is None:  # pragma: no cover - the bisection always reaches tiny cells
        best = _occupied_cells(p, lo)
    inverse, counts = best
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, p)
    centroid = sums / counts[:, None]
    d2 = np.sum((p - centroid[inverse]) ** 2, axis=1)
    order = np.lexsort((d2, inverse))  # by cell, nearest first
    first = np.ones(len(order), bool)
    first[1:] = inverse[order][1:] != inverse[order][:-1]
    keep = order[first]
    if len(keep) > count:
        keep = rng.choice(keep, count, replace=False)
    return p[np.sort(keep)]


def vessel_points(mask: sitk.Image, count: int = 5000, seed: int | np.random.Generator = 0,
                  name: str = "vessel mask") -> np.ndarray:
    """Evenly spread points (``count`` or all there are) on a vessel mask's surface, in mm."""
    return thin_points(surface_points(mask, name=name), count, seed, name)


# ---------------------------------------------------------------------------- files


def _suffix(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(".mrk.json"):
        return ".mrk.json"
    return path.suffix.lower()


def _checked(path: Path, pts: np.ndarray) -> np.ndarray:
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise FileFormatError(path, f"expected rows of at least 3 coordinates, got shape "
                              f"{pts.shape}")
    pts = pts[:, :3].astype(np.float64)
    if len(pts) == 0:
        raise FileFormatError(path, "holds no points")
    if not np.all(np.isfinite(pts)):
        bad = int(np.nonzero(~np.all(np.isfinite(pts), axis=1))[0][0])
        raise FileFormatError(path, f"point {bad + 1} has a NaN or infinite coordinate")
    return pts


def _read_text(path: Path) -> np.ndarray:
    rows = []
    for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.replace(",", " ").replace(";", " ").split()
        try:
            values = [float(f) for f in fields]
        except ValueError:
            if not rows:  # a header line
                continue
            raise FileFormatError(path, f"line {n}: not numbers: {line[:60]!r}") from None
        if len(values) < 3:
            raise FileFormatError(path, f"line {n}: expected x y z, got {len(values)} values")
        rows.append(values[:3])
    return _checked(path, np.array(rows, dtype=np.float64).reshape(-1, 3))


def _read_csv(path: Path) -> np.ndarray:
    text = path.read_text(encoding="utf-8", errors="replace")
    reader = list(csv.reader(io.StringIO(text)))
    reader = [r for r in reader if r and not r[0].lstrip().startswith("#")]
    if not reader:
        raise FileFormatError(path, "holds no points")
    cols = [0, 1, 2]
    start = 0
    try:
        [float(v) for v in reader[0][:3]]
    except ValueError:
        header = [h.strip().lower() for h in reader[0]]
        if all(k in header for k in ("x", "y", "z")):
            cols = [header.index(k) for k in ("x", "y", "z")]
        start = 1
    rows = []
    for n, r in enumerate(reader[start:], start + 1):
        try:
            rows.append([float(r[c]) for c in cols])
        except (ValueError, IndexError):
            raise FileFormatError(path, f"row {n}: expected numbers in columns {cols}") from None
    return _checked(path, np.array(rows, dtype=np.float64).reshape(-1, 3))


def _read_mesh(path: Path) -> np.ndarray:
    import pyvista as pv

    try:
        mesh = pv.read(str(path))
    except Exception as exc:  # pyvista/VTK raise many types for a bad file
        raise FileFormatError(path, f"cannot read with pyvista ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    pts = np.asarray(getattr(mesh, "points", np.zeros((0, 3))), dtype=np.float64)
    return _checked(path, pts.reshape(-1, 3))


def read_points(path) -> np.ndarray:
    """Read an (N, 3) point set (mm) from a text, CSV, markups or mesh file (see module doc)."""
    path = require_file(path)
    ext = _suffix(path)
    if ext in TEXT_SUFFIXES:
        return _read_text(path)
    if ext == ".csv":
        return _read_csv(path)
    if ext == ".mrk.json":
        pts, _ = read_markups(path)
        return _checked(path, np.asarray(pts, dtype=np.float64).reshape(-1, 3))
    if ext in MESH_SUFFIXES:
        return _read_mesh(path)
    raise FileFormatError(path, f"unknown point file type {ext!r} (expected one of "
                          f"{', '.join(POINT_SUFFIXES)})")


def write_points(path, points) -> None:
    """Write (N, 3) points; the format follows the extension as in :func:`read_points`."""
    path = Path(path)
    pts = as_points(points, "points")
    ext = _suffix(path)
    if ext in TEXT_SUFFIXES or ext == ".csv":
        sep = "," if ext == ".csv" else " "
        with atomic_write(path) as f:
            if ext == ".csv":
                f.write("x,y,z\n")
            for p in pts:
                f.write(sep.join(repr(float(v)) for v in p) + "\n")
    elif ext == ".mrk.json":
        write_markups(path, pts)
    elif ext in MESH_SUFFIXES:
        import pyvista as pv

        with atomic_path(path) as tmp:
            pv.PolyData(pts).save(str(tmp))
    else:
        raise FileFormatError(path, f"unknown point file type {ext!r} (expected one of "
                              f"{', '.join(POINT_SUFFIXES)})")
