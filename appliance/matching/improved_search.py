# The improved search: coarse correlation over the symmetry's angle range, several starts, sub-pixel refining.
"""A search that is more accurate than the paper's and no slower.

1. Coarse stage, on both images block-averaged so the component is about COARSE_TARGET_PX across: for each
   angle of a grid over the symmetry's fundamental range (one angle for a disc, 180 degrees for two-fold,
   360 for a unique orientation), the best translation in a window around centroid registration from a
   windowed correlation, |H - T_t|^2 = |H|^2 + |T|^2 - 2 (H corr T)(t). Scale starts at 1, not at the
   area ratio: a hole with something attached (a neighbour's edge, crumbs) has a misleading area, and
   starting from the ratio then fits a swollen component between the hole and the extra part.
2. Starts: the lowest local minima over the (circular) angle grid, so that a wrong first guess, the local
   minima that gave the paper its few score-5 placements, does not decide the result.
3. Refinement on the soft cost (bilinear rendering of the lightly blurred component, smooth in the pose):
   integer then sub-pixel translation from parabolic fits
   of the cost at the four neighbouring shifts, sub-degree angle from parabolic fits over shrinking
   brackets (3, 1, 0.3 degrees), and scale by the same 1-D fit. Every start runs the coarser levels on
   images reduced so the component is about MID_TARGET_PX across; the best continues at full resolution.
4. For an n-fold component, its turned copies (theta + k 360/n) are polished at the finest level too:
   a real raster is only nearly symmetric and a turned copy can fit a little better.
The exact mismatch (pixels) at the final pose is reported as the residual.
"""
from __future__ import annotations

import functools
import math
import time

import numpy as np

from appliance.matching import kernels
from appliance.matching.model import MatchResult, Problem, fundamental_period_deg

# The coarse stage works on images downsampled so the component is about this many pixels across.
COARSE_TARGET_PX = 16.0
# The starts are compared on images reduced so the component is about this many pixels across (full
# resolution for components below about 1.5 times this); only the best start is refined at full resolution.
MID_TARGET_PX = 40.0
# Coarse angle grid step.
COARSE_STEP_DEG = 10.0
# Translation window (coarse pixels, each side) around centroid registration, as a fraction of the size.
COARSE_WINDOW_FRAC = 0.15
COARSE_WINDOW_MIN_PX = 2
N_STARTS = 3
# Refinement levels: angle bracket (deg) and scale bracket per level. On a reduced mid level all starts
# run every level but the finest; at full resolution (small components) they share SHARED_LEVELS.
ANGLE_BRACKETS_DEG = (3.0, 1.0, 0.3)
SCALE_BRACKETS = (0.0, 0.015, 0.005)
SHARED_LEVELS = 1
# Finest levels re-run on the turned copies of an n-fold component.
SYMMETRIC_COPY_LEVELS = 1
# Integer moves allowed per translation refinement before giving up (guards against a drifting start).
MAX_TRANSLATION_MOVES = 8
SUBPIXEL_ITERATIONS = 2


