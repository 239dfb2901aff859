# Morphing: the taught substrate mapped onto a new, naturally different one (rotation, shift, two scales).
"""Registering a new substrate to the taught one.

The paper only scaled the template to the current substrate; a slice of bread also arrives rotated and
shifted. The model here, from the taught frame to the new scan's frame, is

    p_new = c_new + t + R(theta) @ R(phi) @ diag(sx, sy) @ R(-phi) @ (p_taught - c_taught)

with c the footprint centroids and the two scales along perpendicular axes at phi (see below). It is found by
a full circle of candidate angles with scales from second moments, scored by footprint xor on a coarse grid,
then a pattern search over the six parameters on smoothed footprints. Near-ties (a near-square slice fits at
0, 90, 180 and 270 degrees) are broken by the heights, which include any components already on the
substrate; when the heights do not tell either (a symmetric container of redrawn lettuce), the smallest turn
wins.

The two scales apply along perpendicular axes at ``scale_axis_deg`` in the taught frame. They start along x
and y (along and across the belt as the substrate was taught) and the axis angle is fitted with the rest,
because a natural slice varies along its own axes, which need not be the belt's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from appliance.errors import ImagingError
from appliance.teaching.geometry import (
    Affine2D,
    bbox_slices,
    downsample,
    downsample_shift,
    mask_moments_mm,
    rotation_matrix,
    warp_soft,
    wrap_deg,
)
from appliance.teaching.registration import CROP_MARGIN_MM, filled_heights

COARSE_PITCH_MM = 2.0
MEDIUM_PITCH_MM = 1.0
COARSE_STEP_DEG = 5.0
N_CANDIDATES = 8                 # distinct coarse basins refined (a square has four, each may split)
SAME_BASIN_DEG = 3.0             # refined turns closer than this are one solution
SCALE_LIMITS = (0.6, 1.6)        # beyond this the new item is not the taught kind of substrate
MIN_IOU = 0.75                   # footprint overlap after morphing, below which we refuse
TIE_FRACTION = 0.5               # outline fits this close to the best differ by natural variation, not by
                                 # orientation: such candidates are told apart by heights
NCC_MARGIN = 0.05                # ... when their height correlations differ by at least this much
MIN_DECISIVE_NCC = 0.5           # ... and the best one correlates at all (redrawn lettuce does not)
SMOOTH_MM = 0.7                  # footprint edges are blurred so the fit varies smoothly below a pixel
# Parameters: theta_deg, sx, sy, tx_mm, ty_mm, scale_axis_deg.
INITIAL_STEPS = (2.0, 0.02, 0.02, 1.0, 1.0, 8.0)
MEDIUM_STEPS = (0.1, 0.002, 0.002, 0.1, 0.1, 1.0)
FINE_STEPS = (0.2, 0.002, 0.002, 0.2, 0.2, 2.0)
FINAL_STEPS = (0.01, 0.0002, 0.0002, 0.01, 0.01, 0.1)
MEDIUM_EVALUATIONS = 200         # per candidate, on the 1 mm grid
FINE_EVALUATIONS = 750           # for the chosen one, on the full grid


class MorphError(ImagingError):
    """The new substrate cannot be mapped onto the taught one."""


@dataclass(frozen=True)
class Morph:
    """Taught frame -> new frame (both system frame, mm)."""

    taught_to_new: Affine2D
    theta_deg: float
    scale_x: float
    scale_y: float
    shift_mm: tuple[float, float]     # t: centroid displacement beyond the centroid alignment
    scale_axis_deg: float             # direction (taught frame) of the axis scale_x applies along
    iou: float                        # footprint intersection over union after morphing
    height_ncc: float                 # correlation of the heights after morphing (tie-breaker, reported)


def _params_to_affine(p: np.ndarray, c_t: np.ndarray, c_n: np.ndarray) -> Affine2D:
    axes = rotation_matrix(p[5])
    lin = rotation_matrix(p[0]) @ axes @ np.diag([p[1], p[2]]) @ axes.T
    return Affine2D.about(lin, c_t, c_n + p[3:5])


class _Level:
    """Both footprints (and heights) on one grid, cropped, for cheap repeated scoring."""

    def __init__(self, taught_fp: np.ndarray, new_fp: np.ndarray, taught_h: np.ndarray, new_h: np.ndarray,
                 pitch_mm: float, grid_mm: float):
        f = max(1, round(grid_mm / pitch_mm))
        self.pitch_mm = pitch_mm * f
        self.shift = downsample_shift(pitch_mm, f)
        sigma = max(SMOOTH_MM / self.pitch_mm, 0.3)

        def down(img: np.ndarray) -> np.ndarray:
            return downsample(img, f)

        self.taught = cv2.GaussianBlur(down(taught_fp), (0, 0), sigma)
        self.new = cv2.GaussianBlur(down(new_fp), (0, 0), sigma)
        self.taught_h = down(taught_h)
        self.new_h = down(new_h)
        self.new_area = float(self.new.sum())

    def local(self, t: Affine2D) -> Affine2D:
        return self.shift.inverse().compose(t).compose(self.shift)

    def cost(self, t: Affine2D) -> float:
        warped = warp_soft(self.taught, self.local(t), self.new.shape, self.pitch_mm)
        return float(np.abs(warped - self.new).sum()) / self.new_area

    def iou(self, t: Affine2D) -> float:
        warped = warp_soft(self.taught, self.local(t), self.new.shape, self.pitch_mm) >= 0.5
        new = self.new >= 0.5
        return float(np.count_nonzero(warped & new)) / max(1, np.count_nonzero(warped | new))

    def height_ncc(self, t: Affine2D) -> float:
        warped = warp_soft(self.taught_h, self.local(t), self.new.shape, self.pitch_mm)
        inside = warp_soft(self.taught, self.local(t), self.new.shape, self.pitch_mm) > 0.99
        both = inside & (self.new > 0.99)
        if np.count_nonzero(both) < 16:
            return -1.0
        a, b = warped[both] - warped[both].mean(), self.new_h[both] - self.new_h[both].mean()
        den = math.sqrt(float((a * a).sum()) * float((b * b).sum()))
        return float((a * b).sum()) / den if den > 0 else 0.0


def _pattern_search(level: _Level, p0: np.ndarray, c_t: np.ndarray, c_n: np.ndarray,
                    steps0, final_steps, budget: int) -> tuple[np.ndarray, float]:
    p = p0.astype(np.float64).copy()
    steps = np.array(steps0, dtype=np.float64)
    final = np.array(final_steps, dtype=np.float64)
    best = level.cost(_params_to_affine(p, c_t, c_n))
    evals = 1
    while evals < budget and np.any(steps > final):
        improved = False
        for k in range(len(p)):
            if steps[k] <= final[k]:
                continue
            for sign in (1.0, -1.0):
                q = p.copy()
                q[k] += sign * steps[k]
                c = level.cost(_params_to_affine(q, c_t, c_n))
                evals += 1
                if c < best - 1e-9:
                    p, best, improved = q, c, True
                    break
        if not improved:
            steps = np.where(steps > final, steps * 0.5, steps)
    return p, best


def morph_substrate(taught_mm: np.ndarray, taught_fp: np.ndarray, new_mm: np.ndarray, new_fp: np.ndarray,
                    pitch_mm: float, *, allow_scale: bool = True, what: str = "new substrate") -> Morph:
    """Map the taught substrate (heights + footprint, system frame) onto a new one (same pitch).

    ``allow_scale=False`` fits rotation and shift only (the product profile's morph_substrate = false):
    for rigid substrates, or to keep the taught spacing whatever the new item's size.
    """
    # Scale parameters (sx, sy, axis) are frozen by giving them no step.
    free = np.array([1, 1, 1, 1, 1, 1] if allow_scale else [1, 0, 0, 1, 1, 0], dtype=np.float64)
    margin = round(CROP_MARGIN_MM / pitch_mm)
    rt, ct = bbox_slices(taught_fp, margin)
    rn, cn = bbox_slices(new_fp, margin)
    off_t = np.array([rt.start, ct.start]) * pitch_mm
    off_n = np.array([rn.start, cn.start]) * pitch_mm
    tfp, nfp = taught_fp[rt, ct], new_fp[rn, cn]
    th = filled_heights(taught_mm[rt, ct], tfp, pitch_mm)
    nh = filled_heights(new_mm[rn, cn], nfp, pitch_mm)

    c_t, cov_t = mask_moments_mm(tfp, pitch_mm)
    c_n, cov_n = mask_moments_mm(nfp, pitch_mm)
    lo, hi = SCALE_LIMITS
    area_ratio = np.count_nonzero(nfp) / np.count_nonzero(tfp)
    if not lo**2 <= area_ratio <= hi**2:
        raise MorphError(f"{what}: its area is {area_ratio:.2f} times the taught substrate's: "
                         f"not the taught kind of substrate")

    coarse = _Level(tfp, nfp, th, nh, pitch_mm, COARSE_PITCH_MM)
    scored = []
    for theta in np.arange(0.0, 360.0, COARSE_STEP_DEG):
        r = rotation_matrix(float(theta))
        m = r.T @ cov_n @ r
        sx = float(np.clip(math.sqrt(m[0, 0] / cov_t[0, 0]), lo, hi)) if allow_scale else 1.0
        sy = float(np.clip(math.sqrt(m[1, 1] / cov_t[1, 1]), lo, hi)) if allow_scale else 1.0
        p = np.array([float(theta), sx, sy, 0.0, 0.0, 0.0])
        scored.append((coarse.cost(_params_to_affine(p, c_t, c_n)), p))
    scored.sort(key=lambda s: s[0])
    picked: list[np.ndarray] = []
    for _, p in scored:
        if all(abs(wrap_deg(p[0] - q[0])) > 2.5 * COARSE_STEP_DEG for q in picked):
            picked.append(p)
        if len(picked) == N_CANDIDATES:
            break

    medium = _Level(tfp, nfp, th, nh, pitch_mm, MEDIUM_PITCH_MM)
    refined = []
    for p in picked:
        q, cost = _pattern_search(medium, p, c_t, c_n, free * INITIAL_STEPS, MEDIUM_STEPS,
                                  MEDIUM_EVALUATIONS)
        refined.append((cost, q))
    refined.sort(key=lambda s: s[0])
    # Several coarse starts may climb into one basin: keep each basin once (its best), so a duplicate is
    # never mistaken for a rival turn.
    basins: list[tuple[float, np.ndarray]] = []
    for c, q in refined:
        if all(abs(wrap_deg(float(q[0] - b[1][0]))) > SAME_BASIN_DEG for b in basins):
            basins.append((c, q))
    refined = basins
    best_cost = refined[0][0]
    ties = [(medium.height_ncc(_params_to_affine(q, c_t, c_n)), c, q) for c, q in refined
            if c <= best_cost * (1.0 + TIE_FRACTION) + 1e-3]
    ties.sort(key=lambda s: -s[0])
    decisive = ties[0][0] >= MIN_DECISIVE_NCC and (len(ties) == 1 or ties[0][0] - ties[1][0] >= NCC_MARGIN)
    if not decisive:
        # Neither outline nor heights tell (a bare near-square slice, a symmetric container of freshly drawn
        # lettuce): assume the line loads substrates the way the taught one lay: the smallest turn wins.
        ties.sort(key=lambda s: abs(wrap_deg(float(s[2][0]))))
    p0 = ties[0][2]

    fine = _Level(tfp, nfp, th, nh, pitch_mm, pitch_mm)
    p, _ = _pattern_search(fine, p0, c_t, c_n, free * FINE_STEPS, FINAL_STEPS, FINE_EVALUATIONS)
    t_crop = _params_to_affine(p, c_t, c_n)
    iou = fine.iou(t_crop)
    ncc = fine.height_ncc(t_crop)
    if iou < MIN_IOU:
        raise MorphError(f"{what}: its outline does not match the taught substrate's (overlap {iou:.2f} "
                         f"after the best rotation and scaling, at least {MIN_IOU} needed)")
    if not (lo <= p[1] <= hi and lo <= p[2] <= hi):
        raise MorphError(f"{what}: scales {p[1]:.2f} x {p[2]:.2f} relative to the taught substrate are "
                         f"out of range {lo}..{hi}")
    full = Affine2D.translation(*off_n).compose(t_crop).compose(Affine2D.translation(*(-off_t)))
    return Morph(full, wrap_deg(float(p[0])), float(p[1]), float(p[2]), (float(p[3]), float(p[4])),
                 float(p[5]), iou, ncc)
