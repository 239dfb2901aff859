# Rotational symmetry of a component footprint: circular (0), unique (1) or n-fold, from self-overlap.
"""Detect a footprint's rotational symmetry by comparing it to itself rotated about its centroid.

For each order n in 2..MAX_ORDER the score is |M xor R(360/n) M| / |M| (relative mismatched area, so the
thresholds hold for any size). The rotational spread is the same score at GENERIC_ANGLES_DEG, angles no
order up to MAX_ORDER maps onto itself except a disc; its median says how much the shape changes when
turned at all. A near-disc changes little at every angle (0, no orientation); an order n is accepted when
its score is small both absolutely and relative to the spread, so that the natural irregularity of a
food outline, which raises every score alike, does not hide a real symmetry, and a pixel-scale jag does
not invent one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from appliance.errors import MatchError
from appliance.matching import kernels

MAX_ORDER = 6
# Angles that no symmetry of order <= MAX_ORDER (other than a disc) maps onto itself.
GENERIC_ANGLES_DEG = (25.0, 50.0, 80.0, 110.0, 140.0, 165.0)
# Circular: every generic rotation changes at most this fraction of the area.
DISC_MAX_SPREAD = 0.09
# Order n: its score must be at most this fraction of the area and at most this fraction of the spread.
ORDER_MAX_SCORE = 0.06
ORDER_MAX_REL = 0.4


@dataclass
class SymmetryReport:
    """Scores behind a symmetry decision (all relative mismatched areas)."""

    symmetry: int
    order_scores: dict[int, float]    # n -> |M xor R(360/n) M| / |M|
    spread: float                     # median score at the generic angles
    spread_max: float                 # largest score at the generic angles


def _rotation_score(mask: np.ndarray, ci: float, cj: float, theta_deg: float, area: int) -> float:
    n = kernels.mismatch_count(mask, ci, cj, math.radians(theta_deg), 1.0, ci, cj, mask, area,
                               kernels.NO_UNKNOWN)
    return float(n) / float(area)


def symmetry_report(mask: np.ndarray) -> SymmetryReport:
    """Scores for every order and the rotational spread, with the decision."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise MatchError(f"symmetry: mask must be 2-D, got shape {m.shape}")
    m = np.ascontiguousarray(m.astype(bool, copy=False))
    if not m.any():
        raise MatchError("symmetry: mask is empty")
    ii, jj = np.nonzero(m)
    ci, cj = float(ii.mean()), float(jj.mean())
    area = int(ii.size)
    orders = {n: _rotation_score(m, ci, cj, 360.0 / n, area) for n in range(2, MAX_ORDER + 1)}
    generic = [_rotation_score(m, ci, cj, a, area) for a in GENERIC_ANGLES_DEG]
    spread = float(np.median(generic))
    spread_max = float(max(generic))
    if spread_max <= DISC_MAX_SPREAD:
        sym = 0
    else:
        ok = {n for n, s in orders.items() if s <= ORDER_MAX_SCORE and s <= ORDER_MAX_REL * spread}
        # An order counts only with all its divisors (a square's 4-fold implies 2-fold).
        valid = [n for n in ok if all(d in ok for d in range(2, n) if n % d == 0)]
        sym = max(valid) if valid else 1
    return SymmetryReport(symmetry=sym, order_scores=orders, spread=spread, spread_max=spread_max)


def detect_symmetry(mask: np.ndarray) -> int:
    """0 circular (no orientation), 1 unique orientation, n >= 2 n-fold."""
    return symmetry_report(mask).symmetry
