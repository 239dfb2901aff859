# Repairs a scan (filters in the scanner frame) and resamples it into the isotropic system frame.
"""Scanner frame to system frame.

The scanner frame is anisotropic (0.5 mm along the belt, 1.4 mm across in the paper's cell), which makes
rotating or resizing a shape distort it. The system frame is the repaired scan resampled on a square grid
(``system_pitch_mm``, default 0.5 mm) with the same origin convention: pixel (i, j) centre at
x = i * pitch, y = j * pitch, so row 0 stays at ``belt_x0_mm`` and the x and y extents of the pixel centres
are kept (rounded down to whole output pixels).

Resampling is bilinear and NaN-aware: the valid corners are weighted and renormalised; if less than
``min_weight`` of the bilinear weight falls on valid pixels the output is missing, so holes neither grow
nor get invented.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from appliance.errors import ImagingError
from appliance.imaging.filters import FilterParams, filter_scan
from appliance.scanfile import Scan

DEFAULT_SYSTEM_PITCH_MM = 0.5
PITCH_RTOL = 1e-6  # pitches equal within this relative tolerance count as the same grid


@dataclass(frozen=True)
class RepairParams:
    filters: FilterParams = field(default_factory=FilterParams)
    min_weight: float = 0.5  # fraction of bilinear weight that must fall on valid pixels

    def __post_init__(self) -> None:
        if not 0.0 < self.min_weight <= 1.0:
            raise ImagingError(f"repair parameters: min_weight must be in (0, 1], got {self.min_weight}")


@numba.njit(cache=True, nogil=True)
def _bilinear_nan(src, x_pitch, y_pitch, pitch, nx, ny, min_weight, dst):
    nr, nc = src.shape
    j0s = np.empty(ny, dtype=np.int64)
    wjs = np.empty(ny, dtype=np.float32)
    for j in range(ny):
        fj = j * pitch / y_pitch
        j0 = min(math.floor(fj), nc - 1)
        j0s[j] = j0
        wjs[j] = np.float32(min(max(fj - j0, 0.0), 1.0))
    for i in range(nx):
        fi = i * pitch / x_pitch
        i0 = min(math.floor(fi), nr - 1)
        i1 = min(i0 + 1, nr - 1)
        wi = np.float32(min(max(fi - i0, 0.0), 1.0))
        for j in range(ny):
            j0 = j0s[j]
            j1 = min(j0 + 1, nc - 1)
            wj = wjs[j]
            acc = np.float32(0.0)
            wsum = np.float32(0.0)
            v = src[i0, j0]
            w = (1 - wi) * (1 - wj)
            if v == v and w > 0:
                acc += w * v
                wsum += w
            v = src[i0, j1]
            w = (1 - wi) * wj
            if v == v and w > 0:
                acc += w * v
                wsum += w
            v = src[i1, j0]
            w = wi * (1 - wj)
            if v == v and w > 0:
                acc += w * v
                wsum += w
            v = src[i1, j1]
            w = wi * wj
            if v == v and w > 0:
                acc += w * v
                wsum += w
            dst[i, j] = acc / wsum if wsum >= min_weight else np.float32(np.nan)


def _same(a: float, b: float) -> bool:
    return abs(a - b) <= PITCH_RTOL * max(a, b)


def resample_isotropic(range_mm: np.ndarray, x_pitch_mm: float, y_pitch_mm: float, pitch_mm: float, *,
                       min_weight: float = 0.5) -> np.ndarray:
    """NaN-aware bilinear resampling onto a square grid of ``pitch_mm`` (same origin, extents kept)."""
    src = np.ascontiguousarray(range_mm, dtype=np.float32)
    nr, nc = src.shape
    nx = math.floor((nr - 1) * x_pitch_mm / pitch_mm + 1e-6) + 1
    ny = math.floor((nc - 1) * y_pitch_mm / pitch_mm + 1e-6) + 1
    dst = np.empty((nx, ny), dtype=np.float32)
    _bilinear_nan(src, float(x_pitch_mm), float(y_pitch_mm), float(pitch_mm), nx, ny, np.float32(min_weight),
                  dst)
    return dst


def repair_scan(scan: Scan, *, system_pitch_mm: float = DEFAULT_SYSTEM_PITCH_MM,
                params: RepairParams | None = None) -> Scan:
    """Filter a raw scanner-frame scan and resample it into the system frame (see module doc).

    An already repaired scan is not filtered again: at the target pitch in the system frame it is returned
    as it is, at another pitch it is only resampled.
    """
    p = params or RepairParams()
    if not (isinstance(system_pitch_mm, int | float) and math.isfinite(system_pitch_mm)
            and system_pitch_mm > 0):
        raise ImagingError(f"repair: system_pitch_mm must be a positive number, got {system_pitch_mm!r}")
    if not isinstance(scan, Scan):
        raise ImagingError(f"repair: expected a Scan, got {type(scan).__name__}")
    n_valid = int(np.isfinite(scan.range_mm).sum())
    if n_valid == 0:
        raise ImagingError(
            f"repair: the scan has no data (all {scan.range_mm.size} pixels of a {scan.shape[0]} x "
            f"{scan.shape[1]} image are missing)")
    repaired = bool(scan.meta.get("repaired", False))
    frame = str(scan.meta.get("frame", "scanner"))
    if frame not in ("scanner", "system"):
        raise ImagingError(f"repair: unknown scan frame {frame!r} (expected 'scanner' or 'system')")
    on_grid = _same(scan.x_pitch_mm, system_pitch_mm) and _same(scan.y_pitch_mm, system_pitch_mm)
    if repaired and frame == "system" and on_grid:
        return scan
    img = scan.range_mm if repaired else filter_scan(scan.range_mm, scan.x_pitch_mm, p.filters,
                                                     y_pitch_mm=scan.y_pitch_mm)
    if not on_grid:
        img = resample_isotropic(img, scan.x_pitch_mm, scan.y_pitch_mm, system_pitch_mm,
                                 min_weight=p.min_weight)
    if not np.isfinite(img).any():
        raise ImagingError("repair: no data left after filtering (the scan holds only isolated returns)")
    meta = dict(scan.meta)
    meta.update(frame="system", repaired=True, source_x_pitch_mm=scan.x_pitch_mm,
                source_y_pitch_mm=scan.y_pitch_mm)
    return Scan(img, system_pitch_mm, system_pitch_mm, meta)
