# The calibration file in the state directory: checksummed JSON, written atomically, loaded strictly.
"""Calibration file.

``<state dir>/calibration.json``, UTF-8 JSON::

    {"kind": "appliance-calibration", "format_version": 2, "checksum": "<sha256 hex>", "calibration": {...}}

Format 2 adds ``tool_yaw_deg`` (per target), ``target_offset_tool_mm`` ([x, y] or null) and ``offset_gain``
(number or null): the target's offset on the tool that the fit measured (appliance.calibration.fit).
Format 1 files (every target at yaw 0, no offset fitted) still load, with those empty/null.

The checksum is SHA-256 over the canonical JSON of the ``calibration`` member (sorted keys, no spaces), so
a hand edit or a torn copy is detected. Writes go through firmware_io.runtime.atomic.atomic_write with
keep_previous=True: the calibration being replaced stays as ``calibration.json.prev``. Loading refuses
anything unexpected (foreign kind, newer format, missing or unknown keys, wrong types, non-finite numbers,
bad checksum, an unusable transform) with one CalibrationError naming the file and the problem; it never
falls back to ``.prev`` on its own. Writes hold the lock ``.calibration.lock``; opening the store removes
the temporary files a killed write left (appliance.config.statedir.remove_strays, logged).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any

from appliance.calibration.fit import Calibration, CalibrationError, RigidPart
from appliance.config.schema import read_text_file
from appliance.config.statedir import remove_strays, store_lock
from appliance.frames import Frames, FramesError
from firmware_io.runtime.atomic import PREVIOUS_SUFFIX, atomic_write

KIND = "appliance-calibration"
FORMAT_VERSION = 2
FILE_NAME = "calibration.json"
LOCK_NAME = ".calibration.lock"
MAX_FILE_BYTES = 1024 * 1024
TOP_KEYS = frozenset({"kind", "format_version", "checksum", "calibration"})
CAL_KEYS = frozenset({"frames", "model", "conveyor_uv_mm", "robot_xy_mm", "residuals_mm", "rms_mm", "max_mm",
                      "rigid", "dof", "loo_mm", "created_unix_s", "source"})
OFFSET_KEYS = frozenset({"tool_yaw_deg", "target_offset_tool_mm", "offset_gain"})  # format 2 on
CAL_KEYS_BY_VERSION = {1: CAL_KEYS, 2: CAL_KEYS | OFFSET_KEYS}
FRAMES_KEYS = frozenset({"a", "t_mm", "ticks_per_mm"})
RIGID_KEYS = frozenset({"rotation_deg", "reflected", "scale"})


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _plain(obj: Any) -> Any:
    item = getattr(obj, "item", None)  # numpy scalars and 0-d arrays
    if callable(item):
        with contextlib.suppress(TypeError, ValueError):
            return item()
    tolist = getattr(obj, "tolist", None)
    return tolist() if callable(tolist) else str(obj)


def to_json(cal: Calibration) -> dict[str, Any]:
    body = {
        "frames": cal.frames.to_json(), "model": cal.model,
        "conveyor_uv_mm": [list(p) for p in cal.conveyor_uv_mm],
        "robot_xy_mm": [list(p) for p in cal.robot_xy_mm],
        "residuals_mm": list(cal.residuals_mm), "loo_mm": list(cal.loo_mm), "rms_mm": cal.rms_mm,
        "max_mm": cal.max_mm,
        "rigid": {"rotation_deg": cal.rigid.rotation_deg, "reflected": cal.rigid.reflected,
                  "scale": cal.rigid.scale},
        "dof": cal.dof, "created_unix_s": cal.created_unix_s, "source": cal.source,
        "tool_yaw_deg": list(cal.tool_yaw_deg),
        "target_offset_tool_mm": (None if cal.target_offset_tool_mm is None
                                  else list(cal.target_offset_tool_mm)),
        "offset_gain": cal.offset_gain,
    }
    body = json.loads(json.dumps(body, default=_plain))  # plain JSON types (source may hold numpy scalars)
    return {"kind": KIND, "format_version": FORMAT_VERSION,
            "checksum": hashlib.sha256(_canonical(body)).hexdigest(), "calibration": body}


class _Bad(Exception):
    pass


def _keys(d: Any, want: frozenset[str], where: str) -> dict[str, Any]:
    if not isinstance(d, dict):
        raise _Bad(f"{where} must be an object, got {type(d).__name__}")
    missing, unknown = sorted(want - d.keys()), sorted(d.keys() - want)
    if missing:
        raise _Bad(f"{where} lacks {', '.join(missing)}")
    if unknown:
        raise _Bad(f"{where} has unknown key(s) {', '.join(unknown)}")
    return d


def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _Bad(f"{where} must be a finite number, got {v!r}")
    return float(v)


def _points(v: Any, where: str) -> tuple[tuple[float, float], ...]:
    if not isinstance(v, list) or not all(isinstance(p, list) and len(p) == 2 for p in v):
        raise _Bad(f"{where} must be a list of [x, y] pairs")
    return tuple((_num(p[0], where), _num(p[1], where)) for p in v)


def from_json(doc: Any) -> Calibration:
    """The calibration in a parsed file; raises _Bad (converted by the caller) saying what is wrong."""
    _keys(doc, TOP_KEYS, "the file")
    if doc["kind"] != KIND:
        raise _Bad(f"kind is {doc['kind']!r}, not {KIND!r}: not a calibration file")
    version = doc["format_version"]
    if isinstance(version, bool) or not isinstance(version, int):
        raise _Bad(f"format_version must be an integer, got {version!r}")
    if version > FORMAT_VERSION:
        raise _Bad(f"format_version {version} is newer than this software's {FORMAT_VERSION}")
    if version < 1:
        raise _Bad(f"format_version {version} is invalid")
    body = _keys(doc["calibration"], CAL_KEYS_BY_VERSION[version], "calibration")
    try:
        digest = hashlib.sha256(_canonical(body)).hexdigest()
    except ValueError as exc:
        raise _Bad(f"calibration holds non-finite numbers: {exc}") from None
    if doc["checksum"] != digest:
        raise _Bad("checksum mismatch: the file was changed or damaged after it was written")
    fr = _keys(body["frames"], FRAMES_KEYS, "calibration.frames")
    a = fr["a"]
    if not (isinstance(a, list) and len(a) == 2 and all(isinstance(r, list) and len(r) == 2 for r in a)):
        raise _Bad("calibration.frames.a must be a 2x2 list")
    t = fr["t_mm"]
    if not (isinstance(t, list) and len(t) == 2):
        raise _Bad("calibration.frames.t_mm must be [x, y]")
    try:
        frames = Frames(((_num(a[0][0], "a"), _num(a[0][1], "a")), (_num(a[1][0], "a"), _num(a[1][1], "a"))),
                        (_num(t[0], "t_mm"), _num(t[1], "t_mm")), _num(fr["ticks_per_mm"], "ticks_per_mm"))
    except FramesError as exc:
        raise _Bad(str(exc)) from None
    rg = _keys(body["rigid"], RIGID_KEYS, "calibration.rigid")
    if not isinstance(rg["reflected"], bool):
        raise _Bad("calibration.rigid.reflected must be true or false")
    uv = _points(body["conveyor_uv_mm"], "calibration.conveyor_uv_mm")
    xy = _points(body["robot_xy_mm"], "calibration.robot_xy_mm")
    res = body["residuals_mm"]
    if not isinstance(res, list):
        raise _Bad("calibration.residuals_mm must be a list")
    residuals = tuple(_num(r, "calibration.residuals_mm") for r in res)
    loo = body["loo_mm"]
    if not isinstance(loo, list) or len(loo) not in (0, len(residuals)):
        raise _Bad("calibration.loo_mm must be a list, empty or one per target")
    loo_mm = tuple(_num(r, "calibration.loo_mm") for r in loo)
    if not (len(uv) == len(xy) == len(residuals) >= 1):
        raise _Bad(f"calibration has {len(uv)} measured points, {len(xy)} targets and {len(residuals)} "
                   "residuals; they must agree")
    if body["model"] not in ("affine", "similarity"):
        raise _Bad(f"calibration.model {body['model']!r} is unknown")
    dof = body["dof"]
    if isinstance(dof, bool) or not isinstance(dof, int):
        raise _Bad(f"calibration.dof must be an integer, got {dof!r}")
    if not isinstance(body["source"], dict):
        raise _Bad("calibration.source must be an object")
    yaws: tuple[float, ...] = ()
    offset: tuple[float, float] | None = None
    gain: float | None = None
    if version >= 2:
        yv = body["tool_yaw_deg"]
        if not isinstance(yv, list) or len(yv) not in (0, len(residuals)):
            raise _Bad("calibration.tool_yaw_deg must be a list, empty or one per target")
        yaws = tuple(_num(y, "calibration.tool_yaw_deg") for y in yv)
        off = body["target_offset_tool_mm"]
        if off is not None:
            if not (isinstance(off, list) and len(off) == 2):
                raise _Bad("calibration.target_offset_tool_mm must be [x, y] or null")
            offset = (_num(off[0], "calibration.target_offset_tool_mm"),
                      _num(off[1], "calibration.target_offset_tool_mm"))
        if body["offset_gain"] is not None:
            gain = _num(body["offset_gain"], "calibration.offset_gain")
    return Calibration(
        tool_yaw_deg=yaws, target_offset_tool_mm=offset, offset_gain=gain,
        frames=frames, model=body["model"], conveyor_uv_mm=uv, robot_xy_mm=xy, residuals_mm=residuals,
        rms_mm=_num(body["rms_mm"], "rms_mm"), max_mm=_num(body["max_mm"], "max_mm"),
        rigid=RigidPart(_num(rg["rotation_deg"], "rotation_deg"), rg["reflected"],
                        _num(rg["scale"], "scale")),
        dof=dof, loo_mm=loo_mm, created_unix_s=_num(body["created_unix_s"], "created_unix_s"),
        source=body["source"])


def read_calibration_file(path: str | os.PathLike[str]) -> Calibration:
    p = Path(path)
    text = read_text_file(p, max_bytes=MAX_FILE_BYTES, what="calibration file", error=CalibrationError,
                          missing="no calibration stored; run the calibration first")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{p}: not JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    try:
        return from_json(doc)
    except _Bad as exc:
        raise CalibrationError(f"{p}: {exc}") from None


class CalibrationStore:
    """The calibration of this cell in its state directory."""

    def __init__(self, state_dir: str | os.PathLike[str]) -> None:
        self.state_dir = Path(state_dir)
        self.recovered = remove_strays(self.state_dir, LOCK_NAME, lambda target: target == FILE_NAME)

    @property
    def path(self) -> Path:
        return self.state_dir / FILE_NAME

    @property
    def previous_path(self) -> Path:
        return self.path.with_name(self.path.name + PREVIOUS_SUFFIX)

    def exists(self) -> bool:
        return self.path.exists()

    def save(self, cal: Calibration) -> Path:
        data = json.dumps(to_json(cal), indent=1, sort_keys=True).encode("utf-8") + b"\n"
        self.state_dir.mkdir(parents=True, exist_ok=True)
        with store_lock(self.state_dir, LOCK_NAME):
            return atomic_write(self.path, lambda fh: fh.write(data), keep_previous=True)

    def load(self, *, previous: bool = False) -> Calibration:
        return read_calibration_file(self.previous_path if previous else self.path)
