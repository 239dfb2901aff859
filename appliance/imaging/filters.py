# Numba range-image filters: spike and island removal, shadow-gap filling along the belt, NaN-aware median.
"""Range-image repair filters (scanner frame, rows = x along the belt, NaN = no data).

The camera looks at the laser line obliquely along the belt direction, so the belt behind a tall edge (on
the far side from the camera) is hidden from it, and so is the part of a rounded edge falling away from it
more steeply than its line of sight: shadows are NaN runs along x, one column at a time. They are filled
per column when short (``max_gap_mm``) and bounded by data on both sides. If the two ends differ by more
than ``step_mm`` and the run starts high on the camera's side, it is a shadow: its floor is the lower end,
and the hidden part of the edge is estimated from the same column's front edge, which faces the camera and
is seen whole, mirrored (see :func:`_fill_shadow_mirrored`; a vertical wall mirrors to nothing, a rounded
edge to its rounding). Without this the footprint of a rounded 12 mm chicken piece loses the last 1-1.5 mm
of its upstream end and its centroid moves ~0.7 mm downstream. A high-low run the other way round is not a
shadow (lost returns on a rising edge) and is filled low as well; similar ends are interpolated linearly.
Larger holes stay NaN: guessing them would invent food.

Order in :func:`filter_scan`: spikes and isolated returns are removed first (so they cannot anchor a fill),
then small valid islands inside missing data, then gaps are filled, then a median that ignores missing
pixels denoises what is left. Kernels are single-threaded and allocation-free in their loops; the 3x3 median
uses the column-sorted triple method (13 comparisons per pixel) on fully valid neighbourhoods and a
branch-free 9-element sorting network where data are missing (larger windows: a small insertion sort).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from appliance.errors import ImagingError

MAX_MEDIAN_SIZE = 7  # the insertion-sort buffer is fixed at 7 x 7
CAMERA_SIDES = ("downstream", "upstream")


@dataclass(frozen=True)
class FilterParams:
    max_gap_mm: float = 12.0  # longest shadow filled (a 14 mm step seen at 35 deg casts ~10 mm)
    step_mm: float = 1.5  # end difference above which a gap is a shadow at an edge (fill low)
    spike_mm: float = 2.5  # deviation from the local median that marks a spike
    min_neighbours: int = 2  # a return with fewer valid 8-neighbours is spurious
    max_island_px: int = 6  # valid 8-connected islands this small inside missing data are spurious
    median_size: int = 3  # denoising window (odd, <= 7); 1 = off
    # Where the camera looks from along the belt: "downstream" of the laser puts shadows behind tall items at
    # larger x (later rows), "upstream" at smaller x.
    camera_side: str = "downstream"
    max_front_mm: float = 400.0  # how far a shadow looks back along its column for the item's front edge

    def __post_init__(self) -> None:
        if self.camera_side not in CAMERA_SIDES:
            raise ImagingError(f"filter parameters: camera_side must be one of {CAMERA_SIDES}, got "
                               f"{self.camera_side!r}")
        for name in ("max_gap_mm", "step_mm", "spike_mm", "max_front_mm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ImagingError(f"filter parameters: {name} must be a non-negative number, got {v!r}")
        if not 0 <= self.min_neighbours <= 8:
            raise ImagingError(f"filter parameters: min_neighbours must be 0..8, got {self.min_neighbours}")
        if self.max_island_px < 0:
            raise ImagingError(f"filter parameters: max_island_px must be >= 0, got {self.max_island_px}")
        if self.median_size not in (1, 3, 5, 7):
            raise ImagingError(f"filter parameters: median_size must be 1, 3, 5 or 7, got {self.median_size}")


# -- small sorting helpers ----------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True, inline="always")
def _sort3(a, b, c):
    lo = min(a, b)
    hi = max(a, b)
    mid = max(lo, min(hi, c))
    return min(lo, c), mid, max(hi, c)


@numba.njit(cache=True, nogil=True, inline="always")
def _med3(a, b, c):
    return max(min(a, b), min(max(a, b), c))


@numba.njit(cache=True, nogil=True)
def _median_of_valid(src, i, j, r, buf):
    """Median of the non-NaN values in the (2r+1)^2 window at (i, j), clipped to the image; (median, n)."""
    nr, nc = src.shape
    n = 0
    for ii in range(max(i - r, 0), min(i + r + 1, nr)):
        for jj in range(max(j - r, 0), min(j + r + 1, nc)):
            v = src[ii, jj]
            if v == v:
                # insertion sort into buf[0:n+1]
                k = n
                while k > 0 and buf[k - 1] > v:
                    buf[k] = buf[k - 1]
                    k -= 1
                buf[k] = v
                n += 1
    if n == 0:
        return np.float32(np.nan), 0
    if n & 1:
        return buf[n // 2], n
    return np.float32(0.5) * (buf[n // 2 - 1] + buf[n // 2]), n


@numba.njit(cache=True, nogil=True, inline="always")
def _cx(buf, a, b):
    x = buf[a]
    y = buf[b]
    buf[a] = min(x, y)
    buf[b] = max(x, y)


@numba.njit(cache=True, nogil=True)
def _median9_partial(src, i, j, buf):
    """NaN-ignoring 3x3 median where some of the window is missing or outside the image; (median, n valid).

    Branch-free: missing values become -inf and +inf in equal numbers (one more +inf when their count is
    odd), so after a 25-comparator sorting network the valid values' median sits at index 4 (n odd) or is the
    mean of indices 3 and 4 (n even)."""
    nr, nc = src.shape
    n = 0
    k = 0
    for ii in range(i - 1, i + 2):
        for jj in range(j - 1, j + 2):
            v = src[ii, jj] if 0 <= ii < nr and 0 <= jj < nc else np.float32(np.nan)
            buf[k] = v
            n += v == v
            k += 1
    n_low = (9 - n) // 2
    seen = 0
    for k in range(9):
        if buf[k] != buf[k]:
            buf[k] = -np.inf if seen < n_low else np.inf
            seen += 1
    _cx(buf, 0, 1); _cx(buf, 3, 4); _cx(buf, 6, 7); _cx(buf, 1, 2); _cx(buf, 4, 5)  # noqa: E702
    _cx(buf, 7, 8); _cx(buf, 0, 1); _cx(buf, 3, 4); _cx(buf, 6, 7); _cx(buf, 0, 3)  # noqa: E702
    _cx(buf, 3, 6); _cx(buf, 0, 3); _cx(buf, 1, 4); _cx(buf, 4, 7); _cx(buf, 1, 4)  # noqa: E702
    _cx(buf, 2, 5); _cx(buf, 5, 8); _cx(buf, 2, 5); _cx(buf, 1, 3); _cx(buf, 5, 7)  # noqa: E702
    _cx(buf, 2, 6); _cx(buf, 4, 6); _cx(buf, 2, 4); _cx(buf, 2, 3); _cx(buf, 5, 6)  # noqa: E702
    if n & 1:
        return buf[4], n
    return np.float32(0.5) * (buf[3] + buf[4]), n


@numba.njit(cache=True, nogil=True)
def _median3_pass(src, dst, spike_mm, min_neighbours, despike):
    """One 3x3 pass. despike=False: dst = NaN-ignoring median at valid pixels (NaN stays NaN).
    despike=True: dst = src, except NaN where |src - median| > spike_mm or fewer than min_neighbours of the 8
    neighbours are valid."""
    nr, nc = src.shape
    lo = np.empty(nc, dtype=np.float32)
    mid = np.empty(nc, dtype=np.float32)
    hi = np.empty(nc, dtype=np.float32)
    cnt = np.zeros(nc, dtype=np.int32)
    buf = np.empty(9, dtype=np.float32)
    nan = np.float32(np.nan)
    for i in range(nr):
        inner_row = 0 < i < nr - 1
        if inner_row:
            for j in range(nc):
                a = src[i - 1, j]
                b = src[i, j]
                c = src[i + 1, j]
                cnt[j] = (a == a) + (b == b) + (c == c)
                lo[j], mid[j], hi[j] = _sort3(a, b, c)
        for j in range(nc):
            v = src[i, j]
            if v != v:
                dst[i, j] = nan
                continue
            if inner_row and 0 < j < nc - 1 and cnt[j - 1] + cnt[j] + cnt[j + 1] == 9:
                m = _med3(max(lo[j - 1], max(lo[j], lo[j + 1])),
                          _med3(mid[j - 1], mid[j], mid[j + 1]),
                          min(hi[j - 1], min(hi[j], hi[j + 1])))
                n = 9
            else:
                m, n = _median9_partial(src, i, j, buf)
            if despike:
                if n - 1 < min_neighbours or abs(v - m) > spike_mm:
                    dst[i, j] = nan
                else:
                    dst[i, j] = v
            else:
                dst[i, j] = m


@numba.njit(cache=True, nogil=True)
def _median_pass(src, dst, r):
    """NaN-ignoring (2r+1)^2 median at valid pixels (general size; slower than _median3_pass)."""
    nr, nc = src.shape
    buf = np.empty((2 * r + 1) * (2 * r + 1), dtype=np.float32)
    for i in range(nr):
        for j in range(nc):
            if src[i, j] != src[i, j]:
                dst[i, j] = np.float32(np.nan)
            else:
                dst[i, j] = _median_of_valid(src, i, j, r, buf)[0]


@numba.njit(cache=True, nogil=True)
def _remove_islands(img, max_px):
    """Set valid 8-connected components of at most max_px pixels to NaN, in place. Returns pixels removed.

    Flood fills stop as soon as a component proves large (more than max_px pixels, or touching a pixel already
    known to be large), so the work stays linear in the image size."""
    nr, nc = img.shape
    state = np.zeros((nr, nc), dtype=np.uint8)  # 0 unseen, 1 in current fill, 2 large, 3 removed
    stack_i = np.empty(max_px + 9, dtype=np.int64)
    stack_j = np.empty(max_px + 9, dtype=np.int64)
    comp_i = np.empty(max_px + 1, dtype=np.int64)
    comp_j = np.empty(max_px + 1, dtype=np.int64)
    removed = 0
    for i0 in range(nr):
        for j0 in range(nc):
            if state[i0, j0] != 0 or img[i0, j0] != img[i0, j0]:
                continue
            # Touching a pixel already known to be large (left or above): large too, no fill needed.
            if (j0 > 0 and state[i0, j0 - 1] == 2) or (i0 > 0 and state[i0 - 1, j0] == 2):
                state[i0, j0] = 2
                continue
            n_comp = 0
            sp = 0
            large = False
            stack_i[0] = i0
            stack_j[0] = j0
            sp = 1
            state[i0, j0] = 1
            while sp > 0 and not large:
                sp -= 1
                ci = stack_i[sp]
                cj = stack_j[sp]
                comp_i[n_comp] = ci
                comp_j[n_comp] = cj
                n_comp += 1
                if n_comp > max_px:
                    large = True
                    break
                for di in range(-1, 2):
                    ii = ci + di
                    if ii < 0 or ii >= nr:
                        continue
                    for dj in range(-1, 2):
                        jj = cj + dj
                        if jj < 0 or jj >= nc or img[ii, jj] != img[ii, jj]:
                            continue
                        s = state[ii, jj]
                        if s == 2:
                            large = True
                        elif s == 0:
                            state[ii, jj] = 1
                            stack_i[sp] = ii
                            stack_j[sp] = jj
                            sp += 1
                            if sp + n_comp > max_px:
                                large = True  # more pixels than an island may have
                        if large:
                            break
                    if large:
                        break
            if large:
                for k in range(n_comp):
                    state[comp_i[k], comp_j[k]] = 2
                for k in range(sp):
                    state[stack_i[k], stack_j[k]] = 2
            else:
                for k in range(n_comp):
                    state[comp_i[k], comp_j[k]] = 3
                    img[comp_i[k], comp_j[k]] = np.float32(np.nan)
                removed += n_comp
    return removed


EDGE_SEARCH_ROWS = 12  # rows either side searched in the neighbouring columns for the same edge
MAX_STRETCH = 2.0  # bound on the ratio of the two edges' obliquities (grazing edges are poorly located)


@numba.njit(cache=True, nogil=True)
def _crossing(col, m0, m1, level):
    """Fractional row where col rises through level between rows m0..m1 (nearest to their middle), or NaN.

    Rising means toward larger rows; only complete, finite pairs count."""
    mid = 0.5 * (m0 + m1)
    best = np.nan
    best_d = np.inf
    for m in range(max(m0, 0), min(m1, col.shape[0] - 1)):
        a = col[m]
        b = col[m + 1]
        if a == a and b == b and a <= level < b:
            x = m + (level - a) / (b - a)
            d = abs(x - mid)
            if d < best_d:
                best_d = d
                best = x
    return best


@numba.njit(cache=True, nogil=True)
def _last_before_gap(col, m0, m1, level):
    """Row of a valid value above level followed by NaN, nearest to the middle of m0..m1, or NaN."""
    mid = 0.5 * (m0 + m1)
    best = np.nan
    best_d = np.inf
    for m in range(max(m0, 0), min(m1, col.shape[0] - 1)):
        a = col[m]
        if a == a and a > level and col[m + 1] != col[m + 1]:
            d = abs(m - mid)
            if d < best_d:
                best_d = d
                best = float(m)
    return best


@numba.njit(cache=True, nogil=True)
def _edge_cos(pos_lo, pos_hi, n_cols_apart, row_per_col):
    """cos of the angle between an edge's normal and x, from its row positions in two columns."""
    if pos_lo != pos_lo or pos_hi != pos_hi or n_cols_apart == 0:
        return np.nan
    t = (pos_hi - pos_lo) / (n_cols_apart * row_per_col)
    return 1.0 / math.sqrt(1.0 + t * t)


