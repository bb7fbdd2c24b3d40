"""Inputs and outputs of the 2D US–3D US registration: the frame, its fan, the overlay picture.

A 2D US frame is read from an image file or one frame of a PLUS sequence,
with its pixel spacing checked against what the file stores; the overlay
picture puts the frame beside the initial and the registered slice (seed 003
Fig. 9); :func:`succeeded` is seed 003 §V-B's test of a registration.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["SUCCESS", "succeeded", "read_us2d", "read_fan_mask", "read_named_transform",
           "overlay_figure", "image_order"]

_NO_SPACING_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
SUCCESS = {"rotation_rad": 0.05, "translation_mm": 5.0}


def succeeded(rotation_rad, translation_mm) -> np.ndarray:
    """Seed 003 §V-B's success of registrations: within 0.05 rad and 5 mm of the truth."""
    return ((np.asarray(rotation_rad) <= SUCCESS["rotation_rad"])
            & (np.asarray(translation_mm) <= SUCCESS["translation_mm"]))


def _gray(arr: np.ndarray, path: Path) -> np.ndarray:
    """(rows, cols) scalar pixels of a fan mask; a colour mask becomes the mean of its channels."""
    if arr.ndim == 3 and arr.shape[-1] in (3, 4):
        arr = arr[..., :3].astype(np.float64).mean(axis=-1)
    if arr.ndim != 2:
        raise ValueError(f"{path}: expected a 2D image, got pixel array of shape {arr.shape}")
    return arr


def _grey_only(arr: np.ndarray, path) -> np.ndarray:
    """(rows, cols) pixels of a grey-level frame; an RGB or vector frame is refused."""
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim == 3 and arr.shape[-1] <= 4:
        raise ValueError(f"{path}: {arr.shape[-1]} components per pixel (an RGB or vector "
                         "image); convert the frame to greyscale")
    if arr.ndim != 2:
        raise ValueError(f"{path}: expected a 2D image, got pixel array of shape {arr.shape}")
    return arr


def _matrix_text(m: np.ndarray) -> str:
    return "[" + ", ".join("[" + ", ".join(f"{v:.4g}" for v in row) + "]" for row in m) + "]"


def image_order(pixels: np.ndarray, spacing, direction, what) -> tuple[np.ndarray, tuple]:
    """The frame's pixels in its own +x (columns) / +y (rows) order, with positive spacing.

    ``pixels`` is (rows, cols), ``spacing`` (sx, sy) as the file stores it (a
    negative one is a flip), ``direction`` the image's direction matrix (ITK's:
    column k is the physical direction of pixel axis k), 2×2, or 3×3 for a
    single-slice 3D image. The identity is taken as is; an axis flip
    (``diag(±1, ±1)``, or a negative spacing) reverses that axis of the pixel
    array, so that a mirrored file is registered as what it shows; any other
    direction (a rotation, an oblique plane) raises a ``ValueError`` naming
    ``what`` and the matrix.
    """
    sp = np.asarray(spacing, dtype=np.float64).reshape(-1)[:2]
    if sp.size != 2 or not np.all(np.isfinite(sp)) or np.any(sp == 0):
        raise ValueError(f"{what}: pixel spacing {sp.tolist()} must be two finite non-zero "
                         "numbers")
    d = np.asarray(direction, dtype=np.float64)
    n = int(round(np.sqrt(d.size)))
    d = d.reshape(n, n) if n * n == d.size and n in (2, 3) else None
    if d is None:
        raise ValueError(f"{what}: direction matrix of {np.asarray(direction).size} numbers, "
                         "expected 2x2 or 3x3")
    signs = np.sign(np.diag(d)[:2]) * np.sign(sp)
    axis_flip = np.diag(np.sign(np.diag(d)))
    if (not np.all(np.isfinite(d)) or np.any(np.diag(d) == 0)
            or not np.allclose(d, axis_flip, rtol=0.0, atol=1e-6)):
        raise ValueError(f"{what}: direction {_matrix_text(d)} is neither the identity nor an "
                         "axis flip; only frames with x along the columns and y along the "
                         "rows (possibly mirrored) are accepted: resample it to such a grid")
    out = np.asarray(pixels)
    if signs[0] < 0:
        out = out[:, ::-1]
    if signs[1] < 0:
        out = out[::-1, :]
    return np.ascontiguousarray(out), (float(abs(sp[0])), float(abs(sp[1])))


