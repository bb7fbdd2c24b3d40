"""One-screen text summary of any file usnav reads (``usnav info FILE``).

Sequences are summarised from their header alone (no pixel is decoded), so
``usnav info`` stays quick on long recordings.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from calib.io.errors import FileFormatError
from calib.io.markups import read_markups
from calib.io.phantom_files import load_phantom
from calib.io.plus_config import _parse_xml, read_plus_calibration_result, read_plus_config
from calib.io.sequence_header import _open_reader, _read_header
from calib.io.transform_files import is_itk_transform_file, read_transform, read_transforms_json
from calib.phantom import PhantomDefinition
from calib.transforms import is_rigid, rotation_error

__all__ = ["describe_file"]

_SEQUENCE_NAMES = (".igs.mha", ".seq.mha", ".igs.nrrd", ".seq.nrrd")
_IMAGE_OR_SEQUENCE = (".mha", ".mhd", ".nrrd", ".nhdr")
_IMAGE_NAMES = (".nii", ".nii.gz", ".dcm", ".hdr", ".img", ".vtk", ".tif", ".tiff", ".png")
_TRANSFORM_NAMES = (".tfm", ".h5", ".hdf5", ".mat", ".txt")
_EXPECTED = (
    "expected a sequence (.igs.mha, .seq.mha, .igs.nrrd, .seq.nrrd), an image "
    "(.nii, .nii.gz, .nrrd, .mha, .mhd, .dcm, or a DICOM folder), a transform "
    "(.tfm, .h5, .mat, .txt, .json), a PLUS configuration or result (.xml), "
    "a phantom (.json, .yaml, .yml) or Slicer markups (.mrk.json)"
)


def _matrix_lines(m: np.ndarray, indent: str = "    ") -> list[str]:
    return [indent + " ".join(f"{v:12.6g}" for v in row) for row in m]


def _rigid_line(m: np.ndarray) -> str:
    if is_rigid(m, tol=1e-4):
        angle = np.degrees(rotation_error(m, np.eye(4)))
        return f"  rigid: rotation {angle:.3f}°, translation {np.linalg.norm(m[:3, 3]):.3f} mm"
    scales = np.linalg.norm(m[:3, :3], axis=0)
    return "  not rigid: column norms " + " ".join(f"{s:.6g}" for s in scales)


def _describe_sequence(path: Path, reader: sitk.ImageFileReader) -> str:
    info = _read_header(path, reader)
    seq = info.sequence
    comps = f", {info.components} components" if info.components > 1 else ""
    cols, rows = info.size
    out = [
        f"{path}: PLUS tracked sequence",
        f"  frames: {info.n_frames} frames of {cols}×{rows} (cols×rows), {info.pixel_type}{comps}",
        f"  spacing: {seq.spacing[0]:g} × {seq.spacing[1]:g}, origin "
        + " ".join(f"{o:g}" for o in seq.origin),
    ]
    ts = seq.timestamps
    if np.isfinite(ts).any():
        t0, t1 = np.nanmin(ts), np.nanmax(ts)
        missing = int(np.isnan(ts).sum())
        note = f", {missing} frames without timestamp" if missing else ""
        out.append(f"  time: {t0:.3f} s to {t1:.3f} s (span {t1 - t0:.3f} s{note})")
    else:
        out.append("  time: no timestamps")
    for key, value in seq.header.items():
        out.append(f"  {key}: {value}")
    if seq.transforms:
        out.append("  transforms (frames OK / total):")
        width = max(len(n) for n in seq.transforms)
        for name in seq.transforms:
            ok = int(seq.valid(name).sum())
            out.append(f"    {name:<{width}}  {ok}/{info.n_frames}")
    else:
        out.append("  transforms: none")
    if seq.frame_fields:
        out.append("  other per-frame fields: " + ", ".join(seq.frame_fields))
    return "\n".join(out)


def _image_lines(path: Path, kind: str, size, spacing, origin, direction, pixel, comps) -> str:
    dim = len(size)
    d = np.array(direction, dtype=np.float64).reshape(dim, dim)
    out = [
        f"{path}: {kind}",
        "  size: " + "×".join(str(s) for s in size),
        "  spacing: " + " × ".join(f"{s:g}" for s in spacing) + " mm",
        "  origin: " + " ".join(f"{o:g}" for o in origin) + " mm (LPS)",
        "  direction: " + " | ".join(" ".join(f"{v:g}" for v in row) for row in d),
        f"  pixel type: {pixel}" + (f", {comps} components" if comps > 1 else ""),
    ]
    return "\n".join(out)


def _describe_image(path: Path, reader: sitk.ImageFileReader) -> str:
    return _image_lines(
        path,
        "image",
        reader.GetSize(),
        reader.GetSpacing(),
        reader.GetOrigin(),
        reader.GetDirection(),
        sitk.GetPixelIDValueAsString(reader.GetPixelID()),
        reader.GetNumberOfComponents(),
    )


def _describe_dicom_folder(path: Path) -> str:
    ids = sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(path))
    if not ids:
        raise FileFormatError(path, f"folder holds no DICOM series ({_EXPECTED})")
    files = sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(path), ids[0])
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(files)
    try:
        image = reader.Execute()
    except RuntimeError:
        raise FileFormatError(path, "DICOM series could not be read") from None
    kind = f"DICOM series {ids[0]} ({len(files)} files" + (
        f"; {len(ids)} series in folder)" if len(ids) > 1 else ")"
    )
    return _image_lines(
        path,
        kind,
        image.GetSize(),
        image.GetSpacing(),
        image.GetOrigin(),
        image.GetDirection(),
        image.GetPixelIDTypeAsString(),
        image.GetNumberOfComponentsPerPixel(),
    )


def _describe_transform(path: Path) -> str:
    m = read_transform(path)
    if is_itk_transform_file(path):
        kind = "ITK transform file (holds b_from_a; shown as usnav's a_from_b, LPS)"
    elif path.suffix.lower() == ".json":
        kind = "transform JSON"
    else:
        kind = "text matrix (a_from_b)"
    return "\n".join([f"{path}: {kind}", *_matrix_lines(m), _rigid_line(m)])


def _describe_transforms_json(path: Path) -> str:
    found = read_transforms_json(path)
    out = [f"{path}: transform JSON, {len(found)} transform(s)"]
    for name, m in found.items():
        out.append(f"  {name}:")
        out += _matrix_lines(m)
        out.append(_rigid_line(m))
    return "\n".join(out)


def _phantom_lines(phantom: PhantomDefinition, indent: str = "  ") -> list[str]:
    kinds = {}
    for p in phantom.patterns:
        kinds[p.kind] = kinds.get(p.kind, 0) + 1
    kind_text = ", ".join(f"{n} {k}" for k, n in kinds.items()) or "none"
    out = [
        f"{indent}phantom {phantom.name!r}: {len(phantom.patterns)} patterns ({kind_text}), "
        f"{len(phantom.wires)} wires, {len(phantom.landmarks)} landmarks"
    ]
    for i, p in enumerate(phantom.patterns):
        out.append(f"{indent}  pattern {i + 1} ({p.kind}):")
        for w in p.wires:
            f = " ".join(f"{v:g}" for v in w.front)
            b = " ".join(f"{v:g}" for v in w.back)
            out.append(f"{indent}    wire {w.name}: front ({f}) back ({b})")
    for lm in phantom.landmarks:
        pos = " ".join(f"{v:g}" for v in lm.position)
        out.append(f"{indent}  landmark {lm.name}: ({pos})")
    return out


def _describe_plus_xml(path: Path) -> str:
    cfg = read_plus_config(path)
    out = [f"{path}: PLUS configuration"]
    if cfg.transforms:
        out.append("  coordinate definitions (PLUS From → To, usnav <to>_from_<from>):")
        for (frm, to), m in cfg.transforms.items():
            err = cfg.transform_info.get((frm, to), {}).get("Error")
            out.append(f"    {frm} → {to}" + (f" (error {err})" if err is not None else ""))
            out += _matrix_lines(m, "      ")
    else:
        out.append("  coordinate definitions: none")
    if cfg.phantom is not None:
        out += _phantom_lines(cfg.phantom)
    else:
        out.append("  phantom: none")
    if cfg.volume_reconstruction:
        items = ", ".join(f"{k}={v}" for k, v in cfg.volume_reconstruction.items())
        out.append(f"  volume reconstruction: {items}")
    if cfg.segmentation:
        out.append(f"  segmentation: {len(cfg.segmentation)} settings")
    return "\n".join(out)


def _describe_calibration_result(path: Path) -> str:
    res = read_plus_calibration_result(path)
    out = [f"{path}: PLUS probe calibration result", "  Image → Probe (probe_from_image):"]
    out += _matrix_lines(res.probe_from_image)
    p = res.pre3d
    if "validation_mean_mm" in p:
        out.append(
            f"  PRE3D validation {p['validation_mean_mm']:.3f} ± "
            f"{p.get('validation_std_mm', float('nan')):.3f} mm, calibration "
            f"{p.get('calibration_mean_mm', float('nan')):.3f} ± "
            f"{p.get('calibration_std_mm', float('nan')):.3f} mm"
        )
    out.append(
        f"  frames: {len(res.calibration_frames)} calibration, "
        f"{len(res.validation_frames)} validation"
    )
    return "\n".join(out)


def _describe_markups(path: Path) -> str:
    points, labels = read_markups(path)
    out = [f"{path}: Slicer markups, {len(points)} points (LPS mm)"]
    for label, p in list(zip(labels, points, strict=True))[:20]:
        out.append(f"  {label}: " + " ".join(f"{v:.3f}" for v in p))
    if len(points) > 20:
        out.append(f"  ... {len(points) - 20} more")
    return "\n".join(out)


def _describe_phantom(path: Path) -> str:
    return "\n".join([f"{path}: phantom definition", *_phantom_lines(load_phantom(path))])


def _json_kind(path: Path) -> str:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FileFormatError(path, f"not valid JSON ({exc})") from None
    if isinstance(doc, dict) and "markups" in doc:
        return "markups"
    if isinstance(doc, dict) and "patterns" in doc:
        return "phantom"
    return "transforms"


def describe_file(path) -> str:
    """A short human-readable summary of ``path`` (sequence, image, transform, XML, phantom).

    Raises :class:`~calib.io.errors.FileFormatError` (a ``ValueError``) for a
    missing file or an unknown file type.
    """
    path = Path(path)
    if not path.exists():
        raise FileFormatError(path, "no such file")
    if path.is_dir():
        return _describe_dicom_folder(path)
    name = path.name.lower()
    if name.endswith(".mrk.json"):
        return _describe_markups(path)
    if name.endswith(_SEQUENCE_NAMES):
        return _describe_sequence(path, _open_reader(path))
    if name.endswith(_IMAGE_OR_SEQUENCE):
        reader = _open_reader(path)
        if any(k.startswith("Seq_Frame") for k in reader.GetMetaDataKeys()):
            return _describe_sequence(path, reader)
        return _describe_image(path, reader)
    if name.endswith(_IMAGE_NAMES):
        return _describe_image(path, _open_reader(path))
    if name.endswith(_TRANSFORM_NAMES):
        return _describe_transform(path)
    if name.endswith(".json"):
        kind = _json_kind(path)
        if kind == "markups":
            return _describe_markups(path)
        if kind == "phantom":
            return _describe_phantom(path)
        return _describe_transforms_json(path)
    if name.endswith(".xml"):
        _, root = _parse_xml(path)
        if root.tag == "ProbeCalibrationResult":
            return _describe_calibration_result(path)
        return _describe_plus_xml(path)
    if name.endswith((".yaml", ".yml")):
        return _describe_phantom(path)
    raise FileFormatError(path, f"unknown file type ({_EXPECTED})")