@numba.njit(cache=True, nogil=True)
def _fill_shadow_mirrored(img, orig, j, L, R, step_mm, max_front_rows, row_per_col):
    """Fill the shadow img[L+1:R, j] behind the top at row L with this column's own front edge, mirrored.

    The camera sees a convex edge falling away from it only down to the tangent point, where the edge is as
    steep as the ray; the rest of the edge is hidden with the belt behind it. The front edge of the same
    column faces the camera and is seen whole: its profile, mirrored and scaled to the heights at the two
    ends of the shadow, is the estimate of the hidden part (nothing for a vertical wall, the rounding for a
    rounded edge). The two edges may cross the column at different angles; profiles are compared across
    each edge, so the front is read ``stretch = cos(back) / cos(front)`` times faster than the back is
    written, and its tangent point is where h[m] - (k / stretch) * m is largest (k: the ray's drop per row,
    from the shadow's own height and length; the angles from where the same edges lie in the neighbouring
    columns of ``orig``, the unfilled image; row_per_col = y pitch / x pitch). The fill is clipped to the
    chord from the last seen top to the first seen floor, below which any hidden surface must lie (a point
    above the ray would have been seen). Returns False (nothing written) when the front edge is not found:
    no floor as low as the far end within max_front_rows, or missing data on the way.
    """
    nc = img.shape[1]
    a = img[L, j]
    v = img[R, j]
    floor_mm = v + np.float32(0.5) * step_mm
    lo = max(L - max_front_rows, 0)
    F = L - 1
    while lo <= F:
        h = img[F, j]
        if h != h:
            return False
        if h <= floor_mm:
            break
        F -= 1
    if lo > F:
        return False
    stretch = 1.0
    if row_per_col > 0.0:
        w = EDGE_SEARCH_ROWS
        f_here = _crossing(img[:, j], F, F + 1, floor_mm)
        jl = max(j - 1, 0)
        jh = min(j + 1, nc - 1)
        f_lo = f_here if jl == j else _crossing(orig[:, jl], F - w, F + w + 1, floor_mm)
        f_hi = f_here if jh == j else _crossing(orig[:, jh], F - w, F + w + 1, floor_mm)
        b_lo = float(L) if jl == j else _last_before_gap(orig[:, jl], L - w, L + w + 1, floor_mm)
        b_hi = float(L) if jh == j else _last_before_gap(orig[:, jh], L - w, L + w + 1, floor_mm)
        cf = _edge_cos(f_lo, f_hi, jh - jl, row_per_col)
        cb = _edge_cos(b_lo, b_hi, jh - jl, row_per_col)
        if cf == cf and cb == cb:
            stretch = min(max(cb / cf, 1.0 / MAX_STRETCH), MAX_STRETCH)
    k = (a - v) / np.float32(R - L)
    kf = k / stretch
    t = -1
    best = -np.inf
    for m in range(F + 1, L):
        score = img[m, j] - kf * np.float32(m - F)
        if score > best:
            best = score
            t = m
    if t < 0:
        return False
    h_foot = img[F, j]
    rise = img[t, j] - h_foot
    if rise <= step_mm:
        return False
    scale = (a - v) / rise
    gap = R - L - 1
    for s in range(1, gap + 1):
        src = t - s * stretch
        if src <= F:
            hs = h_foot
        else:
            m0 = math.floor(src)
            h0 = img[m0, j]
            h1 = img[m0 + 1, j]
            if m0 + 1 == t and abs(h1 - h0) > step_mm:
                # The tangent point is the top of a cliff: a wall, nothing rounded to mirror. Where it
                # lies between the two rows is not known, and stretching that half row would move it.
                hs = min(h0, h1)
            else:
                fr = src - m0
                hs = h0 * (1.0 - fr) + h1 * fr
        est = v + (hs - h_foot) * scale
        chord = a + (v - a) * (np.float32(s) / np.float32(gap + 1))
        img[L + s, j] = max(min(est, chord), v)
    return True


