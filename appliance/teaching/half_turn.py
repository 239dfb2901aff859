# A one-fold component's half-turn: decided by its heights at teaching, kept from the template when planning.
"""The half-turn of a component with a unique orientation (symmetry 1).

A leaf's outline differs from its own half-turn by a few per cent of its area, about what a natural outline
varies by, so the matcher's fit of the outline alone may take the component turned 180 degrees. Its heights
tell the turns apart far better: a cupped blade is high at its rim and low along its rib, a stalk rises at one
end only, a tip is thinner than the base. At teaching both turns of the outline's fit are compared with the
stage's difference surface (the heights the component added) by the component scan's heights rendered at each
(``decide_half_turn``); the turn whose heights fit better is taught, and where neither fits clearly better
(HALF_TURN_TIE) the turn is recorded as ambiguous. A plan matches the component to the taught hole carried
onto the new substrate: that hole is the taught one, so a plan's fit turned by more than a quarter turn from
the taught turn is the outline's ambiguity, not a different layout, and the plan keeps the taught half
(``keep_taught_half``) and reports both turns.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from appliance.matching.api import DEFAULT_MAX_SCALE_CHANGE, ComponentModel, MatchResult, normalise_theta_deg
from appliance.matching.improved_search import polish
from appliance.matching.model import build_problem
from appliance.teaching.geometry import (
    Affine2D,
    bbox_slices,
    disc_kernel,
    rotation_matrix,
    warp_heights,
    wrap_deg,
)
from appliance.teaching.template import LearnedComponent

# The other turn's mean height mismatch within this fraction of the taken one's: the heights do not decide.
HALF_TURN_TIE = 0.05
HALF_TURN_TIE_MM = 0.005        # ... or within this much (mm)
HEIGHT_REACH_MM = 3.0           # heights are compared this far around the hole (a stalk below the height cut)
HEIGHT_CLIP_MM = 10.0           # a pixel's mismatch counts at most this much (a neighbour's edge, a glitch)
COMPONENT_MARGIN_MM = 4.0       # the component scan's heights kept around its footprint
QUARTER_TURN_DEG = 90.0


@dataclass(frozen=True)
class TurnDecision:
    """How a one-fold component's turn was decided: the one taken, the half-turn against it, and by what."""

    taken_deg: float
    alternative_deg: float
    decided_by: str                 # "heights", "outline" (heights unavailable) or "taught" (a plan)
    ambiguous: bool                 # neither turn fits clearly better
    taken_mm: float = math.nan      # mean height mismatch at each turn (teaching)
    alternative_mm: float = math.nan

    def to_json(self) -> dict[str, Any]:
        """The same keys as the substrate's orientation: candidates 2 where the turn stays ambiguous."""
        out: dict[str, Any] = {"candidates": 2 if self.ambiguous else 1,
                               "taken_deg": round(self.taken_deg, 3),
                               "alternatives_deg": [round(self.alternative_deg, 3)],
                               "decided_by": self.decided_by}
        if math.isfinite(self.taken_mm) and math.isfinite(self.alternative_mm):
            out["height_mismatch_mm"] = [round(self.taken_mm, 4), round(self.alternative_mm, 4)]
        return out


def taught_ambiguous(source: dict[str, Any], stage: int) -> bool:
    """Whether teaching left stage ``stage``'s half-turn ambiguous (its template's source record)."""
    rec = source.get("half_turns", {})
    d = rec.get(str(stage)) if isinstance(rec, dict) else None
    return isinstance(d, dict) and int(d.get("candidates", 1)) > 1


def component_pose(ref_xy_mm: tuple[float, float], x_mm: float, y_mm: float, theta_deg: float,
                   scale: float = 1.0) -> Affine2D:
    """Component scan frame -> hole frame: the reference point to (x_mm, y_mm), turned and sized."""
    return Affine2D.about(float(scale) * rotation_matrix(theta_deg), np.asarray(ref_xy_mm, float),
                          np.array([x_mm, y_mm]))


def component_heights(height_mm: np.ndarray, learned: LearnedComponent) -> tuple[np.ndarray, np.ndarray]:
    """The component scan's heights (system frame) around the learned footprint (belt level 0 where nothing
    was measured outside it) and the crop's pixel (0, 0) in the scan frame, mm."""
    pitch_mm = learned.pitch_mm
    r0, c0 = (round(v / pitch_mm) for v in learned.origin_mm)
    footprint = np.zeros(height_mm.shape, bool)
    h, w = learned.mask.shape
    footprint[r0:r0 + h, c0:c0 + w] = learned.mask[:height_mm.shape[0] - r0, :height_mm.shape[1] - c0]
    rows, cols = bbox_slices(footprint, round(COMPONENT_MARGIN_MM / pitch_mm))
    crop = np.array(height_mm[rows, cols], dtype=np.float32)
    crop[~np.isfinite(crop) & ~footprint[rows, cols]] = 0.0
    return crop, np.array([rows.start * pitch_mm, cols.start * pitch_mm])


