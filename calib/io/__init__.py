"""File formats: PLUS sequences and configurations, ITK/Slicer transforms, markups.

Everything in millimetres and LPS; transforms are ``a_from_b`` 4×4 float64
matrices (see :mod:`calib.io.transform_files` for how they map to ITK and
3D Slicer files). Every reader raises :class:`FileFormatError` (a
``ValueError``) with a one-line ``"{path}: problem"`` message, and every
writer writes to a temporary name and renames, so no file is left half-written.

The names below are loaded on first use (PEP 562): ``from calib.io import
read_sequence`` works as ever, and importing a light module of this package
(:mod:`calib.io.errors`, :mod:`calib.io.atomic`, :mod:`calib.io.numbers`)
does not load SimpleITK, SciPy or the other readers, so ``usnav --help``
starts fast.
"""

_EXPORTS = {
    "atomic": ("atomic_path", "atomic_write", "check_output"),
    "errors": ("FileFormatError", "SequenceFormatError", "about_flag", "require_file"),
    "describe": ("describe_file",),
    "markups": ("MARKUPS_SCHEMA", "read_markups", "write_markups"),
    "plus_config": ("PlusCalibrationFrame", "PlusCalibrationResult", "PlusConfig",
                    "load_image_to_probe", "read_plus_calibration_result", "read_plus_config"),
    "sequence": ("SEQUENCE_SUFFIXES", "TrackedSequence", "is_sequence_file", "read_sequence",
                 "write_sequence"),
    "transform_files": ("is_itk_transform_file", "lps_to_ras", "ras_to_lps",
                        "read_itk_transform", "read_matrix", "read_matrix_dir", "read_transform",
                        "read_transforms_json", "slicer_matrix", "write_itk_transform",
                        "write_matrix", "write_transform", "write_transforms_json"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = list(_MODULE_OF)


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module == "atomic":
        from calib.io import atomic as found
    elif module == "errors":
        from calib.io import errors as found
    elif module == "describe":
        from calib.io import describe as found
    elif module == "markups":
        from calib.io import markups as found
    elif module == "plus_config":
        from calib.io import plus_config as found
    elif module == "sequence":
        from calib.io import sequence as found
    elif module == "transform_files":
        from calib.io import transform_files as found
    else:
        raise AttributeError(f"module 'calib.io' has no attribute {name!r}")
    value = getattr(found, name)
    globals()[name] = value   # found once; later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