@numba.njit(cache=True, nogil=True)
def _fill_gaps_x(img, orig, max_gap_rows, step_mm, max_front_rows, row_per_col):
    """Fill NaN runs along x (per column) of at most max_gap_rows bounded by data, in place (see module doc).
    Rows are scanned in memory order, so a column's earlier gaps are filled before a later shadow mirrors
    its front edge; only the gap pixels are written. The camera is on the low-row side: a run that starts
    high and ends low is a shadow. Returns pixels filled."""
    nr, nc = img.shape
    last_i = np.full(nc, -1, dtype=np.int64)
    filled = 0
    for i in range(nr):
        for j in range(nc):
            v = img[i, j]
            if v != v:
                continue
            L = last_i[j]
            gap = i - L - 1
            if L >= 0 and 0 < gap <= max_gap_rows:
                a = img[L, j]
                if a - v > step_mm:
                    if not _fill_shadow_mirrored(img, orig, j, L, i, step_mm, max_front_rows, row_per_col):
                        for k in range(L + 1, i):
                            img[k, j] = v
                elif v - a > step_mm:
                    # Rising away from the camera: returns lost on the edge itself (gloss, dark skin), not a
                    # shadow. Low, as a shadow's floor would be; on chicken this differs from a linear fill
                    # by < 0.02 mm of centroid.
                    for k in range(L + 1, i):
                        img[k, j] = a
                else:
                    inv = np.float32(1.0 / (gap + 1))
                    for k in range(L + 1, i):
                        img[k, j] = a + (v - a) * (np.float32(k - L) * inv)
                filled += gap
            last_i[j] = i
    return filled