def height_mismatch_mm(heights: np.ndarray, origin_mm: np.ndarray, pose: Affine2D, diff_mm: np.ndarray,
                       region: np.ndarray, pitch_mm: float) -> float:
    """Mean |difference surface - component heights placed by ``pose``| over ``region`` (both measured)."""
    placed = warp_heights(heights, pose.compose(Affine2D.translation(*origin_mm)), diff_mm.shape, pitch_mm)
    m = region & np.isfinite(placed) & np.isfinite(diff_mm)
    if not m.any():
        return math.inf
    return float(np.mean(np.minimum(np.abs(diff_mm[m] - placed[m]), HEIGHT_CLIP_MM)))


def _turned(model: ComponentModel, res: MatchResult, hole: np.ndarray, unknown: np.ndarray | None,
            pitch_mm: float) -> MatchResult:
    """``res`` turned by half a turn about the reference point, with its exact outline mismatch."""
    prob = build_problem(model, hole, pitch_mm, 0.0, unknown)
    theta = wrap_deg(res.theta_deg + 180.0)
    n = prob.mismatch(math.radians(theta), res.scale, res.x_mm / pitch_mm - prob.off_i,
                      res.y_mm / pitch_mm - prob.off_j)
    return dataclasses.replace(res, theta_deg=normalise_theta_deg(theta, model.symmetry), residual_px=n,
                               residual_frac=n / prob.hole_area)


def decide_half_turn(model: ComponentModel, res: MatchResult, hole: np.ndarray, diff_mm: np.ndarray,
                     heights: np.ndarray, heights_origin_mm: np.ndarray, ref_xy_mm: tuple[float, float],
                     pitch_mm: float, unknown: np.ndarray | None = None) -> tuple[MatchResult, TurnDecision]:
    """The outline's fit ``res`` of a one-fold component or its half-turn, whichever the component's heights
    (``heights``, its scan's crop at ``heights_origin_mm``; ``ref_xy_mm`` its reference point in the scan's
    frame) fit the stage's difference surface ``diff_mm`` (the hole's frame) better."""
    other = _turned(model, res, hole, unknown, pitch_mm)
    region = cv2.dilate(hole.astype(np.uint8), disc_kernel(round(HEIGHT_REACH_MM / pitch_mm))).astype(bool)
    costs = [height_mismatch_mm(heights, heights_origin_mm,
                                component_pose(ref_xy_mm, r.x_mm, r.y_mm, r.theta_deg, r.scale), diff_mm,
                                region, pitch_mm) for r in (res, other)]
    if not all(math.isfinite(c) for c in costs):
        return res, TurnDecision(res.theta_deg, other.theta_deg, "outline", True)
    first = costs[1] < costs[0]
    taken, alt = (other, res) if first else (res, other)
    c_taken, c_alt = (costs[1], costs[0]) if first else (costs[0], costs[1])
    ambiguous = c_alt - c_taken < max(HALF_TURN_TIE * c_taken, HALF_TURN_TIE_MM)
    return taken, TurnDecision(taken.theta_deg, alt.theta_deg, "heights", ambiguous, c_taken, c_alt)


def keep_taught_half(model: ComponentModel, res: MatchResult, mapped_theta_deg: float, hole: np.ndarray,
                     unknown: np.ndarray | None, pitch_mm: float, ambiguous: bool = False,
                     ) -> tuple[MatchResult, TurnDecision | None]:
    """A plan's fit of a one-fold component, turned back by half a turn when the outline took it more than a
    quarter turn from the taught turn carried onto the new substrate (``mapped_theta_deg``); the decision
    when it was, or when teaching left the half-turn ``ambiguous`` (None: the fit kept the taught half of a
    turn teaching decided)."""
    if abs(wrap_deg(res.theta_deg - mapped_theta_deg)) <= QUARTER_TURN_DEG:
        if ambiguous:
            other_deg = normalise_theta_deg(res.theta_deg + 180.0, 1)
            return res, TurnDecision(res.theta_deg, other_deg, "taught", True)
        return res, None
    turned = _turned(model, res, hole, unknown, pitch_mm)
    # The outline's best fit on the taught half, from the half-turn of the fit it took.
    prob = build_problem(model, hole, pitch_mm, DEFAULT_MAX_SCALE_CHANGE, unknown)
    back = polish(prob, turned.theta_deg, turned.scale, turned.x_mm, turned.y_mm)
    if (abs(wrap_deg(back.theta_deg - turned.theta_deg)) > QUARTER_TURN_DEG
            or back.residual_px > turned.residual_px):
        back = turned
    return dataclasses.replace(back, method=res.method), TurnDecision(back.theta_deg, res.theta_deg, "taught",
                                                                      ambiguous)
