# Data model of matching (component model, result) and the pixel-frame problem the searches share.
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from appliance.errors import MatchError
from appliance.matching import kernels

# Pitches of component and hole must agree to this relative tolerance (both come from the system frame).
PITCH_REL_TOL = 1e-6
# The hole is cropped to its bounding box plus this margin; pixels outside are zero, so nothing is lost.
HOLE_CROP_MARGIN_PX = 2


@dataclass
class ComponentModel:
    """A component footprint scanned lying as the dispenser presents it, in the isotropic system frame.

    mask: bool [h, w]; pixel (i, j) centre at x = i * pitch_mm, y = j * pitch_mm.
    ref_xy_mm: the reference point (centroid of the footprint) in the scan's frame.
    symmetry: rotational order: 0 circular (no orientation), 1 unique, 2 two-fold, n n-fold.
    """

    mask: np.ndarray
    pitch_mm: float
    ref_xy_mm: tuple[float, float]
    symmetry: int = 1
    area_px: int = 0

    @classmethod
    def from_mask(cls, mask: np.ndarray, pitch_mm: float, symmetry: int | None = None) -> ComponentModel:
        """Model with the reference point at the footprint's centroid; symmetry detected if not given."""
        m = np.asarray(mask, dtype=bool)
        if m.ndim != 2 or not m.any():
            raise MatchError(f"component mask must be a non-empty 2-D boolean array, got shape {m.shape}")
        ii, jj = np.nonzero(m)
        ref = (float(ii.mean()) * pitch_mm, float(jj.mean()) * pitch_mm)
        if symmetry is None:
            from appliance.matching.symmetry import detect_symmetry

            symmetry = detect_symmetry(m)
        return cls(mask=m, pitch_mm=float(pitch_mm), ref_xy_mm=ref, symmetry=int(symmetry),
                   area_px=int(m.sum()))


@dataclass
class MatchResult:
    """Where the component's reference point goes (hole image frame, mm) and how it is turned and sized.

    theta_deg: rotation applied to the component as it lies in its scan, ccw from +x toward +y, normalised
    to the symmetry's fundamental range ((-180, 180] unique, (-90, 90] two-fold, 0 circular).
    residual_px: exact mismatched area |hole xor placed component| in pixels; residual_frac = / hole area.
    """

    x_mm: float
    y_mm: float
    theta_deg: float
    scale: float
    residual_px: int
    residual_frac: float
    evaluations: int
    method: str
    elapsed_s: float
    extra: dict = field(default_factory=dict)


def fundamental_period_deg(symmetry: int) -> float:
    """Angle after which an n-fold symmetric component looks the same (0 for circular)."""
    if symmetry <= 0:
        return 0.0
    return 360.0 / symmetry


def normalise_theta_deg(theta_deg: float, symmetry: int) -> float:
    """Map an angle into (-period/2, period/2]; circular components have no orientation (0)."""
    period = fundamental_period_deg(symmetry)
    if period == 0.0:
        return 0.0
    half = period / 2.0
    t = math.fmod(theta_deg + half, period)
    if t <= 0.0:
        t += period
    return t - half


def angle_error_deg(a_deg: float, b_deg: float, symmetry: int) -> float:
    """Smallest |a - b| modulo the symmetry period (0 for circular components)."""
    period = fundamental_period_deg(symmetry)
    if period == 0.0:
        return 0.0
    d = math.fmod(abs(a_deg - b_deg), period)
    return min(d, period - d)


@dataclass
class Problem:
    """A component and a hole on one pixel grid, cropped, with the constants every search needs."""

    comp: np.ndarray          # bool [h, w], cropped to the footprint
    field: np.ndarray         # float32 copy of comp padded by kernels.FIELD_PAD_PX (bilinear rendering)
    cref_i: float             # reference point in comp pixel coordinates
    cref_j: float
    fref_i: float             # reference point in padded-field coordinates
    fref_j: float
    comp_area: int
    comp_size_px: float       # largest extent of the footprint
    hole: np.ndarray          # bool, cropped to its bounding box plus margin
    hole_f: np.ndarray        # float32 copy
    hole_area: int
    hole_ci: float            # hole centroid in cropped pixel coordinates
    hole_cj: float
    off_i: int                # cropped hole pixel (0, 0) is pixel (off_i, off_j) of the hole image
    off_j: int
    pitch_mm: float
    symmetry: int
    max_scale_change: float
    unknown: np.ndarray | None = None    # bool, hole crop: pixels nobody saw, left out of every cost
    unknown_f: np.ndarray | None = None  # float32 copy

    def mismatch(self, theta_rad: float, scale: float, t_i: float, t_j: float) -> int:
        """Exact |hole xor placed component| in pixels, unknown pixels left out."""
        unknown = kernels.NO_UNKNOWN if self.unknown is None else self.unknown
        return int(kernels.mismatch_count(self.comp, self.cref_i, self.cref_j, theta_rad, float(scale),
                                          float(t_i), float(t_j), self.hole, self.hole_area, unknown))

    def result(self, t_i: float, t_j: float, theta_deg: float, scale: float, residual: int,
               evaluations: int, method: str, elapsed_s: float, **extra) -> MatchResult:
        return MatchResult(
            x_mm=(t_i + self.off_i) * self.pitch_mm,
            y_mm=(t_j + self.off_j) * self.pitch_mm,
            theta_deg=normalise_theta_deg(theta_deg, self.symmetry),
            scale=float(scale),
            residual_px=int(residual),
            residual_frac=float(residual) / float(self.hole_area),
            evaluations=int(evaluations),
            method=method,
            elapsed_s=float(elapsed_s),
            extra=dict(extra),
        )