# -- public API ----------------------------------------------------------------------------------------------

def _as_image(range_mm: np.ndarray, where: str) -> np.ndarray:
    if not isinstance(range_mm, np.ndarray) or range_mm.ndim != 2 or range_mm.size == 0:
        shape = getattr(range_mm, "shape", None)
        raise ImagingError(f"{where}: need a non-empty 2-D range image, got shape {shape}")
    return np.ascontiguousarray(range_mm, dtype=np.float32)


def median_nan(range_mm: np.ndarray, size: int = 3) -> np.ndarray:
    """NaN-ignoring median of each valid pixel's size x size window; missing pixels stay missing."""
    src = _as_image(range_mm, "median")
    if size == 1:
        return src.copy()
    if size not in (3, 5, 7):
        raise ImagingError(f"median: size must be 1, 3, 5 or 7, got {size}")
    dst = np.empty_like(src)
    if size == 3:
        _median3_pass(src, dst, np.float32(0.0), 0, False)
    else:
        _median_pass(src, dst, size // 2)
    return dst


def remove_spikes(range_mm: np.ndarray, spike_mm: float, min_neighbours: int = 2) -> np.ndarray:
    """Pixels deviating from their 3x3 NaN-ignoring median by more than spike_mm, or with fewer than
    min_neighbours valid 8-neighbours, become NaN."""
    src = _as_image(range_mm, "remove_spikes")
    dst = np.empty_like(src)
    _median3_pass(src, dst, np.float32(spike_mm), int(min_neighbours), True)
    return dst


def remove_islands(range_mm: np.ndarray, max_island_px: int) -> np.ndarray:
    """Valid 8-connected islands of at most max_island_px pixels become NaN (returns a copy)."""
    img = _as_image(range_mm, "remove_islands").copy()
    if max_island_px > 0:
        _remove_islands(img, int(max_island_px))
    return img


def fill_gaps_x(range_mm: np.ndarray, x_pitch_mm: float, max_gap_mm: float, step_mm: float, *,
                camera_side: str = "downstream", max_front_mm: float = 400.0,
                y_pitch_mm: float | None = None) -> np.ndarray:
    """Fill short NaN runs along x (rows) bounded by data on both sides (returns a copy; module doc).

    y_pitch_mm: the column pitch, which lets a shadow compare edges crossing the column at different angles;
    None treats every edge as square to the belt."""
    if camera_side not in CAMERA_SIDES:
        raise ImagingError(f"fill_gaps_x: camera_side must be one of {CAMERA_SIDES}, got {camera_side!r}")
    img = _as_image(range_mm, "fill_gaps_x").copy()
    _fill_gaps(img, x_pitch_mm, y_pitch_mm, max_gap_mm, step_mm, camera_side, max_front_mm)
    return img


def _fill_gaps(img: np.ndarray, x_pitch_mm: float, y_pitch_mm: float | None, max_gap_mm: float,
               step_mm: float, camera_side: str, max_front_mm: float) -> None:
    """In place. The kernel has the camera on the low-row side; for an upstream camera it runs on the
    image flipped along x."""
    max_rows = math.floor(max_gap_mm / x_pitch_mm + 1e-9)
    if max_rows <= 0:
        return
    front_rows = max(math.floor(max_front_mm / x_pitch_mm + 1e-9), 1)
    if y_pitch_mm is not None and not (math.isfinite(y_pitch_mm) and y_pitch_mm > 0):
        raise ImagingError(f"shadow fill: y_pitch_mm must be a positive number, got {y_pitch_mm!r}")
    row_per_col = 0.0 if y_pitch_mm is None else float(y_pitch_mm) / float(x_pitch_mm)
    work = img if camera_side == "downstream" else np.ascontiguousarray(img[::-1])
    _fill_gaps_x(work, work.copy(), max_rows, np.float32(step_mm), front_rows, row_per_col)
    if work is not img:
        img[:] = work[::-1]


def filter_scan(range_mm: np.ndarray, x_pitch_mm: float, params: FilterParams | None = None, *,
                y_pitch_mm: float | None = None) -> np.ndarray:
    """The full repair chain in the scanner frame: despike, de-island, fill shadows, median (module doc).

    y_pitch_mm (the column pitch) lets the shadow fill allow for edges crossing the columns obliquely."""
    p = params or FilterParams()
    img = _as_image(range_mm, "filter_scan")
    work = np.empty_like(img)
    _median3_pass(img, work, np.float32(p.spike_mm), int(p.min_neighbours), True)
    if p.max_island_px > 0:
        _remove_islands(work, int(p.max_island_px))
    _fill_gaps(work, x_pitch_mm, y_pitch_mm, p.max_gap_mm, p.step_mm, p.camera_side, p.max_front_mm)
    if p.median_size == 1:
        return work
    out = np.empty_like(work)
    if p.median_size == 3:
        _median3_pass(work, out, np.float32(0.0), 0, False)
    else:
        _median_pass(work, out, p.median_size // 2)
    return out
