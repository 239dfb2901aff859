# The paper's Table 1 placement scores (0-8) from boolean footprint rasters: pure rules, no frames, no I/O.
"""Table 1 scoring (paper, Section 4.1).

=====  ==========================================================================
Score  Component placement (Table 1)
=====  ==========================================================================
0      Completely off substrate
1      Less than 50 % of component on substrate
2      Greater than 50 % of component on substrate
3      100 % of component area on substrate, none on target
4      Less than 50 % of component area on target
5      More than 50 % of component on target but visibly off target
6      Small overlap with another component or over the edge of the substrate
7      Very good match, error only detected with respect to substrate edges or other components
8      Visually perfect; exact placement with respect to substrate edges and other components
=====  ==========================================================================

"Errors resulting from components crossing the substrate boundary are always considered worse than other
errors. Thus, where two scores are potentially applicable, the lower of them is awarded." Here every rule is
evaluated on its own, each that applies proposes a score, and the lowest proposal is awarded; every proposal
is kept as a textual note (the paper's "reasons for a particular score"). A crossing of more than
``small_crossing_frac`` of the component's area proposes 2, 1 or 0 by the fraction still on the substrate,
which is below any target error (3-5): so the same displacement scores lower when it crosses the edge
(Figure 4). A small crossing proposes 6, like a small overlap.

The words "visibly off target", "small overlap" and "visually perfect" become numbers in Table1Thresholds,
derived from Table 3 (see the comments there).

All masks share one raster at ``pitch_mm``; which frame that raster is in does not matter. Crossing and
overlap are counted beyond what the target footprint itself has: a component taught hanging over the edge or
lying across another is not marked down for being where it was taught, and a neighbour that lands on a
well placed component is blamed on the neighbour (its own target does not cover the shared area).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from appliance.errors import ApplianceError

N_SCORES = 9
MAX_SCORE = 8

STATUS_PLACED = "placed"
STATUS_DROPPED = "dropped"
STATUS_MISSING = "missing"
DROPPED_REASON = "dropped by the gripper"
MISSING_REASON = "not found in inspection scan"


class ScoringError(ApplianceError):
    """Scoring got unusable input (empty or mismatched masks, bad thresholds, a missing rotation error)."""


@dataclass(frozen=True)
class Table1Thresholds:
    """Numeric readings of Table 1's visual words. Fractions are of the component's own footprint area."""

    # Score 8, "visually perfect": Table 3 puts the mean error of components scored 8 at 0.80 mm (A) and
    # 0.60 mm (B); 1 mm sits just above both, below the 1.96 mm of a score of 7.
    perfect_pos_mm: float = 1.0
    # ... and for oriented components: the control tests' mean rotation errors were 2.5-3.3 deg (Table 2).
    perfect_rot_deg: float = 3.0
    # Score 7, "very good match": Table 3 has 1.96 mm (A) and 3.01 mm (B) for a score of 7.
    good_pos_mm: float = 3.0
    good_rot_deg: float = 8.0
    # Score 5, "visibly off target": Section 5's 'looks right' limit of about 5 mm. Between good and visible
    # a component is noticeably but acceptably off, which Table 3 scores 6 (3.18 mm A, 2.77 mm B).
    visible_pos_mm: float = 5.0
    # Table 2, B test (i): rotation errors up to 10 deg and no score below 6; 15 deg is B's control maximum.
    visible_rot_deg: float = 15.0
    # Score 6, "small overlap with another component": Table 3 B scores 6 at 2.77 mm mean error, i.e. the
    # overlaps marked down were those of a couple of mm at the rim of a 25-40 mm slice, ~10 % of its area.
    small_overlap_frac: float = 0.10
    # Score 6, "over the edge of the substrate": a sliver; beyond it the crossing scores 2 or lower.
    small_crossing_frac: float = 0.05
    # Below these an overlap or crossing is not seen (about 1 mm at the rim of a 35 mm disc; a pixel ring of
    # rasterisation along an outline is well below it).
    detect_overlap_frac: float = 0.01
    detect_crossing_frac: float = 0.01
    # "none on target" and "completely off substrate" allow a few touching pixels.
    none_on_target_frac: float = 0.01
    off_substrate_frac: float = 0.01

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ScoringError(f"Table1Thresholds.{f.name} must be a finite number >= 0, got {v!r}")
        chains = (("perfect_pos_mm", "good_pos_mm", "visible_pos_mm"),
                  ("perfect_rot_deg", "good_rot_deg", "visible_rot_deg"),
                  ("detect_overlap_frac", "small_overlap_frac"),
                  ("detect_crossing_frac", "small_crossing_frac"))
        for chain in chains:
            vals = [getattr(self, n) for n in chain]
            if vals != sorted(vals):
                raise ScoringError("Table1Thresholds: need " + " <= ".join(chain) + f", got {vals}")
        for n in ("small_overlap_frac", "small_crossing_frac", "none_on_target_frac", "off_substrate_frac"):
            if getattr(self, n) >= 0.5:
                raise ScoringError(f"Table1Thresholds.{n} must be below 0.5, got {getattr(self, n)}")

    def to_json(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


DEFAULT_THRESHOLDS = Table1Thresholds()


@dataclass(frozen=True)
class ScoreResult:
    """One component's score and the measurements behind it (fractions of its footprint area)."""

    score: int
    reasons: list[str]                  # every rule that applied, lowest score first; reasons[0] decided
    status: str = STATUS_PLACED         # placed | dropped | missing
    area_mm2: float | None = None
    on_substrate_frac: float | None = None
    crossing_frac: float | None = None  # off the substrate beyond the target's own overhang
    on_target_frac: float | None = None
    overlap_frac: float | None = None   # on other components beyond the target's own overlap
    pos_err_mm: float | None = None
    rot_err_deg: float | None = None    # modulo the symmetry; None where orientation does not matter

    @classmethod
    def dropped(cls, reason: str = DROPPED_REASON) -> ScoreResult:
        """A component the gripper lost: 0, as in the paper."""
        return cls(0, [reason], STATUS_DROPPED)

    @classmethod
    def missing(cls, reason: str = MISSING_REASON) -> ScoreResult:
        """A component that should be there and is not (fell off on the way): 0."""
        return cls(0, [reason], STATUS_MISSING)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"score": self.score, "reasons": list(self.reasons), "status": self.status}
        for name in ("area_mm2", "on_substrate_frac", "crossing_frac", "on_target_frac", "overlap_frac",
                     "pos_err_mm", "rot_err_deg"):
            v = getattr(self, name)
            out[name] = None if v is None else round(float(v), 4)
        return out