def _bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """(i0, i1, j0, j1), half-open, of the set pixels of a non-empty mask."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def _area_centroid(mask: np.ndarray) -> tuple[int, float, float]:
    row_counts = mask.sum(axis=1, dtype=np.int64)
    col_counts = mask.sum(axis=0, dtype=np.int64)
    area = int(row_counts.sum())
    ci = float(np.dot(row_counts, np.arange(mask.shape[0]))) / area
    cj = float(np.dot(col_counts, np.arange(mask.shape[1]))) / area
    return area, ci, cj


def build_problem(component: ComponentModel, hole: np.ndarray, hole_pitch_mm: float | None,
                  max_scale_change: float, unknown: np.ndarray | None = None) -> Problem:
    """Validate the inputs and crop both to their footprints; raises MatchError saying what is wrong.

    ``unknown``: bool, the hole's shape: pixels whose membership nobody saw (hidden from the camera in
    every scan); the costs leave them out, so a component may lie over them or not at no cost."""
    mask = np.asarray(component.mask)
    if mask.ndim != 2:
        raise MatchError(f"component mask must be 2-D, got shape {mask.shape}")
    mask = mask.astype(bool, copy=False)
    if not mask.any():
        raise MatchError("component mask is empty: nothing to match")
    h_arr = np.asarray(hole)
    if h_arr.ndim != 2:
        raise MatchError(f"hole must be a 2-D boolean array, got shape {h_arr.shape}")
    h_arr = h_arr.astype(bool, copy=False)
    if not h_arr.any():
        raise MatchError("hole is empty: no region to match the component to")
    pitch = float(component.pitch_mm)
    if not (math.isfinite(pitch) and pitch > 0.0):
        raise MatchError(f"component pitch_mm must be positive, got {component.pitch_mm!r}")
    if hole_pitch_mm is not None and abs(float(hole_pitch_mm) - pitch) > PITCH_REL_TOL * pitch:
        raise MatchError(f"pitch mismatch: component {pitch} mm/px, hole {hole_pitch_mm} mm/px")
    if not (0.0 <= max_scale_change < 0.5):
        raise MatchError(f"max_scale_change must be in [0, 0.5), got {max_scale_change!r}")
    sym = int(component.symmetry)
    if sym < 0:
        raise MatchError(f"component symmetry must be >= 0, got {sym}")
    rx, ry = (float(v) for v in component.ref_xy_mm)
    if not (math.isfinite(rx) and math.isfinite(ry)):
        raise MatchError(f"component ref_xy_mm must be finite, got {component.ref_xy_mm!r}")

    unk = None
    if unknown is not None:
        unk = np.asarray(unknown)
        if unk.shape != h_arr.shape:
            raise MatchError(f"unknown mask {unk.shape} and hole {h_arr.shape} differ in shape")
        unk = unk.astype(bool, copy=False)
        h_arr = h_arr & ~unk
        if not h_arr.any():
            raise MatchError("hole is empty once its unknown pixels are left out")
        if not unk.any():
            unk = None

    ci0, ci1, cj0, cj1 = _bbox(mask)
    comp = np.ascontiguousarray(mask[ci0:ci1, cj0:cj1])
    m = HOLE_CROP_MARGIN_PX
    if unk is not None:
        # Unknown pixels beyond the hole count wherever the component can reach from it.
        m += math.ceil(max(comp.shape) * (1.0 + max_scale_change))
    hi0, hi1, hj0, hj1 = _bbox(h_arr)
    hi0, hj0 = max(0, hi0 - m), max(0, hj0 - m)
    hi1, hj1 = min(h_arr.shape[0], hi1 + m), min(h_arr.shape[1], hj1 + m)
    hole_c = np.ascontiguousarray(h_arr[hi0:hi1, hj0:hj1])
    hole_area, hole_ci, hole_cj = _area_centroid(hole_c)
    unk_c = None
    if unk is not None:
        unk_c = np.ascontiguousarray(unk[hi0:hi1, hj0:hj1])
        if not unk_c.any():
            unk_c = None
    return Problem(
        comp=comp,
        field=kernels.pad_field(comp),
        cref_i=rx / pitch - ci0,
        cref_j=ry / pitch - cj0,
        fref_i=rx / pitch - ci0 + kernels.FIELD_PAD_PX,
        fref_j=ry / pitch - cj0 + kernels.FIELD_PAD_PX,
        comp_area=int(comp.sum()),
        comp_size_px=float(max(comp.shape)),
        hole=hole_c,
        hole_f=hole_c.astype(np.float32),
        hole_area=hole_area,
        hole_ci=hole_ci,
        hole_cj=hole_cj,
        off_i=int(hi0),
        off_j=int(hj0),
        pitch_mm=pitch,
        symmetry=sym,
        max_scale_change=float(max_scale_change),
        unknown=unk_c,
        unknown_f=None if unk_c is None else unk_c.astype(np.float32),
    )
