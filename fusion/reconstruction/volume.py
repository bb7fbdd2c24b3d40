"""Freehand volume reconstruction of a tracked sequence, as PLUS's volume reconstructor does it.

The per-frame chain ``reference_from_image = reference_from_probe ·
probe_from_image`` (seed 002 eq. 1–2; PLUS's Image→Probe with the pixel
spacing) from a PLUS sequence, and the whole job: chain, PLUS's output grid,
splatting and hole filling (:mod:`~fusion.reconstruction.compounding`).
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk

from fusion.reconstruction.compounding import (
    compound,
    fill_holes,
    grid_from_frames,
    sequence_transforms,
)

__all__ = ["image_to_reference", "reconstruct_volume"]


def image_to_reference(seq, probe_from_image=None, reference: str = "Tracker"
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame ``reference_from_image`` (N, 4, 4) and the mask of frames with a valid pose.

    ``probe_from_image`` (PLUS's Image→Probe, 4×4 with the pixel spacing)
    completes the chain ``reference ← … ← Probe ← Image``; without it the
    sequence must hold an ``ImageTo…`` transform itself.
    """
    if len(seq) == 0:
        raise ValueError("sequence: it has no frames (empty sequence)")
    if probe_from_image is None:
        try:
            m, valid = sequence_transforms(seq, reference, "Image")
        except ValueError as exc:
            raise ValueError(f"{exc}; give the Image→Probe calibration (--image-to-probe)"
                             ) from None
    else:
        p = np.asarray(probe_from_image, dtype=np.float64)
        if p.shape != (4, 4) or not np.all(np.isfinite(p)):
            raise ValueError(f"image-to-probe: expected a finite 4×4 matrix, got shape {p.shape}")
        m, valid = sequence_transforms(seq, reference, "Probe")
        m = m @ p
    if not valid.any():
        raise ValueError(f"sequence: none of its {len(seq)} frames has a valid pose "
                         f"(frames without poses)")
    return m, valid



def reconstruct_volume(seq, probe_from_image, reference: str = "Reference", spacing=0.5,
                       clip=None, interpolation: str = "linear", fill: bool = False,
                       device="auto") -> tuple[sitk.Image, dict]:
    """PLUS-style freehand compounding of a tracked sequence; returns (volume, info).

    Frames whose transforms on the chain are not OK are skipped, as PLUS does.
    The volume has the frames' pixel type (rounded and clipped for integers).
    """
    if seq.frames.ndim != 3:
        raise ValueError(f"sequence: expected greyscale frames, got shape {seq.frames.shape}")
    reference_from_image, valid = image_to_reference(seq, probe_from_image, reference)
    m = reference_from_image[valid]
    frames = seq.frames[valid]
    grid = grid_from_frames(m, seq.image_size, spacing, clip)
    vol, weight = compound(frames, m, grid, interpolation, clip, device=device)
    if fill:
        vol = fill_holes(vol, weight)
    if np.issubdtype(frames.dtype, np.integer):
        info_t = np.iinfo(frames.dtype)
        out = np.clip(np.rint(vol), info_t.min, info_t.max).astype(frames.dtype)
    else:
        out = vol.astype(np.float32)
    info = {"frames": int(len(seq)), "frames_used": int(valid.sum()), "size": grid.size,
            "origin": grid.origin, "spacing": grid.spacing,
            "filled_fraction": float(np.mean(weight > 0))}
    return grid.image(out), info