def _mask(m: Any, name: str, shape: tuple[int, ...] | None) -> np.ndarray:
    a = np.asarray(m)
    if a.ndim != 2:
        raise ScoringError(f"{name} must be a 2-D boolean mask, got shape {a.shape}")
    if a.dtype != np.bool_:
        raise ScoringError(f"{name} must be a boolean mask, got dtype {a.dtype}")
    if shape is not None and a.shape != shape:
        raise ScoringError(f"{name} has shape {a.shape}, the component's raster is {shape}")
    return a


def _centroid_px(m: np.ndarray) -> np.ndarray:
    ii, jj = np.nonzero(m)
    return np.array([ii.mean(), jj.mean()])


def _axis_deg(m: np.ndarray) -> float:
    ii, jj = np.nonzero(m)
    di, dj = ii - ii.mean(), jj - jj.mean()
    sii, sjj, sij = float(di @ di), float(dj @ dj), float(di @ dj)
    return 0.5 * math.degrees(math.atan2(2.0 * sij, sii - sjj))


def axis_error_deg(a_deg: float, b_deg: float, symmetry: int) -> float:
    """Smallest |a - b| modulo 360 / symmetry (0 for a circular component)."""
    if symmetry <= 0:
        return 0.0
    period = 360.0 / symmetry
    d = math.fmod(abs(a_deg - b_deg), period)
    return min(d, period - d)


