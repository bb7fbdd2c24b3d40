"""Femur reconstruction from robot-swept ultrasound slices (seed 002) and freehand compounding.

Seed 002 ("3D femur reconstruction using a robotized ultrasound probe")
denoises each slice (MAP with a TV prior for Rayleigh speckle through a
Sylvester equation), aligns consecutive slices by normalised
cross-correlation (eq. 3), segments the bone with a geometric active contour
(eq. 4–5), places every pixel by the robot's calibration chain (eq. 1–2)
and runs marching cubes. One module per step:

- :mod:`.denoising` — MAP–TV Rayleigh denoiser, baselines, PSNR/SSIM;
- :mod:`.alignment` — NCC slice alignment with bounded drift;
- :mod:`.segmentation` — the eq. 4–5 contour, echo ridge, bone masks, baselines;
- :mod:`.bone_echo` — bone on real B-mode without a start region: imaging field,
  shadow score, dynamic programming across columns, continuity across frames,
  per-frame confidence;
- :mod:`.real_checks` — checks of a surface without a true mesh: mesh against
  each frame's echo ridge, split-half surfaces, per-frame contour picture;
- :mod:`.compounding` — PLUS-style freehand compounding (nearest/linear, mean);
- :mod:`.volume` — a tracked sequence's chain and its compounded volume;
- :mod:`.surface` — marching cubes, smoothing, decimation, mesh files, picture;
- :mod:`.pipeline` — the whole job with per-stage timings;
- :mod:`.batch` — many scans in local processes or on a Dask cluster;

The commands (``usnav reconstruct``) are in :mod:`fusion.cli.reconstruct`,
the benchmark (``usnav bench femur``) in :mod:`fusion.bench.reconstruction`.
"""

from fusion.reconstruction.alignment import align_sweep, ncc_shift
from fusion.reconstruction.bone_echo import EchoSettings, detect_bone, imaging_field
from fusion.reconstruction.compounding import (
    VolumeGrid,
    compound,
    fill_holes,
    grid_from_frames,
    normalized_correlation,
    sequence_transforms,
)
from fusion.reconstruction.denoising import RayleighTVDenoiser, map_tv_rayleigh, multilook
from fusion.reconstruction.pipeline import (
    FemurResult,
    FemurSettings,
    reconstruct_femur,
    surface_errors,
    write_femur_outputs,
)
from fusion.reconstruction.segmentation import ContourSettings, echo_ridge, segment_stack
from fusion.reconstruction.volume import image_to_reference, reconstruct_volume

__all__ = [
    "EchoSettings",
    "detect_bone",
    "imaging_field",
    "align_sweep",
    "ncc_shift",
    "VolumeGrid",
    "compound",
    "fill_holes",
    "grid_from_frames",
    "normalized_correlation",
    "sequence_transforms",
    "RayleighTVDenoiser",
    "map_tv_rayleigh",
    "multilook",
    "FemurResult",
    "FemurSettings",
    "reconstruct_femur",
    "surface_errors",
    "write_femur_outputs",
    "ContourSettings",
    "echo_ridge",
    "segment_stack",
    "image_to_reference",
    "reconstruct_volume",
]
