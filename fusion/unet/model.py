"""The vessel U-Net and its model file: MONAI's ``UNet`` with the metadata that makes it usable.

A model file is ``torch.save`` of a plain dict (read back with
``torch.load(weights_only=True)``, so it runs no code)::

    {"format": "usnav-vessel-unet", "version": 1,
     "meta": {"modality": "ct" | "us", "in_channels", "out_channels", "channels",
              "strides", "num_res_units", "spacing_mm" (x, y, z: the grid it was trained on),
              "intensity_window" (low, high: mapped to 0..1), "patch" (z, y, x voxels),
              "threshold", "training": {...}},
     "state_dict": {...}}

:func:`load_model` turns every problem with such a file into one line
(:class:`calib.io.FileFormatError`); :func:`check_volume` does the same for a
volume that the model cannot take (not 3D, not scalar, too small, not finite).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path

import SimpleITK as sitk
import torch

from calib.io import FileFormatError, atomic_path
from fusion.cpd.engine import select_device  # the same device rules as the CPD
from fusion.vessels import check_scalar_volume

__all__ = ["FORMAT", "FORMAT_VERSION", "MODALITIES", "VesselUNet", "default_meta",
           "build_network", "new_model", "save_model", "load_model", "check_volume",
           "select_device"]

FORMAT = "usnav-vessel-unet"
FORMAT_VERSION = 1
MODALITIES = ("ct", "us")

# Defaults per modality: the grid the network sees (the digital abdomen's "small" voxels)
# and the intensity window mapped to 0..1 (CT: HU around the enhanced vessels; US: 8 bits).
_DEFAULTS = {
    "ct": {"spacing_mm": (1.5, 1.5, 2.0), "intensity_window": (-150.0, 350.0)},
    "us": {"spacing_mm": (0.68, 0.68, 1.32), "intensity_window": (0.0, 255.0)},
}


def default_meta(modality: str, channels=(8, 16, 32, 64), patch=(48, 48, 48),
                 spacing_mm=None, intensity_window=None) -> dict:
    """The metadata of a new model for ``modality`` (``"ct"`` or ``"us"``)."""
    if modality not in MODALITIES:
        raise ValueError(f"modality: expected ct or us, got {modality!r}")
    d = _DEFAULTS[modality]
    channels = tuple(int(c) for c in channels)
    if len(channels) < 2 or min(channels) < 1:
        raise ValueError(f"channels: expected at least two positive widths, got {channels}")
    factor = 2 ** (len(channels) - 1)
    patch = tuple(int(p) for p in patch)
    if len(patch) != 3 or any(p < factor or p % factor for p in patch):
        raise ValueError(f"patch: expected three sizes that are multiples of {factor}, "
                         f"got {patch}")
    return {
        "modality": modality, "in_channels": 1, "out_channels": 1, "channels": list(channels),
        "strides": [2] * (len(channels) - 1), "num_res_units": 1,
        "spacing_mm": [float(s) for s in (spacing_mm or d["spacing_mm"])],
        "intensity_window": [float(v) for v in (intensity_window or d["intensity_window"])],
        "patch": list(patch), "threshold": 0.5, "training": {},
    }


def build_network(meta: dict) -> torch.nn.Module:
    """MONAI's residual 3D ``UNet`` with the widths in ``meta``; one logit channel (vessel)."""
    from monai.networks.nets import UNet

    return UNet(spatial_dims=3, in_channels=int(meta["in_channels"]),
                out_channels=int(meta["out_channels"]), channels=tuple(meta["channels"]),
                strides=tuple(meta["strides"]), num_res_units=int(meta["num_res_units"]))


@dataclass
class VesselUNet:
    """A network and its metadata; :meth:`check_modality` refuses a volume of the other kind."""

    network: torch.nn.Module
    meta: dict
    source: str = "in memory"

    @property
    def modality(self) -> str:
        return self.meta["modality"]

    def check_modality(self, modality: str) -> None:
        if modality not in MODALITIES:
            raise ValueError(f"modality: expected ct or us, got {modality!r}")
        if modality != self.modality:
            raise ValueError(f"{self.source}: a model for {self.modality.upper()} volumes, "
                             f"cannot segment a {modality.upper()} volume")

    def copy(self) -> VesselUNet:
        return VesselUNet(copy.deepcopy(self.network), copy.deepcopy(self.meta), self.source)


def new_model(meta: dict, seed: int = 0) -> VesselUNet:
    """A freshly initialised network (the same weights for the same ``seed``)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        net = build_network(meta)
    return VesselUNet(net, copy.deepcopy(meta))


def save_model(model: VesselUNet, path) -> Path:
    """Write the model file atomically (weights on the CPU, float32)."""
    path = Path(path)
    state = {k: v.detach().to("cpu", copy=True) for k, v in model.network.state_dict().items()}
    doc = {"format": FORMAT, "version": FORMAT_VERSION, "meta": model.meta, "state_dict": state}
    with atomic_path(path) as tmp:
        torch.save(doc, str(tmp))
    return path


_REQUIRED = ("modality", "in_channels", "out_channels", "channels", "strides", "num_res_units",
             "spacing_mm", "intensity_window", "patch", "threshold")


def load_model(path) -> VesselUNet:
    """Read a model file; a FileFormatError (one line) if it is not a usable vessel model."""
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(path, "no such model file" if not path.exists()
                              else "is not a regular file")
    try:
        doc = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception:  # torch raises many kinds (pickle, zip, unsafe object) for a foreign file
        raise FileFormatError(path, "cannot read as a usnav vessel model (not a torch.save "
                              "file of tensors and plain values)") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise FileFormatError(path, f"not a usnav vessel model (no {FORMAT!r} format tag)")
    if doc.get("version") != FORMAT_VERSION:
        raise FileFormatError(path, f"model format version {doc.get('version')!r}; this usnav "
                              f"reads version {FORMAT_VERSION}")
    meta = doc.get("meta")
    missing = [k for k in _REQUIRED if not isinstance(meta, dict) or k not in meta]
    if missing:
        raise FileFormatError(path, f"model metadata lacks {', '.join(missing)}")
    if meta["modality"] not in MODALITIES:
        raise FileFormatError(path, f"unknown modality {meta['modality']!r} (expected ct or us)")
    try:
        net = build_network(meta)
        net.load_state_dict(doc["state_dict"])
    except (KeyError, RuntimeError, TypeError, ValueError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:120]
        raise FileFormatError(path, f"weights do not fit the network in its metadata ({first})"
                              ) from None
    net.eval()
    return VesselUNet(net, meta, str(path))


def check_volume(image, name: str = "volume") -> sitk.Image:
    """The volume as float32 if a vessel model can take it, else a one-line ValueError."""
    if not isinstance(image, sitk.Image):
        raise ValueError(f"{name}: expected a SimpleITK image, got {type(image).__name__}")
    if image.GetDimension() != 3:
        raise ValueError(f"{name}: expected a 3D volume, got a {image.GetDimension()}D image "
                         f"of size {image.GetSize()}")
    if image.GetNumberOfComponentsPerPixel() != 1:
        raise ValueError(f"{name}: expected a scalar volume, got "
                         f"{image.GetNumberOfComponentsPerPixel()} components per voxel")
    return check_scalar_volume(image, name)  # size, float32, finite: as the filter's input
