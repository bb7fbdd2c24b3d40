"""Learned vessel segmentation for CT and 3D US: a 3D U-Net (seed 003 §IV-B).

Seed 003 segments the liver vessels with U-Nets: one trained on labelled CT,
and one for ultrasound pre-trained on US-style images simulated from
labelled CT, then fine-tuned on a few real US volumes. This package is the
network and its use, independent of where the training data comes from
(the digital abdomen's sets are built in :mod:`fusion.phantoms.vessel_sets`):

- :mod:`~fusion.unet.model`: MONAI's ``UNet``, the model file (weights plus
  modality, grid and intensity window), its one-line errors;
- :mod:`~fusion.unet.train`: patch-based training and fine-tuning;
- :mod:`~fusion.unet.infer`: sliding-window segmentation and the centreline
  recall metric.

MONAI is used for the network, the loss and the sliding window because they
are the field's standard, tested building blocks.
"""

from fusion.unet.infer import centreline_recall, segment_vessels, vessel_probability
from fusion.unet.model import (
    MODALITIES,
    VesselUNet,
    check_volume,
    default_meta,
    load_model,
    new_model,
    save_model,
    select_device,
)
from fusion.unet.train import TrainingVolume, prepare_volume, train_model

__all__ = [
    "MODALITIES",
    "TrainingVolume",
    "VesselUNet",
    "centreline_recall",
    "check_volume",
    "default_meta",
    "load_model",
    "new_model",
    "prepare_volume",
    "save_model",
    "segment_vessels",
    "select_device",
    "train_model",
    "vessel_probability",
    "bundled_model",
]


def bundled_model(modality: str) -> VesselUNet:
    """The model shipped with usnav for ``modality`` (``fusion/unet/models/vessels_{modality}.pt``).

    Raises a one-line error naming the command that makes it when it is absent.
    """
    from pathlib import Path

    if modality not in MODALITIES:
        raise ValueError(f"modality: expected ct or us, got {modality!r}")
    path = Path(__file__).parent / "models" / f"vessels_{modality}.pt"
    if not path.is_file():
        raise ValueError(f"{path}: no bundled {modality.upper()} vessel model; make one with "
                         f"`usnav train vessels --modality {modality} --out {path}` or pass "
                         "--model")
    return load_model(path)
