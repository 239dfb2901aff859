# Scan files: the public .npz range-image format (read with validation, written atomically).
"""Scan file format (public, documented in README.md "Scan files").

An ``.npz`` archive written with numpy, holding:

- ``range_mm``: float32, 2-D, rows along the belt (x), columns across the belt (y); height above the belt
  surface in mm; NaN where there is no data.
- ``x_pitch_mm``, ``y_pitch_mm``: positive finite float scalars.
- any further keys: metadata (numeric scalars/arrays or strings). Known ones: ``frame`` ("scanner" or
  "system"), ``repaired`` (bool), ``belt_x0_mm`` (belt position of row 0), ``format_version``, and from the
  acquisition ``truncated`` (bool: the item was not wholly imaged), ``truncated_reason`` (why) and
  ``rows_missing`` (rows in a gap the acquisition could not image). check_complete() refuses a truncated
  scan for teaching and planning.

Scan frame: the centre of pixel (i, j) is at x_mm = i * x_pitch_mm, y_mm = j * y_pitch_mm.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from appliance.errors import ScanFileError
from firmware_io.runtime.atomic import atomic_write
from firmware_io.runtime.npz_safe import NpzProblem, load_npz

SCAN_FORMAT_VERSION = 1
MAX_SCAN_PIXELS = 64_000_000  # 256 MB of float32: far beyond any item on a 250 mm belt
MAX_SCAN_FILE_BYTES = 512 * 1024 * 1024
MAX_META_ARRAY_ELEMENTS = 1_000_000
MIN_PITCH_MM = 0.01          # finer than any laser-stripe camera's pixel over a belt
MAX_PITCH_MM = 20.0          # coarser would not show a food item at all
MAX_EXTENT_X_MM = 4000.0     # along the belt: several items' worth of one scan
MAX_EXTENT_Y_MM = 2000.0     # across it: wider than any conveyor
REQUIRED_KEYS = ("range_mm", "x_pitch_mm", "y_pitch_mm")


@dataclass
class Scan:
    """A range image in a scan frame. ``meta`` holds extra keys as plain Python or numpy values."""

    range_mm: np.ndarray
    x_pitch_mm: float
    y_pitch_mm: float
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        problem = _check_arrays(self.range_mm, self.x_pitch_mm, self.y_pitch_mm)
        if problem:
            raise ScanFileError(f"invalid scan: {problem}")
        self.range_mm = np.ascontiguousarray(self.range_mm, dtype=np.float32)
        self.x_pitch_mm = float(self.x_pitch_mm)
        self.y_pitch_mm = float(self.y_pitch_mm)

    @property
    def shape(self) -> tuple[int, int]:
        return self.range_mm.shape  # type: ignore[return-value]

    @property
    def is_isotropic(self) -> bool:
        return abs(self.x_pitch_mm - self.y_pitch_mm) <= 1e-6 * max(self.x_pitch_mm, self.y_pitch_mm)

    @property
    def valid_fraction(self) -> float:
        return float(np.isfinite(self.range_mm).mean()) if self.range_mm.size else 0.0


def _check_arrays(range_mm: Any, x_pitch: Any, y_pitch: Any) -> str | None:
    if not isinstance(range_mm, np.ndarray):
        return "range_mm is not an array"
    if range_mm.ndim != 2:
        return f"range_mm must be 2-D, got {range_mm.ndim}-D with shape {range_mm.shape}"
    if range_mm.dtype != np.float32:
        return f"range_mm must be float32, got {range_mm.dtype}"
    if range_mm.shape[0] < 1 or range_mm.shape[1] < 1:
        return f"range_mm is empty (shape {range_mm.shape})"
    if range_mm.size > MAX_SCAN_PIXELS:
        return f"range_mm has {range_mm.size} pixels, more than the limit of {MAX_SCAN_PIXELS}"
    for name, value in (("x_pitch_mm", x_pitch), ("y_pitch_mm", y_pitch)):
        arr = np.asarray(value)
        if arr.shape != () or arr.dtype.kind not in "fiu":
            return f"{name} must be a numeric scalar, got shape {arr.shape} dtype {arr.dtype}"
        v = float(arr)
        if not np.isfinite(v) or v <= 0.0:
            return f"{name} must be a positive finite number, got {v!r}"
        if not MIN_PITCH_MM <= v <= MAX_PITCH_MM:
            return (f"{name} = {v:g} mm is not a plausible pixel pitch (a range camera's is "
                    f"{MIN_PITCH_MM:g}-{MAX_PITCH_MM:g} mm)")
    # Bounded extent: resampled to the system frame's pitch, a scan's size follows from it, not its pixels.
    axes = (("x", x_pitch, MAX_EXTENT_X_MM), ("y", y_pitch, MAX_EXTENT_Y_MM))
    for axis, (name, pitch, limit) in enumerate(axes):
        extent_mm = range_mm.shape[axis] * float(np.asarray(pitch))
        if extent_mm > limit:
            return f"the scan is {extent_mm:.0f} mm long in {name}, more than the limit of {limit:g} mm"
    return None


class IncompleteScanError(ScanFileError):
    """A scan that does not hold its whole item (flagged truncated by the acquisition)."""


def check_complete(scan: Scan, what: str) -> None:
    """Refuse a scan flagged truncated: IncompleteScanError naming `what` (e.g. the file and its role) and
    the acquisition's reason. A scan with no such flag (older files, synthetic scans) passes."""
    truncated = scan.meta.get("truncated", False)
    if isinstance(truncated, np.ndarray):
        truncated = bool(truncated.any())
    if not truncated:
        return
    reason = str(scan.meta.get("truncated_reason", "") or "no reason recorded")
    raise IncompleteScanError(f"{what}: the scan is incomplete ({reason}); the item was not wholly imaged, "
                              "scan it again")


