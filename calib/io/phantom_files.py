"""Phantom definition files: our JSON and YAML formats, and the phantom of a PLUS configuration.

The formats are described in :mod:`calib.phantom`; :func:`load_phantom`
picks the reader by extension. Writers are atomic.
"""

from __future__ import annotations

import json
from pathlib import Path

from calib.io.atomic import atomic_write
from calib.io.errors import FileFormatError, require_file
from calib.io.plus_config import read_plus_config
from calib.phantom import PhantomDefinition, phantom_from_dict, phantom_to_dict

__all__ = ["load_phantom", "load_phantom_json", "load_phantom_yaml", "save_phantom_json",
           "save_phantom_yaml"]


def _load_with(path, parse, fmt: str, errors: tuple) -> PhantomDefinition:
    path = require_file(path)
    try:
        data = parse(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, *errors) as exc:
        raise FileFormatError(path, f"not valid {fmt}: {exc}") from None
    try:
        return phantom_from_dict(data)
    except ValueError as exc:
        raise FileFormatError(path, str(exc)) from None


def load_phantom_json(path) -> PhantomDefinition:
    """Read a phantom from our JSON format."""
    return _load_with(path, json.loads, "JSON", (json.JSONDecodeError,))


def save_phantom_json(path, phantom: PhantomDefinition) -> None:
    """Write ``phantom`` as JSON (atomically)."""
    text = json.dumps(phantom_to_dict(phantom), indent=2) + "\n"
    with atomic_write(path) as f:
        f.write(text)


def load_phantom_yaml(path) -> PhantomDefinition:
    """Read a phantom from our YAML format (same keys as the JSON one)."""
    import yaml

    return _load_with(path, yaml.safe_load, "YAML", (yaml.YAMLError,))


def save_phantom_yaml(path, phantom: PhantomDefinition) -> None:
    """Write ``phantom`` as YAML (atomically)."""
    import yaml

    text = yaml.safe_dump(phantom_to_dict(phantom), sort_keys=False, default_flow_style=None)
    with atomic_write(path) as f:
        f.write(text)


def load_phantom(path) -> PhantomDefinition:
    """Read a phantom from ``.json``, ``.yaml``/``.yml`` or a PLUS configuration ``.xml``."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".json":
        return load_phantom_json(path)
    if ext in (".yaml", ".yml"):
        return load_phantom_yaml(path)
    if ext == ".xml":
        phantom = read_plus_config(path).phantom
        if phantom is None:
            raise FileFormatError(path, "no <PhantomDefinition> in this PLUS configuration")
        return phantom
    raise FileFormatError(
        path, f"unknown phantom file type {ext or '(none)'!r} (expected .json, .yaml, .yml, .xml)"
    )
