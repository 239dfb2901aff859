# Numba range-image filters: spike and island removal, shadow-gap filling along the belt, NaN-aware median.
"""Range-image repair filters (scanner frame, rows = x along the belt, NaN = no data).

The camera looks at the laser line obliquely along the belt direction, so the surface at the foot of a rising
or falling edge is hidden from it: shadows are NaN runs along x, one column at a time. They are filled per
column when short (``max_gap_mm``) and bounded by data on both sides: if the two ends differ by more than
``step_mm`` the hidden surface is the lower one (the shadow lies at the foot of the occluding edge), otherwise
the surface is interpolated linearly. Larger holes stay NaN: guessing them would invent food.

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


@dataclass(frozen=True)
class FilterParams:
    max_gap_mm: float = 12.0  # longest shadow filled (a 14 mm step seen at 35 deg casts ~10 mm)
    step_mm: float = 1.5  # end difference above which a gap is a shadow at an edge (fill low)
    spike_mm: float = 2.5  # deviation from the local median that marks a spike
    min_neighbours: int = 2  # a return with fewer valid 8-neighbours is spurious
    max_island_px: int = 6  # valid 8-connected islands this small inside missing data are spurious
    median_size: int = 3  # denoising window (odd, <= 7); 1 = off

    def __post_init__(self) -> None:
        for name in ("max_gap_mm", "step_mm", "spike_mm"):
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

@numba.njit(cache=True, inline="always")
def _sort3(a, b, c):
    lo = min(a, b)
    hi = max(a, b)
    mid = max(lo, min(hi, c))
    return min(lo, c), mid, max(hi, c)


@numba.njit(cache=True, inline="always")
def _med3(a, b, c):
    return max(min(a, b), min(max(a, b), c))


@numba.njit(cache=True)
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


@numba.njit(cache=True, inline="always")
def _cx(buf, a, b):
    x = buf[a]
    y = buf[b]
    buf[a] = min(x, y)
    buf[b] = max(x, y)


@numba.njit(cache=True)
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


@numba.njit(cache=True)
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


@numba.njit(cache=True)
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


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def _fill_gaps_x(img, max_gap_rows, step_mm):
    """Fill NaN runs along x (per column) of at most max_gap_rows bounded by data, in place (see module doc).
    Rows are scanned in memory order; only the gap pixels are written. Returns pixels filled."""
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
                if abs(v - a) > step_mm:
                    low = min(a, v)
                    for k in range(L + 1, i):
                        img[k, j] = low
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


def fill_gaps_x(range_mm: np.ndarray, x_pitch_mm: float, max_gap_mm: float, step_mm: float) -> np.ndarray:
    """Fill short NaN runs along x (rows) bounded by data on both sides (returns a copy)."""
    img = _as_image(range_mm, "fill_gaps_x").copy()
    max_rows = math.floor(max_gap_mm / x_pitch_mm + 1e-9)
    if max_rows > 0:
        _fill_gaps_x(img, max_rows, np.float32(step_mm))
    return img


def filter_scan(range_mm: np.ndarray, x_pitch_mm: float, params: FilterParams | None = None) -> np.ndarray:
    """The full repair chain in the scanner frame: despike, de-island, fill shadows, median (module doc)."""
    p = params or FilterParams()
    img = _as_image(range_mm, "filter_scan")
    work = np.empty_like(img)
    _median3_pass(img, work, np.float32(p.spike_mm), int(p.min_neighbours), True)
    if p.max_island_px > 0:
        _remove_islands(work, int(p.max_island_px))
    max_rows = math.floor(p.max_gap_mm / x_pitch_mm + 1e-9)
    if max_rows > 0:
        _fill_gaps_x(work, max_rows, np.float32(p.step_mm))
    if p.median_size == 1:
        return work
    out = np.empty_like(work)
    if p.median_size == 3:
        _median3_pass(work, out, np.float32(0.0), 0, False)
    else:
        _median_pass(work, out, p.median_size // 2)
    return out
