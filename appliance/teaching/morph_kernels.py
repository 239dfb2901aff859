# Numba kernels of morphing: soft footprint mismatch under the six-parameter model, and its search.
"""Inner loops of morph.py, compiled (``njit(cache=True)``), so one evaluation costs microseconds, not a
cv2.warpAffine of the whole crop plus the Python around it.

Parameters p = (theta_deg, sx, sy, tx_mm, ty_mm, scale_axis_deg) define, from the taught frame to the new
frame (both mm of one pyramid level's fine frame, see morph._Level),

    x_new = c_new + t + R(theta) R(phi) diag(sx, sy) R(-phi) (x_taught - c_taught).

Images at a level are block means of the fine grid: level pixel (i, j) centre at fine mm
(i * pitch + d, j * pitch + d), d = the level's downsampling shift. The cost at new-level pixel (i, j)
is |bilinear(taught, inverse map) - new| with the taught image 0 outside, as cv2.warpAffine with a
constant 0 border (up to its 1/32-pixel fixed-point weights), summed over runs of pixels: the whole
crop, or a band about the new outline beyond which both images agree whenever the fit is anywhere near.
"""

from __future__ import annotations

import math

import numba
import numpy as np

# What counts as an improvement of the cost (mismatch / area), for compass and Hooke-Jeeves moves alike.
MIN_GAIN = 1e-9
PAD_PX = 2   # zero border of the source image: a clamped bilinear read there is 0 at all four corners


@numba.njit(cache=True, nogil=True)
def inverse_map_px(p, c_t, c_n, pitch_mm, d_mm):
    """(a00, a01, a10, a11, b0, b1): new-level pixel (i, j) -> taught-level pixel coordinates."""
    th = math.radians(p[0])
    ph = math.radians(p[5])
    ct, st = math.cos(th), math.sin(th)
    cp, sp = math.cos(ph), math.sin(ph)
    # L^-1 = R(phi) diag(1/sx, 1/sy) R(-phi) R(-theta)
    isx, isy = 1.0 / p[1], 1.0 / p[2]
    m00 = cp * cp * isx + sp * sp * isy
    m01 = cp * sp * (isx - isy)
    m11 = sp * sp * isx + cp * cp * isy
    a00 = m00 * ct - m01 * st
    a01 = m00 * st + m01 * ct
    a10 = m01 * ct - m11 * st
    a11 = m01 * st + m11 * ct
    # taught mm q = A (x - c_n - t) + c_t, with x = pixel * pitch + d, and pixel_t = (q - d) / pitch
    ex = c_n[0] + p[3]
    ey = c_n[1] + p[4]
    bx = c_t[0] - (a00 * ex + a01 * ey)
    by = c_t[1] - (a10 * ex + a11 * ey)
    b0 = (a00 * d_mm + a01 * d_mm + bx - d_mm) / pitch_mm
    b1 = (a10 * d_mm + a11 * d_mm + by - d_mm) / pitch_mm
    return a00, a01, a10, a11, b0, b1


# fastmath: lets LLVM reorder the row sums (vectorise); the inputs are finite by construction.
@numba.njit(cache=True, nogil=True, fastmath=True)
def soft_mismatch(src, dst, spans, p, c_t, c_n, pitch_mm, d_mm):
    """Sum over the dst pixels in ``spans`` of |warped src - dst| (float64).

    ``src`` carries a border of PAD_PX zeros (pad_zero): source pixel (i, j) is its (i + PAD_PX, j + PAD_PX).
    Coordinates are clamped into that border, where every bilinear corner reads 0, so no pixel needs a
    bounds branch. ``spans`` rows are (i, j_start, j_stop) of dst.
    """
    a00, a01, a10, a11, b0, b1 = inverse_map_px(p, c_t, c_n, pitch_mm, d_mm)
    nc = src.shape[1]
    flat = src.ravel()
    u_max = np.float32(src.shape[0] - 2.0)
    v_max = np.float32(src.shape[1] - 2.0)
    zero = np.float32(0.0)
    du = np.float32(a01)
    dv = np.float32(a11)
    total = 0.0
    for k in range(spans.shape[0]):
        i = spans[k, 0]
        j = spans[k, 1]
        # float32 from the run's start (not accumulated): within a few 1e-5 px over the crop
        u_start = np.float32(a00 * i + a01 * j + b0 + PAD_PX)
        v_start = np.float32(a10 * i + a11 * j + b1 + PAD_PX)
        row = dst[i]
        row_total = zero
        for jj in range(j, spans[k, 2]):
            step = np.float32(jj - j)
            uc = min(max(u_start + du * step, zero), u_max)
            vc = min(max(v_start + dv * step, zero), v_max)
            i0 = np.int32(uc)
            j0 = np.int32(vc)
            fu = uc - i0
            fv = vc - j0
            o = i0 * nc + j0
            s00 = flat[o]
            s01 = flat[o + 1]
            s10 = flat[o + nc]
            s11 = flat[o + nc + 1]
            top = s00 + fv * (s01 - s00)
            bot = s10 + fv * (s11 - s10)
            row_total += abs(top + fu * (bot - top) - row[jj])
        total += row_total
    return total