def read_scan(path: str | os.PathLike[str]) -> Scan:
    """Read and validate a scan file; any problem raises ScanFileError naming the file."""
    p = Path(path)
    try:
        arrays = load_npz(p, max_file_bytes=MAX_SCAN_FILE_BYTES, default_max_elements=MAX_META_ARRAY_ELEMENTS,
                          max_elements={"range_mm": MAX_SCAN_PIXELS}, required=REQUIRED_KEYS)
    except NpzProblem as exc:
        what = "no such scan file" if exc.kind == "missing" else str(exc)
        raise ScanFileError(f"{p}: {what}") from exc
    problem = _check_arrays(arrays["range_mm"], arrays["x_pitch_mm"], arrays["y_pitch_mm"])
    if problem:
        raise ScanFileError(f"{p}: {problem}")
    meta = {k: (v.item() if v.shape == () else v) for k, v in arrays.items() if k not in REQUIRED_KEYS}
    return Scan(arrays["range_mm"], float(arrays["x_pitch_mm"]), float(arrays["y_pitch_mm"]), meta)


def write_scan(path: str | os.PathLike[str], scan: Scan) -> Path:
    """Write a scan file atomically (see firmware_io.runtime.atomic)."""
    p = Path(path)
    arrays: dict[str, Any] = {
        "range_mm": scan.range_mm.astype(np.float32, copy=False),
        "x_pitch_mm": np.float64(scan.x_pitch_mm),
        "y_pitch_mm": np.float64(scan.y_pitch_mm),
        "format_version": np.int32(SCAN_FORMAT_VERSION),
    }
    for key, value in scan.meta.items():
        if key in arrays:
            continue
        arr = np.asarray(value)
        if arr.dtype.kind == "O":
            raise ScanFileError(f"{p}: metadata key {key!r} is not a plain number, string or array")
        arrays[key] = arr
    return atomic_write(p, lambda fh: np.savez_compressed(fh, **arrays))