class _Level:
    """Soft-cost evaluations on one resolution level of the problem, counted.

    Level pixel coordinates relate to full-resolution ones by t_full = k * t_level + (k - 1) / 2.
    """

    def __init__(self, field: np.ndarray, fref_i: float, fref_j: float, hole: np.ndarray, k: int,
                 unknown: np.ndarray | None = None) -> None:
        self.field, self.fref_i, self.fref_j, self.hole, self.k = field, fref_i, fref_j, hole, k
        # float32, the hole's shape: the share of each pixel nobody saw (NO_UNKNOWN_F: every pixel seen)
        self.unknown = kernels.NO_UNKNOWN_F if unknown is None else unknown
        flat = hole.ravel()
        self.hole_sq = float(np.dot(flat, flat))  # same dtype on both sides keeps numpy on its fast path
        self.buf = np.zeros((3, 3), dtype=np.float64)
        self.n = 0

    @classmethod
    def full(cls, prob: Problem) -> _Level:
        return cls(prob.field, prob.fref_i, prob.fref_j, prob.hole_f, 1, prob.unknown_f)

    @classmethod
    def reduced(cls, prob: Problem, k: int) -> _Level:
        """Both images block-averaged by k (the component before padding, so the pad stays zero)."""
        half = (k - 1) / 2.0
        hole = _reduce(prob.hole_f, k)
        comp = _reduce(prob.comp.astype(np.float32), k)
        unknown = None if prob.unknown_f is None else _reduce(prob.unknown_f, k)
        pad = kernels.FIELD_PAD_PX
        return cls(kernels.pad_field(comp), (prob.cref_i - half) / k + pad, (prob.cref_j - half) / k + pad,
                   hole, k, unknown)

    def to_level(self, t_full: float) -> float:
        return (t_full - (self.k - 1) / 2.0) / self.k

    def to_full(self, t_level: float) -> float:
        return t_level * self.k + (self.k - 1) / 2.0

    def cost(self, theta_deg: float, scale: float, ti: float, tj: float) -> float:
        self.n += 1
        return float(kernels.soft_cost(self.field, self.fref_i, self.fref_j, math.radians(theta_deg),
                                       float(scale), float(ti), float(tj), self.hole, self.hole_sq,
                                       self.unknown))

    def shifts(self, theta_deg: float, scale: float, ti: float, tj: float, radius: int,
               cross: bool = False) -> np.ndarray:
        out = self.buf if radius == 1 else np.zeros((2 * radius + 1, 2 * radius + 1), dtype=np.float64)
        kernels.soft_cost_shifts(self.field, self.fref_i, self.fref_j, math.radians(theta_deg), float(scale),
                                 float(ti), float(tj), self.hole, self.hole_sq, radius, cross, out,
                                 self.unknown)
        self.n += 4 * radius + 1 if cross else out.size
        return out

    def refine_translation(self, theta, scale, ti, tj, n_sub=SUBPIXEL_ITERATIONS):
        """Moves on the 4-neighbourhood until the centre is lowest, then parabolic sub-pixel steps.

        Returns (cost at the returned translation, ti, tj).
        """
        moves = 0
        sub = 0
        while True:
            c = self.shifts(theta, scale, ti, tj, 1, cross=True)
            k = int(np.argmin(c))
            if k != 4 and moves < MAX_TRANSLATION_MOVES:
                ti += k // 3 - 1
                tj += k % 3 - 1
                moves += 1
                continue
            if sub >= n_sub:
                return float(c[1, 1]), ti, tj
            di = _parabola_offset(c[0, 1], c[1, 1], c[2, 1])
            dj = _parabola_offset(c[1, 0], c[1, 1], c[1, 2])
            if abs(di) < 0.02 and abs(dj) < 0.02:
                return float(c[1, 1]), ti, tj
            ti += di
            tj += dj
            sub += 1