@numba.njit(cache=True, nogil=True)
def score_many(src, dst, spans, params, c_t, c_n, pitch_mm, d_mm):
    """soft_mismatch for each row of params [n, 6]."""
    out = np.empty(params.shape[0])
    for k in range(params.shape[0]):
        out[k] = soft_mismatch(src, dst, spans, params[k], c_t, c_n, pitch_mm, d_mm)
    return out


@numba.njit(cache=True, nogil=True)
def pattern_search(src, dst, spans, c_t, c_n, pitch_mm, d_mm, inv_area, p0, steps0, final_steps,
                   budget, accelerate=False):
    """Compass search: each parameter up then down by its step, first improvement taken; a round without one
    halves every step still above its final size. Stops when all steps are final or after ``budget``
    evaluations. ``accelerate`` (Hooke-Jeeves): after an improving round, also try the same move again,
    which follows a valley lying across the parameter axes in fewer evaluations.
    Returns (params, cost / area, evaluations)."""
    p = p0.copy()
    steps = steps0.copy()
    best = soft_mismatch(src, dst, spans, p, c_t, c_n, pitch_mm, d_mm) * inv_area
    evals = 1
    q = p.copy()
    before = p.copy()
    while evals < budget:
        active = False
        for k in range(p.shape[0]):
            if steps[k] > final_steps[k]:
                active = True
        if not active:
            break
        before[:] = p
        improved = False
        for k in range(p.shape[0]):
            if steps[k] <= final_steps[k]:
                continue
            for sign in (1.0, -1.0):
                q[:] = p
                q[k] += sign * steps[k]
                c = soft_mismatch(src, dst, spans, q, c_t, c_n, pitch_mm, d_mm) * inv_area
                evals += 1
                if c < best - MIN_GAIN:
                    p[:] = q
                    best = c
                    improved = True
                    break
        if not improved:
            for k in range(p.shape[0]):
                if steps[k] > final_steps[k]:
                    steps[k] *= 0.5
        elif accelerate:
            while evals < budget:
                q[:] = 2.0 * p - before
                c = soft_mismatch(src, dst, spans, q, c_t, c_n, pitch_mm, d_mm) * inv_area
                evals += 1
                if c >= best - MIN_GAIN:
                    break
                before[:] = p
                p[:] = q
                best = c
    return p, best, evals


def pad_zero(image: np.ndarray) -> np.ndarray:
    """float32 copy with a border of PAD_PX zeros (soft_mismatch's source layout)."""
    out = np.zeros((image.shape[0] + 2 * PAD_PX, image.shape[1] + 2 * PAD_PX), np.float32)
    out[PAD_PX:-PAD_PX, PAD_PX:-PAD_PX] = image
    return out


def spans_of(mask: np.ndarray) -> np.ndarray:
    """[n, 3] int64 (row, start, stop) runs of True in a 2-D mask."""
    m = np.zeros((mask.shape[0], mask.shape[1] + 2), np.int8)
    m[:, 1:-1] = mask
    d = np.diff(m, axis=1)
    ri, start = np.nonzero(d == 1)
    _, stop = np.nonzero(d == -1)
    return np.ascontiguousarray(np.stack([ri, start, stop], axis=1), dtype=np.int64)


def warm_up() -> None:
    """Compile or load every kernel (the daemon calls this before READY)."""
    src = np.zeros((4, 4), np.float32)
    src[1:3, 1:3] = 1.0
    spans = spans_of(np.ones((4, 4), bool))
    c = np.array([1.5, 1.5])
    p = np.array([0.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    score_many(pad_zero(src), src, spans, p[None, :], c, c, 1.0, 0.0)
    for accelerate in (False, True):  # passed explicitly, as morph.py does: one compiled signature
        pattern_search(pad_zero(src), src, spans, c, c, 1.0, 0.0, 0.25, p, np.full(6, 0.1), np.full(6, 0.01),
                       20, accelerate)
