"""The session folder the registration service runs from, and the function that assembles it.

A session holds what seed 003 (Lei et al., §II-B eq. 1 and §IV) fixes before
the puncture: the 3D US volume taken at the reference breath-hold, its
registration to the CT ``us3d_from_ct`` (vessel CPD), the calibrations
``if_from_us2d`` (probe) and ``pb_from_ib`` (dual arm), where the 3D US sat
in the imaging arm's base at the reference breath-hold (``ib_from_us3d``,
the prior the 2D–3D search starts from, §IV-C), the plan (entry and target
in the CT) and the settings of the registration and of the service.

Layout (all LPS millimetres, transforms ``<to>_from_<from>``)::

    DIR/
      session.json      manifest: format, version, name, created, SHA-256 of each file
      us3d.nrrd         the 3D US volume (physical space as SimpleITK reads it)
      transforms.json   us3d_from_ct, if_from_us2d, pb_from_ib, ib_from_us3d
      plan.mrk.json     entry and target in the CT (a Slicer point list)
      settings.json     registration and service settings (defaults filled in)
      token             the HTTP bearer token (mode 0600)
      fan.nrrd          optional: the ultrasound fan of the live frames (1 inside, 0 outside)
      store.sqlite      written by ``usnav serve``: every request and result

:func:`create_session` writes the folder under a temporary name and renames
it, so a folder that exists is complete; :func:`load_session` checks every
file against the manifest's checksums, so a session edited or damaged after
it was created is refused rather than served.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import secrets
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from calib.io import read_markups, read_transforms_json, write_markups, write_transforms_json
from calib.io.atomic import atomic_path, atomic_write
from calib.transforms import as_points, check_rigid
from fusion.service.consistency import DEFAULT_CONSISTENCY, check_consistency_settings
from fusion.service.igtl_server import parse_networks
from fusion.service.protocol import DEFAULT_MAX_BODY_BYTES, DEFAULT_PORT
from fusion.service.registration import search_settings

__all__ = [
    "SESSION_FORMAT",
    "SESSION_VERSION",
    "TRANSFORM_NAMES",
    "DEFAULT_SETTINGS",
    "Session",
    "create_session",
    "load_session",
    "merge_settings",
    "check_settings",
]

SESSION_FORMAT = "usnav-session"
SESSION_VERSION = 1
TRANSFORM_NAMES = ("us3d_from_ct", "if_from_us2d", "pb_from_ib", "ib_from_us3d")
_FILES = ("us3d.nrrd", "transforms.json", "plan.mrk.json", "settings.json", "token")
_OPTIONAL_FILES = ("fan.nrrd",)

DEFAULT_SETTINGS: dict = {
    # Passed to the 2D US–3D US registration (fusion.mrf): preset, similarity, overrides.
    "registration": {"preset": "fast", "similarity": "ssd", "device": "auto"},
    # The frames the service accepts: [columns, rows] and [sx, sy] mm (x along columns).
    # ignore_zero: leave pixels that are exactly 0 out of the similarity (black outside the fan).
    "image": {"size": None, "spacing": None, "spacing_tolerance": 1e-3, "ignore_zero": False},
    # Pairing an IMAGE with the flange pose TRANSFORM nearest in time.
    # across_connections: pair a frame with poses of other connections too (default: only of
    # its own); clock_step_s: a pose this much older than its source's newest resets that
    # source's poses (its sender's clock stepped back) (fusion.service.pairing).
    "pairing": {"pose_device": "", "image_device": "", "max_dt_s": 0.05, "wait_s": 0.25,
                "across_connections": False, "clock_step_s": 1.0},
    # When a result is "doubtful" instead of "ok" (fusion.service.consistency): the flange
    # moved more than max_pose_step_mm / _deg since the last accepted pose (per pose_step_s,
    # in proportion beyond), or the similarity cost is above max_similarity_ratio × the
    # median of the last similarity_history accepted ones. null turns a rule off.
    "consistency": dict(DEFAULT_CONSISTENCY),
    # coordinates: of the matrices sent ("ras": 3D Slicer's F·M·F, "lps": usnav's own);
    # pose_coordinates: of the flange poses received ("lps": the robot's own numbers, as a
    # robot driver or PLUS sends them and Slicer forwards them; "ras": F·M·F, as sent back).
    # body_timeout_s: a message must arrive whole this long after its first byte;
    # idle_timeout_s: a connection that completes no message and takes no answer for this long
    # is closed (one only listening to the answers, as Slicer beside --plus, stays);
    # allow: client IP addresses or CIDR networks (empty: any); secret: when set, a client's
    # first message must be STRING "usnavAuth" carrying it (3D Slicer cannot: use allow).
    "igtl": {"host": "127.0.0.1", "port": DEFAULT_PORT, "coordinates": "ras",
             "pose_coordinates": "lps",
             "max_body_bytes": DEFAULT_MAX_BODY_BYTES, "max_clients": 16,
             "max_clients_per_address": 4, "body_timeout_s": 5.0, "idle_timeout_s": 30.0,
             "allow": [], "secret": "", "echo_image": True},
    "http": {"enabled": True, "host": "127.0.0.1", "port": 18980,
             "max_request_bytes": 32 * 1024 * 1024},
    "outputs": {"ct": "CTToPunctureBase", "target": "TargetToPunctureBase",
                "entry": "EntryToPunctureBase", "image": "usnavImage",
                "status": "usnavStatus", "error": "usnavError"},
    "store": {"synchronous": "NORMAL"},
}


def merge_settings(base: dict, overrides: dict | None, where: str = "settings") -> dict:
    """``base`` with ``overrides`` applied section by section; unknown keys are errors."""
    out = copy.deepcopy(base)
    for section, values in (overrides or {}).items():
        if section not in out:
            raise ValueError(f"{where}: unknown section {section!r} (expected one of "
                             f"{', '.join(out)})")
        if not isinstance(values, dict):
            raise ValueError(f"{where}: section {section!r} must be an object")
        if section == "registration":  # free-form: the registration checks its own options
            out[section].update(values)
            continue
        for key, value in values.items():
            if key not in out[section]:
                raise ValueError(f"{where}: unknown key {section}.{key} (expected one of "
                                 f"{', '.join(out[section])})")
            out[section][key] = value
    return out


def _positive(value, name: str, integer: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"settings {name}: expected a number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0 or (integer and v != int(v)):
        kind = "a positive integer" if integer else "a positive number"
        raise ValueError(f"settings {name}: expected {kind}, got {value!r}")
    return int(v) if integer else v


def _port(value, name: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= 65535:
        raise ValueError(f"settings {name}: expected a port number 0-65535, got {value!r}")
    return value


def check_settings(settings: dict) -> dict:
    """Validate a complete settings document (as :func:`merge_settings` returns); returns it."""
    img = settings["image"]
    size, spacing = img["size"], img["spacing"]
    if (not isinstance(size, list | tuple) or len(size) != 2
            or not all(isinstance(v, int) and v >= 2 for v in size)):
        raise ValueError(f"settings image.size: expected [columns, rows] (integers >= 2), "
                         f"got {size!r}")
    if not isinstance(spacing, list | tuple) or len(spacing) != 2:
        raise ValueError(f"settings image.spacing: expected [sx, sy] in mm, got {spacing!r}")
    img["size"] = [int(v) for v in size]
    img["spacing"] = [_positive(v, "image.spacing") for v in spacing]
    _positive(img["spacing_tolerance"], "image.spacing_tolerance")
    if not isinstance(img["ignore_zero"], bool):
        raise ValueError(f"settings image.ignore_zero: expected true or false, got "
                         f"{img['ignore_zero']!r}")
    search_settings(settings["registration"])
    pairing = settings["pairing"]
    _positive(pairing["max_dt_s"], "pairing.max_dt_s")
    if float(pairing["wait_s"]) < 0:
        raise ValueError(f"settings pairing.wait_s: expected >= 0, got {pairing['wait_s']!r}")
    if not isinstance(pairing["across_connections"], bool):
        raise ValueError(f"settings pairing.across_connections: expected true or false, got "
                         f"{pairing['across_connections']!r}")
    _positive(pairing["clock_step_s"], "pairing.clock_step_s")
    check_consistency_settings(settings["consistency"])
    igtl = settings["igtl"]
    _port(igtl["port"], "igtl.port")
    for key in ("coordinates", "pose_coordinates"):
        if igtl[key] not in ("ras", "lps"):
            raise ValueError(f"settings igtl.{key}: expected 'ras' (3D Slicer's F·M·F) or "
                             f"'lps' (usnav's own matrices), got {igtl[key]!r}")
    _positive(igtl["max_body_bytes"], "igtl.max_body_bytes", integer=True)
    _positive(igtl["max_clients"], "igtl.max_clients", integer=True)
    _positive(igtl["body_timeout_s"], "igtl.body_timeout_s")
    _positive(igtl["idle_timeout_s"], "igtl.idle_timeout_s")
    _positive(igtl["max_clients_per_address"], "igtl.max_clients_per_address", integer=True)
    parse_networks(igtl["allow"], "igtl.allow")
    secret = igtl["secret"]
    if not isinstance(secret, str) or (secret and len(secret) < 16):
        got = f"{len(secret)} characters" if isinstance(secret, str) else repr(secret)
        raise ValueError(f"settings igtl.secret: expected '' (off) or a string of at least 16 "
                         f"characters, got {got}")  # never echo the secret itself
    http = settings["http"]
    _port(http["port"], "http.port")
    _positive(http["max_request_bytes"], "http.max_request_bytes", integer=True)
    for key, name in settings["outputs"].items():
        if not isinstance(name, str) or not name or len(name.encode()) > 20:
            raise ValueError(f"settings outputs.{key}: expected a device name of 1-20 bytes, "
                             f"got {name!r}")
    if str(settings["store"]["synchronous"]).upper() not in ("OFF", "NORMAL", "FULL", "EXTRA"):
        raise ValueError(f"settings store.synchronous: expected NORMAL, FULL or EXTRA, got "
                         f"{settings['store']['synchronous']!r}")
    return settings


@dataclass
class Session:
    """A loaded session folder (see the module docstring for the layout)."""

    path: Path
    name: str
    volume: sitk.Image
    us3d_from_ct: np.ndarray
    if_from_us2d: np.ndarray
    pb_from_ib: np.ndarray
    ib_from_us3d: np.ndarray
    entry_ct: np.ndarray
    target_ct: np.ndarray
    settings: dict
    token: str
    checksum: str
    fan: np.ndarray | None = None

    @property
    def store_path(self) -> Path:
        return self.path / "store.sqlite"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write_token(path: Path, token: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(token + "\n")


def create_session(out_dir, us3d, us3d_from_ct, if_from_us2d, pb_from_ib, ib_from_us3d,
                   entry_ct, target_ct, image_size, pixel_spacing, settings: dict | None = None,
                   name: str | None = None, token: str | None = None, fan=None) -> Path:
    """Write a session folder; returns its path.

    ``us3d`` is a SimpleITK image or a file SimpleITK reads; the transforms are
    rigid 4×4s; ``entry_ct``/``target_ct`` are LPS points in the CT;
    ``image_size`` is ``(columns, rows)`` and ``pixel_spacing`` ``(sx, sy)``
    mm of the live frames; ``settings`` overrides :data:`DEFAULT_SETTINGS`
    section by section; ``fan`` is an optional (rows, columns) mask of the
    ultrasound fan (True inside). ``out_dir`` must not exist or be empty.
    """
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"{out}: exists and is not an empty folder; choose a new session folder")
    if not out.parent.is_dir():
        raise ValueError(f"{out}: folder {out.parent} does not exist")
    if isinstance(us3d, sitk.Image):
        volume = us3d
    else:
        try:
            volume = sitk.ReadImage(str(us3d))
        except RuntimeError as exc:
            raise ValueError(f"{us3d}: cannot read the 3D US volume ({str(exc).strip()})") from None
    if volume.GetDimension() != 3 or volume.GetNumberOfComponentsPerPixel() != 1:
        raise ValueError(f"us3d: expected a 3D scalar volume, got {volume.GetDimension()}D with "
                         f"{volume.GetNumberOfComponentsPerPixel()} components")
    transforms = {
        "us3d_from_ct": check_rigid(us3d_from_ct, "us3d_from_ct"),
        "if_from_us2d": check_rigid(if_from_us2d, "if_from_us2d"),
        "pb_from_ib": check_rigid(pb_from_ib, "pb_from_ib"),
        "ib_from_us3d": check_rigid(ib_from_us3d, "ib_from_us3d"),
    }
    plan = np.vstack([as_points(entry_ct, "entry_ct"), as_points(target_ct, "target_ct")])
    if plan.shape != (2, 3) or not np.all(np.isfinite(plan)):
        raise ValueError("entry_ct, target_ct: expected one finite 3D point each")
    if np.linalg.norm(plan[1] - plan[0]) < 1e-6:
        raise ValueError("entry_ct, target_ct: entry and target are the same point")
    overrides = copy.deepcopy(settings or {})
    overrides.setdefault("image", {})
    overrides["image"]["size"] = [int(v) for v in image_size]
    overrides["image"]["spacing"] = [float(v) for v in pixel_spacing]
    full = check_settings(merge_settings(DEFAULT_SETTINGS, overrides))
    name = name or out.name
    fan_mask = None
    if fan is not None:
        fan_mask = np.asarray(fan).astype(bool)
        cols, rows = full["image"]["size"]
        if fan_mask.shape != (rows, cols):
            raise ValueError(f"fan: mask of shape {fan_mask.shape}, the frames are "
                             f"{rows} rows × {cols} columns")
        if not fan_mask.any():
            raise ValueError("fan: no pixel is inside the fan")

    tmp = out.parent / f".{out.name}.tmp-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        with atomic_path(tmp / "us3d.nrrd") as p:
            sitk.WriteImage(volume, str(p), True)
        write_transforms_json(tmp / "transforms.json", transforms,
                              {"frames": "LPS mm", "ib_from_us3d": "3D US in the imaging arm "
                               "base at the reference breath-hold (the registration prior)"})
        write_markups(tmp / "plan.mrk.json", plan, ["entry", "target"], name="plan")
        with atomic_write(tmp / "settings.json") as f:
            json.dump(full, f, indent=2)
            f.write("\n")
        _write_token(tmp / "token", token or secrets.token_urlsafe(32))
        files = list(_FILES)
        if fan_mask is not None:
            fan_image = sitk.GetImageFromArray(fan_mask.astype(np.uint8))
            fan_image.SetSpacing(full["image"]["spacing"])
            with atomic_path(tmp / "fan.nrrd") as p:
                sitk.WriteImage(fan_image, str(p), True)
            files.append("fan.nrrd")
        manifest = {
            "format": SESSION_FORMAT, "version": SESSION_VERSION, "name": str(name),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "files": {f: _sha256(tmp / f) for f in files},
        }
        with atomic_write(tmp / "session.json") as f:
            json.dump(manifest, f, indent=2)
            f.write("\n")
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def load_session(path) -> Session:
    """Read and check a session folder written by :func:`create_session`."""
    root = Path(path)
    manifest_path = root / "session.json"
    if not manifest_path.is_file():
        raise ValueError(f"{root}: not a session folder (no session.json); make one with "
                         "`usnav session create`")
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{manifest_path}: not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != SESSION_FORMAT:
        raise ValueError(f"{manifest_path}: not a usnav session manifest")
    if manifest.get("version") != SESSION_VERSION:
        raise ValueError(f"{manifest_path}: session version {manifest.get('version')!r}, this "
                         f"usnav reads version {SESSION_VERSION}")
    files = manifest.get("files")
    if (not isinstance(files, dict) or not set(_FILES) <= set(files)
            or not set(files) <= set(_FILES + _OPTIONAL_FILES)):
        raise ValueError(f"{manifest_path}: 'files' must list {', '.join(_FILES)} (and "
                         f"optionally {', '.join(_OPTIONAL_FILES)})")
    for fname, digest in files.items():
        fpath = root / fname
        if not fpath.is_file():
            raise ValueError(f"{fpath}: missing from the session")
        if _sha256(fpath) != digest:
            raise ValueError(f"{fpath}: changed since the session was created (checksum "
                             "mismatch); create a new session instead of editing it")
    try:
        volume = sitk.ReadImage(str(root / "us3d.nrrd"))
    except RuntimeError as exc:
        raise ValueError(f"{root / 'us3d.nrrd'}: cannot read ({str(exc).strip()})") from None
    found = read_transforms_json(root / "transforms.json")
    missing = [n for n in TRANSFORM_NAMES if n not in found]
    if missing:
        raise ValueError(f"{root / 'transforms.json'}: missing {', '.join(missing)}")
    transforms = {n: check_rigid(found[n], n) for n in TRANSFORM_NAMES}
    points, labels = read_markups(root / "plan.mrk.json")
    where = dict(zip(labels, points, strict=True))
    if "entry" not in where or "target" not in where:
        raise ValueError(f"{root / 'plan.mrk.json'}: needs points labelled 'entry' and 'target'")
    try:
        stored = json.loads((root / "settings.json").read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{root / 'settings.json'}: not valid JSON ({exc})") from None
    settings = check_settings(merge_settings(DEFAULT_SETTINGS, stored, str(root / "settings.json")))
    fan = None
    if "fan.nrrd" in files:
        fan = sitk.GetArrayFromImage(sitk.ReadImage(str(root / "fan.nrrd"))).astype(bool)
        cols, rows = settings["image"]["size"]
        if fan.shape != (rows, cols):
            raise ValueError(f"{root / 'fan.nrrd'}: mask of shape {fan.shape}, the frames are "
                             f"{rows} rows × {cols} columns")
    token = (root / "token").read_text(encoding="ascii").strip()
    if len(token) < 16:
        raise ValueError(f"{root / 'token'}: token shorter than 16 characters")
    digest = hashlib.sha256(json.dumps(files, sort_keys=True).encode()).hexdigest()
    return Session(path=root, name=str(manifest.get("name", root.name)), volume=volume,
                   entry_ct=np.asarray(where["entry"], dtype=np.float64),
                   target_ct=np.asarray(where["target"], dtype=np.float64),
                   settings=settings, token=token, checksum=digest, fan=fan, **transforms)