def _reduce(img: np.ndarray, k: int) -> np.ndarray:
    out = np.zeros(((img.shape[0] + k - 1) // k, (img.shape[1] + k - 1) // k), dtype=np.float32)
    kernels.block_mean(img, k, 0, 0, out)
    return out


def _parabola_offset(c_minus: float, c_0: float, c_plus: float) -> float:
    """Vertex of the parabola through (-1, c_minus), (0, c_0), (1, c_plus), clipped to [-0.5, 0.5]."""
    curv = c_minus - 2.0 * c_0 + c_plus
    if curv <= 1e-12:
        return 0.0
    return max(-0.5, min(0.5, 0.5 * (c_minus - c_plus) / curv))


def _line_search(f, x0: float, f0: float, delta: float, lo: float, hi: float, max_moves: int = 6):
    """1-D bracket search: walk downhill by delta, then take the parabolic vertex if it is lower."""
    x, fx = x0, f0
    f_minus = f(x - delta) if x - delta >= lo else math.inf
    f_plus = f(x + delta) if x + delta <= hi else math.inf
    moves = 0
    while min(f_minus, f_plus) < fx and moves < max_moves:
        if f_minus < f_plus:
            x, f_plus, fx = x - delta, fx, f_minus
            f_minus = f(x - delta) if x - delta >= lo else math.inf
        else:
            x, f_minus, fx = x + delta, fx, f_plus
            f_plus = f(x + delta) if x + delta <= hi else math.inf
        moves += 1
    if math.isfinite(f_minus) and math.isfinite(f_plus):
        off = _parabola_offset(f_minus, fx, f_plus) * delta
        if abs(off) > 1e-3 * delta:
            f_v = f(x + off)
            if f_v < fx:
                return x + off, f_v
    return x, fx


class _Start:
    __slots__ = ("cost", "scale", "theta", "ti", "tj")

    def __init__(self, cost, theta, scale, ti, tj):
        self.cost, self.theta, self.scale, self.ti, self.tj = cost, theta, scale, ti, tj


def _coarse_stage(prob: Problem, angles_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Best coarse cost and translation (full-resolution pixels) for every angle of the grid, at scale 1."""
    k = max(1, round(prob.comp_size_px / COARSE_TARGET_PX))
    half = (k - 1) / 2.0
    hc = np.zeros(((prob.hole.shape[0] + k - 1) // k, (prob.hole.shape[1] + k - 1) // k), dtype=np.float32)
    kernels.block_mean(prob.hole_f, k, 0, 0, hc)
    fc = np.zeros(((prob.comp.shape[0] + k - 1) // k, (prob.comp.shape[1] + k - 1) // k), dtype=np.float32)
    kernels.block_mean(prob.comp.astype(np.float32), k, 0, 0, fc)
    fc = kernels.pad_field(fc)
    hc_sq = float(np.dot(hc.ravel(), hc.ravel()))
    pad = kernels.FIELD_PAD_PX
    cref_i, cref_j = (prob.cref_i - half) / k + pad, (prob.cref_j - half) / k + pad
    t0_i, t0_j = (prob.hole_ci - half) / k, (prob.hole_cj - half) / k
    radius = max(COARSE_WINDOW_MIN_PX, math.ceil(COARSE_WINDOW_FRAC * prob.comp_size_px / k))
    out = np.zeros((2 * radius + 1, 2 * radius + 1), dtype=np.float64)
    costs = np.empty(angles_deg.size)
    t_fine = np.empty((angles_deg.size, 2))
    uc = kernels.NO_UNKNOWN_F
    if prob.unknown_f is not None:
        uc = np.zeros(hc.shape, dtype=np.float32)
        kernels.block_mean(prob.unknown_f, k, 0, 0, uc)
    for n, theta in enumerate(angles_deg):
        kernels.soft_cost_shifts(fc, cref_i, cref_j, math.radians(float(theta)), 1.0, t0_i, t0_j, hc, hc_sq,
                                 radius, False, out, uc)
        a = int(np.argmin(out))
        costs[n] = out.flat[a]
        t_fine[n, 0] = (t0_i + a // out.shape[1] - radius) * k + half
        t_fine[n, 1] = (t0_j + a % out.shape[1] - radius) * k + half
    return costs, t_fine, angles_deg.size * out.size


def _pick_starts(costs: np.ndarray, circular: bool) -> list[int]:
    """Indices of the lowest local minima of the angle profile (wrapping when the grid is circular)."""
    n = costs.size
    if n <= 2:
        return list(np.argsort(costs)[:N_STARTS])
    minima = []
    for i in range(n):
        if not circular and i in (0, n - 1):
            left = costs[i - 1] if i > 0 else math.inf
            right = costs[i + 1] if i < n - 1 else math.inf
        else:
            left, right = costs[(i - 1) % n], costs[(i + 1) % n]
        if costs[i] <= left and costs[i] <= right:
            minima.append(i)
    minima.sort(key=lambda i: costs[i])
    return minima[:N_STARTS]


def _cost_theta(lev: _Level, scale: float, ti: float, tj: float, theta_deg: float) -> float:
    return lev.cost(theta_deg, scale, ti, tj)


def _refine(lev: _Level, st: _Start, levels: range, s_lo: float, s_hi: float, oriented: bool) -> None:
    """Refinement levels on one resolution level; st holds full-resolution coordinates in and out."""
    ti, tj = lev.to_level(st.ti), lev.to_level(st.tj)
    for n in levels:
        st.cost, ti, tj = lev.refine_translation(st.theta, st.scale, ti, tj, n_sub=1)
        if oriented:
            # Angle at a fixed translation: the reference point is the centroid, so turning about it
            # hardly moves the best translation, which the next level re-fits.
            f_theta = functools.partial(_cost_theta, lev, st.scale, ti, tj)
            st.theta, st.cost = _line_search(f_theta, st.theta, st.cost, ANGLE_BRACKETS_DEG[n], -math.inf,
                                             math.inf)
        ds = SCALE_BRACKETS[n]
        if ds > 0.0 and s_hi > s_lo:
            f_scale = functools.partial(lev.cost, st.theta)
            st.scale, st.cost = _line_search(lambda s, f=f_scale, i=ti, j=tj: f(s, i, j), st.scale, st.cost,
                                             ds, s_lo, s_hi)
    st.cost, ti, tj = lev.refine_translation(st.theta, st.scale, ti, tj)
    st.ti, st.tj = lev.to_full(ti), lev.to_full(tj)


def search(prob: Problem, theta0_deg: float | None = None) -> MatchResult:
    """Run the improved search on a prepared problem."""
    t_start = time.perf_counter()
    s_lo, s_hi = 1.0 - prob.max_scale_change, 1.0 + prob.max_scale_change
    period = fundamental_period_deg(prob.symmetry)
    oriented = period > 0.0
    centre = 0.0 if theta0_deg is None else float(theta0_deg)
    if oriented:
        n_ang = max(1, round(period / COARSE_STEP_DEG))
        angles = centre - period / 2.0 + (np.arange(n_ang) + 0.5) * (period / n_ang)
    else:
        angles = np.array([0.0])
    costs, t_fine, n_coarse = _coarse_stage(prob, angles)
    starts = [_Start(costs[i], float(angles[i]), 1.0, t_fine[i, 0], t_fine[i, 1])
              for i in _pick_starts(costs, circular=oriented)]
    full = _Level.full(prob)
    k_mid = max(1, round(prob.comp_size_px / MID_TARGET_PX))
    mid = full if k_mid == 1 else _Level.reduced(prob, k_mid)
    n_levels = len(ANGLE_BRACKETS_DEG)
    # On a reduced mid level, starts run all but the finest level there; at full resolution only the first.
    shared = range(n_levels - 1 if mid is not full else min(SHARED_LEVELS, n_levels))
    for st in starts:
        _refine(mid, st, shared, s_lo, s_hi, oriented)
    best = min(starts, key=lambda s: s.cost)
    _refine(full, best, range(shared.stop, n_levels), s_lo, s_hi, oriented)
    # An n-fold component's raster is only nearly symmetric: its turned copies fit a little differently,
    # and a turned copy can fit better by a few tenths of a degree. Polish each copy and keep the best.
    fold = prob.symmetry if prob.symmetry >= 2 else 1
    finest = range(max(shared.stop, n_levels - SYMMETRIC_COPY_LEVELS), n_levels)
    for m in range(1, fold):
        copy = _Start(math.inf, best.theta + m * period, best.scale, best.ti, best.tj)
        _refine(full, copy, finest, s_lo, s_hi, oriented)
        if copy.cost < best.cost:
            best = copy
    residual = prob.mismatch(math.radians(best.theta), best.scale, best.ti, best.tj)
    theta = best.theta if oriented else 0.0
    evaluations = n_coarse + full.n + (mid.n if mid is not full else 0) + 1
    return prob.result(best.ti, best.tj, theta, best.scale, residual, evaluations, "improved",
                       time.perf_counter() - t_start, soft_cost=best.cost, starts=len(starts),
                       mid_factor=k_mid)


def polish(prob: Problem, theta_deg: float, scale: float, x_mm: float, y_mm: float) -> MatchResult:
    """Every refinement level from one given pose (hole image frame): the best fit near it, however well
    another turn fits (a caller that knows which half-turn is right keeps it)."""
    t_start = time.perf_counter()
    s_lo, s_hi = 1.0 - prob.max_scale_change, 1.0 + prob.max_scale_change
    oriented = fundamental_period_deg(prob.symmetry) > 0.0
    st = _Start(math.inf, float(theta_deg), min(max(float(scale), s_lo), s_hi),
                x_mm / prob.pitch_mm - prob.off_i, y_mm / prob.pitch_mm - prob.off_j)
    full = _Level.full(prob)
    _refine(full, st, range(len(ANGLE_BRACKETS_DEG)), s_lo, s_hi, oriented)
    residual = prob.mismatch(math.radians(st.theta), st.scale, st.ti, st.tj)
    return prob.result(st.ti, st.tj, st.theta if oriented else 0.0, st.scale, residual, full.n + 1,
                       "improved", time.perf_counter() - t_start, soft_cost=st.cost)