def mask_errors(component: np.ndarray, target: np.ndarray, pitch_mm: float, symmetry: int | None,
                ) -> tuple[float, float | None]:
    """(position error mm, rotation error deg or None) from two footprints on one raster.

    Position: distance between the footprint centroids. Rotation: between the principal axes, modulo 180,
    for symmetry 2 only; None for circular components (0) or when symmetry is None. Other orders cannot be
    read from second moments: the caller must measure them (ScoringError).
    """
    pos = float(np.hypot(*(_centroid_px(component) - _centroid_px(target)))) * pitch_mm
    if symmetry is None or symmetry == 0:
        return pos, None
    if symmetry != 2:
        raise ScoringError(f"the rotation error of a component of symmetry {symmetry} cannot be read from "
                           f"its footprint's second moments: pass rot_err_deg")
    return pos, axis_error_deg(_axis_deg(component), _axis_deg(target), 2)


def score_component(component: np.ndarray | None, target: np.ndarray | None, substrate: np.ndarray | None,
                    others: Sequence[np.ndarray] = (), *, pitch_mm: float, pos_err_mm: float | None = None,
                    rot_err_deg: float | None = None, symmetry: int | None = None, dropped: bool = False,
                    thresholds: Table1Thresholds = DEFAULT_THRESHOLDS) -> ScoreResult:
    """Score one placed component by Table 1 (see the module doc for the rules).

    component, target, substrate, others: boolean masks on one raster at ``pitch_mm`` (mm per pixel); the
    target is the component's own shape at its target pose. pos_err_mm / rot_err_deg: measured errors; when
    not given they are read from the masks (``mask_errors``; ``symmetry`` says how, None = orientation is not
    judged). dropped: the gripper lost the component (score 0; masks may then be None).
    """
    if dropped:
        return ScoreResult.dropped()
    if not (isinstance(pitch_mm, int | float) and math.isfinite(pitch_mm) and pitch_mm > 0):
        raise ScoringError(f"pitch_mm must be a positive number, got {pitch_mm!r}")
    if not isinstance(thresholds, Table1Thresholds):
        raise ScoringError(f"thresholds must be a Table1Thresholds, got {type(thresholds).__name__}")
    if component is None or target is None or substrate is None:
        raise ScoringError("component, target and substrate masks are needed unless the component was "
                           "dropped")
    c = _mask(component, "component", None)
    t = _mask(target, "target", c.shape)
    s = _mask(substrate, "substrate", c.shape)
    others_m = [_mask(o, f"others[{k}]", c.shape) for k, o in enumerate(others)]
    area = int(np.count_nonzero(c))
    if area == 0:
        raise ScoringError("component mask is empty: a component that is not there is dropped or missing")
    if not t.any():
        raise ScoringError("target mask is empty (the target pose lies outside the raster?)")

    if pos_err_mm is None:
        pos_err_mm, _ = mask_errors(c, t, float(pitch_mm), None)
    if rot_err_deg is None and symmetry not in (None, 0):
        _, rot_err_deg = mask_errors(c, t, float(pitch_mm), symmetry)
    pos = float(pos_err_mm)
    rot = None if rot_err_deg is None or symmetry == 0 else abs(float(rot_err_deg))
    if not math.isfinite(pos) or pos < 0 or (rot is not None and not math.isfinite(rot)):
        raise ScoringError(f"errors must be finite and pos_err_mm >= 0, got {pos_err_mm!r}, {rot_err_deg!r}")

    on_sub = np.count_nonzero(c & s) / area
    off_target_own = np.count_nonzero(t & ~s)
    crossing = max(0, (area - np.count_nonzero(c & s)) - off_target_own) / area
    on_target = np.count_nonzero(c & t) / area
    overlap = 0.0
    if others_m:
        union = np.logical_or.reduce(others_m)
        overlap = max(0, np.count_nonzero(c & union) - np.count_nonzero(t & union)) / area

    th = thresholds
    proposals: list[tuple[int, str]] = []
    # Substrate: crossing the boundary outranks every other error.
    if on_sub <= th.off_substrate_frac:
        proposals.append((0, f"completely off the substrate ({on_sub:.0%} on it)"))
    elif crossing > th.small_crossing_frac:
        lvl = 1 if on_sub < 0.5 else 2
        side = "less" if lvl == 1 else "more"
        proposals.append((lvl, f"{crossing:.0%} over the substrate edge, {side} than half on the substrate "
                               f"({on_sub:.0%})"))
    elif crossing > th.detect_crossing_frac:
        proposals.append((6, f"slightly over the substrate edge ({crossing:.1%} of its area)"))
    # Target.
    err = f"{pos:.1f} mm" + ("" if rot is None else f", {rot:.1f} deg")
    if on_target <= th.none_on_target_frac:
        proposals.append((3, f"none on target ({err} off)"))
    elif on_target < 0.5:
        proposals.append((4, f"less than half on target ({on_target:.0%}; {err} off)"))
    elif pos > th.visible_pos_mm or (rot is not None and rot > th.visible_rot_deg):
        proposals.append((5, f"visibly off target ({err}; {on_target:.0%} on target)"))
    elif pos > th.good_pos_mm or (rot is not None and rot > th.good_rot_deg):
        proposals.append((6, f"noticeably off target ({err}), within the 'looks right' limit"))
    elif pos > th.perfect_pos_mm or (rot is not None and rot > th.perfect_rot_deg):
        proposals.append((7, f"very good match, small error ({err})"))
    # Other components.
    if overlap > th.small_overlap_frac:
        proposals.append((5, f"overlaps other components by {overlap:.0%} of its area"))
    elif overlap > th.detect_overlap_frac:
        proposals.append((6, f"small overlap with another component ({overlap:.1%} of its area)"))
    if not proposals:
        proposals.append((MAX_SCORE, f"visually perfect ({err})"))
    proposals.sort(key=lambda p: p[0])
    return ScoreResult(
        score=proposals[0][0], reasons=[f"{r} [{k}]" for k, r in proposals], status=STATUS_PLACED,
        area_mm2=area * float(pitch_mm) ** 2, on_substrate_frac=float(on_sub), crossing_frac=float(crossing),
        on_target_frac=float(on_target), overlap_frac=float(overlap), pos_err_mm=pos, rot_err_deg=rot)


