"""The 3D US pyramid cached on disk beside its volume (``usnav register slice``).

A prepared pyramid (:func:`fusion.mrf.prepare_volume`) is kept in
``<volume file>.usnav-pyramid-<key>.npz`` in the volume's folder. ``key`` is
the first 16 bytes (32 hex digits) of a SHA-256 hash of the volume's content
(pixel type, size, spacing, origin, direction and every pixel's bytes) and of
the preset's pyramid settings (reduction factors and reduced axes), with a
format version: a changed volume or preset gets another file, and the stale
files of the same volume are removed when the new one is written. The file
holds the coarse levels only (the full-resolution level is the volume
itself), their geometry, and a SHA-256 checksum of both, checked on load. A
missing key, a corrupt or truncated file or a failed checksum is rebuilt
with a one-line warning; a folder that refuses the file is a warning too, and
the pyramid is used uncached. Files are written atomically
(:func:`calib.io.atomic.atomic_write`). SHA-256 rather than BLAKE2b because
CPUs hash it in hardware: 0.06 s instead of 0.14 s for seed 003's 88 MB
volume here, on a command that should start in 1.5 s with its cache.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import SimpleITK as sitk
import torch

from calib.io.atomic import atomic_write
from fusion import slicing
from fusion.mrf import pyramid
from fusion.mrf.registration import pyramid_factors
from fusion.mrf.settings import resolve_settings

__all__ = ["CACHE_VERSION", "pyramid_key", "cache_path", "save_pyramid", "load_pyramid",
           "cached_pyramid"]

CACHE_VERSION = 1
_INFIX = ".usnav-pyramid-"


def _pyramid_settings(preset) -> dict:
    settings = resolve_settings(preset)
    return {"factors": list(pyramid_factors(settings)), "axes": list(settings.volume_axes)}


def pyramid_key(volume: sitk.Image, preset="fast") -> str:
    """32 hex digits naming ``volume``'s content and ``preset``'s pyramid settings."""
    slicing.check_volume(volume)
    meta = {"version": CACHE_VERSION, "pixel": volume.GetPixelIDTypeAsString(),
            "size": list(volume.GetSize()), "spacing": list(volume.GetSpacing()),
            "origin": list(volume.GetOrigin()), "direction": list(volume.GetDirection()),
            "components": volume.GetNumberOfComponentsPerPixel(),
            "pyramid": _pyramid_settings(preset)}
    h = hashlib.sha256(json.dumps(meta, sort_keys=True).encode())
    h.update(np.ascontiguousarray(sitk.GetArrayViewFromImage(volume)).data)
    return h.hexdigest()[:32]


def cache_path(volume_path, key: str) -> Path:
    """``<volume file>.usnav-pyramid-<key>.npz`` beside the volume file."""
    p = Path(volume_path)
    return p.with_name(f"{p.name}{_INFIX}{key}.npz")


def _checksum(meta_text: str, arrays: list[np.ndarray]) -> str:
    h = hashlib.sha256(meta_text.encode())
    for a in arrays:
        h.update(np.ascontiguousarray(a).data)
    return h.hexdigest()[:32]


def save_pyramid(path, levels, key: str) -> None:
    """Write the coarse levels of ``levels`` (a prepared pyramid) to ``path`` atomically."""
    coarse = [lv for lv in levels if lv.key != (1, 0.0)]
    meta = json.dumps({"version": CACHE_VERSION, "key": key,
                       "levels": [{"factor": lv.factor, "smoothing_mm": lv.smoothing_mm,
                                   "size": list(lv.size), "spacing": list(lv.spacing),
                                   "norm_from_us3d": lv.norm_from_us3d.tolist()}
                                  for lv in coarse]}, sort_keys=True)
    arrays = [lv.data[0, 0].cpu().numpy() for lv in coarse]
    with atomic_write(path, "wb") as f:
        np.savez(f, meta=np.array(meta), checksum=np.array(_checksum(meta, arrays)),
                 **{f"level{i}": a for i, a in enumerate(arrays)})


def load_pyramid(path, key: str, full: slicing.VolumeLevel, factors) -> list:
    """The pyramid of ``factors`` from ``path`` and the full level; ValueError if unusable."""
    try:
        with np.load(path, allow_pickle=False) as z:
            meta_text = str(z["meta"])
            checksum = str(z["checksum"])
            meta = json.loads(meta_text)
            arrays = [z[f"level{i}"] for i in range(len(meta["levels"]))]
    except Exception as exc:  # a truncated zip, a missing member, bad JSON: all unusable
        raise ValueError(f"{path}: unreadable pyramid cache ({type(exc).__name__})") from None
    if meta.get("version") != CACHE_VERSION or meta.get("key") != key:
        raise ValueError(f"{path}: pyramid cache of another volume or version")
    if _checksum(meta_text, arrays) != checksum:
        raise ValueError(f"{path}: pyramid cache checksum mismatch")
    by_factor = {1: full}
    for info, a in zip(meta["levels"], arrays, strict=True):
        if a.dtype != np.float32 or list(a.shape[::-1]) != info["size"]:
            raise ValueError(f"{path}: pyramid cache level of the wrong shape")
        by_factor[int(info["factor"])] = slicing.VolumeLevel(
            data=torch.from_numpy(a)[None, None].to(full.device),
            norm_from_us3d=np.asarray(info["norm_from_us3d"], dtype=np.float64),
            size=tuple(info["size"]), spacing=tuple(info["spacing"]),
            factor=int(info["factor"]), smoothing_mm=float(info["smoothing_mm"]))
    if any(f not in by_factor for f in factors):
        raise ValueError(f"{path}: pyramid cache lacks factors {sorted(factors)}")
    return [by_factor[f] for f in factors]


def _remove_stale(volume_path, keep: Path) -> None:
    p = Path(volume_path)
    for old in p.parent.glob(f"{p.name}{_INFIX}*.npz"):
        if old != keep:
            try:
                old.unlink()
            except OSError:
                pass


def cached_pyramid(volume: sitk.Image, volume_path, preset="fast", device="auto",
                   warn=None) -> tuple[list, str]:
    """:func:`fusion.mrf.prepare_volume`'s pyramid, from its cache file beside ``volume_path``.

    Returns ``(levels, how)``, ``how`` being ``"loaded"``, ``"built"`` (and
    written) or ``"built, not cached"``. ``warn`` gets each one-line warning
    (default: ignored).
    """
    warn = warn or (lambda text: None)
    settings = resolve_settings(preset)
    factors = pyramid_factors(settings)
    key = pyramid_key(volume, settings)
    path = cache_path(volume_path, key)
    if path.exists():
        try:
            full = slicing.volume_level(volume, device)
            return load_pyramid(path, key, full, factors), "loaded"
        except ValueError as exc:
            warn(f"warning: {exc}; rebuilding it")
    levels = pyramid.build_pyramid(volume, factors, device, axes=settings.volume_axes)
    try:
        save_pyramid(path, levels, key)
    except (OSError, ValueError) as exc:
        warn(f"warning: cannot write the pyramid cache {path} ({exc}); continuing without it")
        return levels, "built, not cached"
    _remove_stale(volume_path, path)
    return levels, "built"