def read_us2d(path, frame: int | None = None, spacing=None):
    """Pixels (rows, cols) and spacing (sx, sy) mm of a 2D US image or frame K of a sequence.

    MHA/NRRD/NIfTI images carry their spacing; ``spacing`` must then agree
    with it. PNG/JPEG/BMP/TIFF carry none, so ``spacing`` is required. A PLUS
    sequence stores ``1 1`` (its mm scale lives in the Image→Probe
    calibration), so for a frame ``spacing`` is required unless the file
    holds a real one, and must agree with a real one. A mirrored image (an
    axis-flip direction or a negative spacing) comes back flipped into its
    +x/+y order (:func:`image_order`); a rotated direction and an RGB or
    vector image are refused.
    """
    import SimpleITK as sitk

    from calib.io import FileFormatError, read_sequence

    p = Path(path)
    if not p.is_file():
        raise FileFormatError(p, "no such 2D US file")
    given = None if spacing is None else np.asarray(spacing, dtype=np.float64)
    if frame is not None:
        seq = read_sequence(p)
        if not (0 <= frame < seq.n_frames):
            raise ValueError(f"--frame: {frame} is outside the sequence's {seq.n_frames} frames")
        own = np.asarray(seq.spacing, dtype=np.float64)
        placeholder = np.allclose(own, 1.0)
        if given is None:
            if placeholder:
                raise ValueError(f"{p}: the sequence stores pixel spacing 1 1 (PLUS's "
                                 "placeholder); give the mm per pixel with --spacing")
            given = own
        elif not placeholder and not np.allclose(given, own, rtol=1e-6):
            raise ValueError(f"--spacing {given.tolist()} does not match the spacing "
                             f"{own.tolist()} stored in {p} (mismatched spacing)")
        return _grey_only(np.asarray(seq.frames[frame]), p), (float(given[0]), float(given[1]))
    try:
        image = sitk.ReadImage(str(p))
    except RuntimeError as exc:
        raise FileFormatError(p, f"cannot read the 2D US image ({str(exc).splitlines()[0]})"
                              ) from None
    comps = image.GetNumberOfComponentsPerPixel()
    if comps != 1:
        raise ValueError(f"{p}: {comps} components per pixel (an RGB or vector image); "
                         "convert the frame to greyscale")
    if image.GetDimension() == 3 and image.GetSize()[2] != 1:
        raise ValueError(f"{p}: holds {image.GetSize()[2]} frames; pick one with --frame K")
    if image.GetDimension() not in (2, 3):
        raise ValueError(f"{p}: a {image.GetDimension()}D image, expected one 2D frame")
    arr = sitk.GetArrayFromImage(image)
    if arr.ndim == image.GetDimension() + 1:  # a one-component vector image
        arr = arr[..., 0]
    arr, own = image_order(arr[0] if arr.ndim == 3 else arr, image.GetSpacing()[:2],
                           image.GetDirection(), p)
    own = np.asarray(own, dtype=np.float64)
    if p.name.lower().endswith(_NO_SPACING_SUFFIXES):
        if given is None:
            raise ValueError(f"{p}: this format stores no pixel spacing; give it with --spacing")
    elif given is None:
        given = own
    elif not np.allclose(given, own, rtol=1e-6):
        raise ValueError(f"--spacing {given.tolist()} does not match the spacing {own.tolist()} "
                         f"stored in {p} (mismatched spacing)")
    return arr, (float(given[0]), float(given[1]))


def read_fan_mask(path, shape) -> np.ndarray:
    """The fan mask (non-zero inside) of a 2D image of ``shape`` (rows, cols) from an image file."""
    import SimpleITK as sitk

    from calib.io import FileFormatError

    p = Path(path)
    if not p.is_file():
        raise FileFormatError(p, "no such fan mask file")
    try:
        image = sitk.ReadImage(str(p))
    except RuntimeError as exc:
        raise FileFormatError(p, f"cannot read the fan mask ({str(exc).splitlines()[0]})"
                              ) from None
    arr = sitk.GetArrayFromImage(image)
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    arr = _gray(arr, p)
    # The same axis flips as read_us2d, so a mask stored like its mirrored frame stays on it.
    arr, _ = image_order(arr, image.GetSpacing()[:2], image.GetDirection(), p)
    if arr.shape != tuple(shape):
        raise ValueError(f"--fan-mask: {arr.shape[1]}×{arr.shape[0]} pixels, the 2D image is "
                         f"{shape[1]}×{shape[0]}")
    return arr != 0


def read_named_transform(path: str, name: str) -> np.ndarray:
    """One 4×4 from any transform file; a JSON holding several must have ``name``."""
    from calib.io import FileFormatError, read_transform, read_transforms_json

    p = Path(path)
    if p.suffix.lower() == ".json" and p.is_file():
        found = read_transforms_json(p)
        if name in found:
            return found[name]
        if len(found) == 1:
            return next(iter(found.values()))
        raise FileFormatError(p, f"holds {', '.join(found)}; none is named {name!r}")
    return read_transform(p)


def overlay_figure(path, pixels, fan, before, after) -> None:
    """PNG: the 2D image beside the initial and the registered slice (seed 003 Fig. 9)."""
    # A Figure of its own, not pyplot: no backend switch, no global state for callers
    # (a notebook keeps showing its figures).
    from matplotlib.figure import Figure

    from calib.io import atomic_path

    fig = Figure(figsize=(12, 4), dpi=100)
    axes = fig.subplots(1, 3)
    vmax = float(np.percentile(pixels[fan], 99.5)) if fan.any() else 255.0
    for ax, (title, img) in zip(axes, (("2D US", np.where(fan, pixels, 0)),
                                       ("slice at the initial pose", before),
                                       ("slice at the registered pose", after)), strict=True):
        ax.imshow(img, cmap="gray", vmin=0.0, vmax=vmax)
        ax.set_title(title)
        ax.axis("off")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