@dataclass(frozen=True)
class ScoreSummary:
    """A Table 2 row's scoring columns over any number of components (of one or many assemblies)."""

    n: int
    counts: list[int] = field(default_factory=lambda: [0] * N_SCORES)   # components per score 0..8
    dropped: int = 0
    missing: int = 0
    pos_err_mean_mm: float | None = None    # over placed components
    pos_err_max_mm: float | None = None
    rot_err_mean_deg: float | None = None   # over placed oriented components; None if there are none
    rot_err_max_deg: float | None = None

    def fraction_at_least(self, score: int) -> float:
        """Share of all components scoring ``score`` or better (0 when there are none)."""
        return sum(self.counts[score:]) / self.n if self.n else 0.0

    def to_json(self) -> dict[str, Any]:
        def r(v: float | None) -> float | None:
            return None if v is None else round(v, 4)

        return {"n": self.n, "scores": list(self.counts), "dropped": self.dropped, "missing": self.missing,
                "pos_err_mean_mm": r(self.pos_err_mean_mm), "pos_err_max_mm": r(self.pos_err_max_mm),
                "rot_err_mean_deg": r(self.rot_err_mean_deg), "rot_err_max_deg": r(self.rot_err_max_deg)}


def summarise(results: Iterable[ScoreResult]) -> ScoreSummary:
    """Counts per score and error statistics (dropped and missing components count as 0, carry no error)."""
    res = list(results)
    counts = [0] * N_SCORES
    for r in res:
        if not (isinstance(r, ScoreResult) and 0 <= r.score <= MAX_SCORE):
            raise ScoringError(f"summarise: expected ScoreResults with scores 0..8, got {r!r}")
        counts[r.score] += 1
    pos = [r.pos_err_mm for r in res if r.pos_err_mm is not None]
    rot = [r.rot_err_deg for r in res if r.rot_err_deg is not None]
    return ScoreSummary(
        n=len(res), counts=counts, dropped=sum(r.status == STATUS_DROPPED for r in res),
        missing=sum(r.status == STATUS_MISSING for r in res),
        pos_err_mean_mm=float(np.mean(pos)) if pos else None, pos_err_max_mm=max(pos) if pos else None,
        rot_err_mean_deg=float(np.mean(rot)) if rot else None, rot_err_max_deg=max(rot) if rot else None)
