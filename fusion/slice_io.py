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
           "overlay_figure"]

_NO_SPACING_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
SUCCESS = {"rotation_rad": 0.05, "translation_mm": 5.0}


def succeeded(rotation_rad, translation_mm) -> np.ndarray:
    """Seed 003 §V-B's success of registrations: within 0.05 rad and 5 mm of the truth."""
    return ((np.asarray(rotation_rad) <= SUCCESS["rotation_rad"])
            & (np.asarray(translation_mm) <= SUCCESS["translation_mm"]))


def _gray(arr: np.ndarray, path: Path) -> np.ndarray:
    """(rows, cols) scalar pixels; colour frames become the mean of their channels."""
    if arr.ndim == 3 and arr.shape[-1] in (3, 4):
        arr = arr[..., :3].astype(np.float64).mean(axis=-1)
    if arr.ndim != 2:
        raise ValueError(f"{path}: expected a 2D image, got pixel array of shape {arr.shape}")
    return arr


def read_us2d(path, frame: int | None = None, spacing=None):
    """Pixels (rows, cols) and spacing (sx, sy) mm of a 2D US image or frame K of a sequence.

    MHA/NRRD/NIfTI images carry their spacing; ``spacing`` must then agree
    with it. PNG/JPEG/BMP/TIFF carry none, so ``spacing`` is required. A PLUS
    sequence stores ``1 1`` (its mm scale lives in the Image→Probe
    calibration), so for a frame ``spacing`` is required unless the file
    holds a real one, and must agree with a real one.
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
        return _gray(np.asarray(seq.frames[frame]), p), (float(given[0]), float(given[1]))
    try:
        image = sitk.ReadImage(str(p))
    except RuntimeError as exc:
        raise FileFormatError(p, f"cannot read the 2D US image ({str(exc).splitlines()[0]})"
                              ) from None
    if image.GetDimension() == 3:
        if image.GetSize()[2] != 1:
            raise ValueError(f"{p}: holds {image.GetSize()[2]} frames; pick one with --frame K")
        image = image[:, :, 0]
    own = np.asarray(image.GetSpacing(), dtype=np.float64)
    arr = _gray(sitk.GetArrayFromImage(image), p)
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
