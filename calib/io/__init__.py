"""File formats: PLUS sequences and configurations, ITK/Slicer transforms, markups.

Everything in millimetres and LPS; transforms are ``a_from_b`` 4×4 float64
matrices (see :mod:`calib.io.transform_files` for how they map to ITK and
3D Slicer files). Every reader raises :class:`FileFormatError` (a
``ValueError``) with a one-line ``"{path}: problem"`` message, and every
writer writes to a temporary name and renames, so no file is left half-written.
"""

from calib.io.atomic import atomic_path, atomic_write
from calib.io.describe import describe_file
from calib.io.errors import FileFormatError, SequenceFormatError
from calib.io.markups import MARKUPS_SCHEMA, read_markups, write_markups
from calib.io.plus_config import (
    PlusCalibrationFrame,
    PlusCalibrationResult,
    PlusConfig,
    load_image_to_probe,
    read_plus_calibration_result,
    read_plus_config,
)
from calib.io.sequence import (
    SEQUENCE_SUFFIXES,
    TrackedSequence,
    is_sequence_file,
    read_sequence,
    write_sequence,
)
from calib.io.transform_files import (
    is_itk_transform_file,
    lps_to_ras,
    ras_to_lps,
    read_itk_transform,
    read_matrix,
    read_matrix_dir,
    read_transform,
    read_transforms_json,
    slicer_matrix,
    write_itk_transform,
    write_matrix,
    write_transform,
    write_transforms_json,
)

__all__ = [
    "atomic_path",
    "atomic_write",
    "describe_file",
    "FileFormatError",
    "SequenceFormatError",
    "MARKUPS_SCHEMA",
    "read_markups",
    "write_markups",
    "PlusCalibrationFrame",
    "PlusCalibrationResult",
    "PlusConfig",
    "load_image_to_probe",
    "read_plus_calibration_result",
    "read_plus_config",
    "SEQUENCE_SUFFIXES",
    "TrackedSequence",
    "is_sequence_file",
    "read_sequence",
    "write_sequence",
    "is_itk_transform_file",
    "lps_to_ras",
    "ras_to_lps",
    "read_itk_transform",
    "read_matrix",
    "read_matrix_dir",
    "read_transform",
    "read_transforms_json",
    "slicer_matrix",
    "write_itk_transform",
    "write_matrix",
    "write_transform",
    "write_transforms_json",
]
