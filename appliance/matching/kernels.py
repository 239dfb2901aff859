# Numba kernels for matching: exact raster mismatch of a transformed component and soft (bilinear) costs.
"""Raster kernels shared by the searches.

Everything here works in pixel units of one isotropic grid. A pose is (theta_rad, scale, t_i, t_j): the
component's reference point ``cref`` (component pixel coordinates, may be fractional) goes to ``(t_i, t_j)``
in hole pixel coordinates, and a component point ``q`` ends at ``t + scale * R(theta) (q - cref)``. A hole
pixel ``X`` is therefore inside the transformed component when the component pixel nearest to
``cref + R(-theta) (X - t) / scale`` is set (nearest neighbour, ``floor(q + 0.5)``).

The exact cost is the mismatched area ``|A xor B|`` in pixels. It is computed over the transformed
component's bounding box only, using ``|A xor B| = |A| + |B| - 2 |A and B|`` with the whole hole's area
``|A|`` precomputed: pixels outside that box hold no component, so they add exactly their hole value.

The soft cost renders the component by bilinear interpolation of its mask (a field in [0, 1] that moves
continuously with the pose) and measures the squared difference to the hole, ``sum (H - T)^2``. It is
smooth in translation, rotation and scale, which the sub-pixel refinement needs; the search reports the
exact cost at the pose it finds.
"""
from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def transformed_box(h, w, cref_i, cref_j, theta_rad, scale, t_i, t_j, margin_px):
    """Integer bounding box (i0, i1, j0, j1 inclusive) of a component array [h, w] under a pose."""
    c = math.cos(theta_rad) * scale
    s = math.sin(theta_rad) * scale
    lo_i = 1e30
    hi_i = -1e30
    lo_j = 1e30
    hi_j = -1e30
    for k in range(4):
        qi = (-0.5 - margin_px if k < 2 else h - 0.5 + margin_px) - cref_i
        qj = (-0.5 - margin_px if k % 2 == 0 else w - 0.5 + margin_px) - cref_j
        xi = t_i + c * qi - s * qj
        xj = t_j + s * qi + c * qj
        lo_i = min(lo_i, xi)
        hi_i = max(hi_i, xi)
        lo_j = min(lo_j, xj)
        hi_j = max(hi_j, xj)
    return (math.floor(lo_i), math.ceil(hi_i), math.floor(lo_j), math.ceil(hi_j))


@numba.njit(cache=True, nogil=True)
def mismatch_count(comp, cref_i, cref_j, theta_rad, scale, t_i, t_j, hole, hole_area, unknown):
    """Exact |hole xor transformed component| in pixels (nearest neighbour inverse mapping), the
    ``unknown`` pixels (bool, the hole's shape; NO_UNKNOWN: none) left out."""
    h, w = comp.shape
    nh, nw = hole.shape
    has_unknown = unknown.size > 0
    i0, i1, j0, j1 = transformed_box(h, w, cref_i, cref_j, theta_rad, scale, t_i, t_j, 0.0)
    ci = math.cos(theta_rad) / scale
    si = math.sin(theta_rad) / scale
    n_comp = 0
    n_both = 0
    for ii in range(i0, i1 + 1):
        dx = ii - t_i
        inside_i = 0 <= ii < nh
        for jj in range(j0, j1 + 1):
            dy = jj - t_j
            qi = math.floor(cref_i + ci * dx + si * dy + 0.5)
            qj = math.floor(cref_j - si * dx + ci * dy + 0.5)
            if 0 <= qi < h and 0 <= qj < w and comp[qi, qj]:
                inside = inside_i and 0 <= jj < nw
                if inside and has_unknown and unknown[ii, jj]:
                    continue
                n_comp += 1
                if inside and hole[ii, jj]:
                    n_both += 1
    return hole_area + n_comp - 2 * n_both


@numba.njit(cache=True, nogil=True)
def render_nearest(comp, cref_i, cref_j, theta_rad, scale, t_i, t_j, origin_i, origin_j, out):
    """Rasterise the transformed component into out (bool); out[a, b] is pixel (origin + (a, b))."""
    h, w = comp.shape
    ci = math.cos(theta_rad) / scale
    si = math.sin(theta_rad) / scale
    n = 0
    for a in range(out.shape[0]):
        dx = origin_i + a - t_i
        for b in range(out.shape[1]):
            dy = origin_j + b - t_j
            qi = math.floor(cref_i + ci * dx + si * dy + 0.5)
            qj = math.floor(cref_j - si * dx + ci * dy + 0.5)
            v = 0 <= qi < h and 0 <= qj < w and comp[qi, qj]
            out[a, b] = v
            if v:
                n += 1
    return n


# Reassociation lets the soft kernels' float reductions vectorise; no-NaN/no-Inf assumptions are left out
# (the shift kernel stores +inf for the shifts it skips).
_FAST = {"reassoc", "contract", "nsz", "arcp"}

# The soft kernels take the component field padded by FIELD_PAD_PX zero pixels on every side (see
# pad_field), so a sample needs no bounds checks once its row interval is clipped to the padded array.
FIELD_PAD_PX = 3
# The unknown argument of the cost kernels when every pixel is known.
NO_UNKNOWN = np.zeros((0, 0), dtype=np.bool_)
NO_UNKNOWN_F = np.zeros((0, 0), dtype=np.float32)


def pad_field(comp: np.ndarray, smooth: bool = True) -> np.ndarray:
    """float32 copy of a mask with FIELD_PAD_PX zero pixels around it (reference shifts by FIELD_PAD_PX).

    smooth applies a separable [1, 2, 1] / 4 blur (sigma about 0.7 px). Bilinear sampling of a binary mask
    turns back into a step wherever the rotation lines the samples up with the mask's grid (near 0 and 90
    degrees), which leaves sub-degree ripples in the cost; the blur removes them. It is symmetric, so it
    does not move the minimum; the blurred edge stays inside the pad (one pixel wide).
    """
    p = FIELD_PAD_PX
    out = np.zeros((comp.shape[0] + 2 * p, comp.shape[1] + 2 * p), dtype=np.float32)
    out[p:-p, p:-p] = comp
    if smooth:
        out[1:-1, :] = 0.25 * out[:-2, :] + 0.5 * out[1:-1, :] + 0.25 * out[2:, :]
        out[:, 1:-1] = 0.25 * out[:, :-2] + 0.5 * out[:, 1:-1] + 0.25 * out[:, 2:]
    return out


@numba.njit(cache=True, nogil=True)
def _interval(q0, dq, lo, hi, n):
    """Indices k in [0, n) with lo <= q0 + k * dq < hi, as (k_first, k_last + 1)."""
    if abs(dq) < 1e-12:
        if lo <= q0 < hi:
            return 0, n
        return 0, 0
    a = (lo - q0) / dq
    b = (hi - q0) / dq
    if a > b:
        a, b = b, a
    k0 = max(0, math.ceil(a))
    k1 = min(n, math.floor(b) + 1)
    return k0, max(k0, k1)


@numba.njit(cache=True, nogil=True)
def _row_span(q0i, q0j, si, ci, hp, wp, n):
    # Samples inside [0.5, size - 1.5) of the padded field: the field is zero outside (1, size - 2), and
    # the half-pixel slack keeps floor() and floor() + 1 inside the array despite rounding.
    a0, a1 = _interval(q0i, si, 0.5, hp - 1.5, n)
    b0, b1 = _interval(q0j, ci, 0.5, wp - 1.5, n)
    k0 = max(a0, b0)
    k1 = min(a1, b1)
    return k0, max(k0, k1)


@numba.njit(cache=True, nogil=True, fastmath=_FAST)
def _bilinear_unchecked(field, qi, qj):
    fi = math.floor(qi)
    fj = math.floor(qj)
    i = int(fi)
    j = int(fj)
    ai = qi - fi
    aj = qj - fj
    top = field[i, j] + aj * (field[i, j + 1] - field[i, j])
    bot = field[i + 1, j] + aj * (field[i + 1, j + 1] - field[i + 1, j])
    return top + ai * (bot - top)


@numba.njit(cache=True, nogil=True, fastmath=_FAST)
def render_bilinear(field, cref_i, cref_j, theta_rad, scale, t_i, t_j, origin_i, origin_j, out):
    """Render the transformed padded field into out (bilinear); returns the sum of squares.

    cref is in padded-field coordinates. out[a, b] is hole pixel (origin + (a, b)).
    """
    hp, wp = field.shape
    ci = math.cos(theta_rad) / scale
    si = math.sin(theta_rad) / scale
    nb = out.shape[1]
    s2 = 0.0
    for a in range(out.shape[0]):
        dx = origin_i + a - t_i
        dy0 = origin_j - t_j
        q0i = cref_i + ci * dx + si * dy0
        q0j = cref_j - si * dx + ci * dy0
        k0, k1 = _row_span(q0i, q0j, si, ci, hp, wp, nb)
        for b in range(nb):
            out[a, b] = 0.0
        for b in range(k0, k1):
            v = _bilinear_unchecked(field, q0i + si * b, q0j + ci * b)
            out[a, b] = v
            s2 += v * v
    return s2


@numba.njit(cache=True, nogil=True, fastmath=_FAST)
def soft_cost_shifts(field, cref_i, cref_j, theta_rad, scale, t_i, t_j, hole, hole_sq_sum, radius, cross,
                     out, unknown):
    """Soft cost sum (H - T)^2 for the pose and every integer shift (di, dj) in [-radius, radius]^2.

    With cross set only the shifts on the two axes are computed (the others get +inf): enough for
    separable parabolic sub-pixel fits at a little over half the price.

    field is padded (pad_field) and cref in its coordinates. out[di + radius, dj + radius] receives the
    cost of translation (t_i + di, t_j + dj). The component is rendered once; each shift is a dot product
    with the hole (a windowed correlation) over the rendered rows' non-zero spans only. ``unknown``
    (float32, the hole's shape, the share of each pixel nobody saw; NO_UNKNOWN_F: none): the sum runs over
    the known share, (1 - U) (H - T)^2, the hole being 0 where U is 1.
    """
    hp, wp = field.shape
    nh, nw = hole.shape
    has_unknown = unknown.size > 0
    i0, i1, j0, j1 = transformed_box(hp, wp, cref_i, cref_j, theta_rad, scale, t_i, t_j, 0.0)
    th = i1 - i0 + 1
    tw = j1 - j0 + 1
    tmpl = np.empty((th, tw), dtype=np.float32)
    ci = math.cos(theta_rad) / scale
    si = math.sin(theta_rad) / scale
    span0 = np.empty(th, dtype=np.int64)
    span1 = np.empty(th, dtype=np.int64)
    s2 = 0.0
    for a in range(th):
        dx = i0 + a - t_i
        dy0 = j0 - t_j
        q0i = cref_i + ci * dx + si * dy0
        q0j = cref_j - si * dx + ci * dy0
        k0, k1 = _row_span(q0i, q0j, si, ci, hp, wp, tw)
        span0[a] = k0
        span1[a] = k1
        for b in range(k0, k1):
            v = _bilinear_unchecked(field, q0i + si * b, q0j + ci * b)
            tmpl[a, b] = v
            s2 += v * v
    for di in range(-radius, radius + 1):
        for dj in range(-radius, radius + 1):
            if cross and di != 0 and dj != 0:
                out[di + radius, dj + radius] = np.inf
                continue
            dot = 0.0
            for a in range(th):
                row = i0 + di + a
                if row < 0 or row >= nh:
                    continue
                b0 = max(span0[a], -(j0 + dj))
                b1 = min(span1[a], nw - (j0 + dj))
                off = j0 + dj
                trow = tmpl[a]
                hrow = hole[row]
                # float32 row sums vectorise; a row is short enough for float32 to be exact to ~1e-6.
                acc = np.float32(0.0)
                if has_unknown:
                    # 2 H T + U T^2 over the row: what the known share takes off hole_sq_sum + s2.
                    urow = unknown[row]
                    for b in range(b0, b1):
                        acc += trow[b] * (np.float32(2.0) * hrow[off + b] + trow[b] * urow[off + b])
                    dot += 0.5 * acc
                else:
                    for b in range(b0, b1):
                        acc += trow[b] * hrow[off + b]
                    dot += acc
            out[di + radius, dj + radius] = hole_sq_sum + s2 - 2.0 * dot
    return s2


@numba.njit(cache=True, nogil=True, fastmath=_FAST)
def soft_cost(field, cref_i, cref_j, theta_rad, scale, t_i, t_j, hole, hole_sq_sum, unknown):
    """Soft cost sum (H - T)^2 at one pose (padded field, no template buffer), over the known share as
    soft_cost_shifts."""
    hp, wp = field.shape
    nh, nw = hole.shape
    has_unknown = unknown.size > 0
    i0, i1, j0, j1 = transformed_box(hp, wp, cref_i, cref_j, theta_rad, scale, t_i, t_j, 0.0)
    ci = math.cos(theta_rad) / scale
    si = math.sin(theta_rad) / scale
    tw = j1 - j0 + 1
    s2 = 0.0
    dot = 0.0
    for ii in range(i0, i1 + 1):
        dx = ii - t_i
        dy0 = j0 - t_j
        q0i = cref_i + ci * dx + si * dy0
        q0j = cref_j - si * dx + ci * dy0
        k0, k1 = _row_span(q0i, q0j, si, ci, hp, wp, tw)
        # Split the span where it leaves the hole array, so the inner loop has no bounds test.
        if 0 <= ii < nh:
            ka = min(k1, max(k0, -j0))
            kb = max(ka, min(k1, nw - j0))
        else:
            ka = k1
            kb = k1
        for b in range(k0, ka):
            v = _bilinear_unchecked(field, q0i + si * b, q0j + ci * b)
            s2 += v * v
        for b in range(ka, kb):
            v = _bilinear_unchecked(field, q0i + si * b, q0j + ci * b)
            s2 += v * v
            dot += v * hole[ii, j0 + b]
            if has_unknown:
                s2 -= v * v * unknown[ii, j0 + b]
        for b in range(kb, k1):
            v = _bilinear_unchecked(field, q0i + si * b, q0j + ci * b)
            s2 += v * v
    return hole_sq_sum + s2 - 2.0 * dot


@numba.njit(cache=True, nogil=True)
def block_mean(src, k, off_i, off_j, out):
    """Downsample by k: out[a, b] = mean of src[off + k*a : off + k*a + k, ...] (outside src counts 0)."""
    nh, nw = src.shape
    inv = 1.0 / (k * k)
    for a in range(out.shape[0]):
        for b in range(out.shape[1]):
            acc = 0.0
            for u in range(k):
                i = off_i + k * a + u
                if 0 <= i < nh:
                    for v in range(k):
                        j = off_j + k * b + v
                        if 0 <= j < nw:
                            acc += src[i, j]
            out[a, b] = acc * inv


def warm_up() -> None:
    """Compile (or load from the on-disk cache) every kernel on tiny inputs."""
    comp = np.zeros((5, 5), dtype=np.bool_)
    comp[1:4, 1:4] = True
    hole = np.zeros((8, 8), dtype=np.bool_)
    hole[2:5, 2:5] = True
    field = pad_field(comp)
    hole_f = hole.astype(np.float32)
    mismatch_count(comp, 2.0, 2.0, 0.1, 1.0, 3.0, 3.0, hole, 9, NO_UNKNOWN)
    render_nearest(comp, 2.0, 2.0, 0.1, 1.0, 3.0, 3.0, 0, 0, np.zeros((8, 8), dtype=np.bool_))
    render_bilinear(field, 4.0, 4.0, 0.1, 1.0, 3.0, 3.0, 0, 0, np.zeros((8, 8), dtype=np.float32))
    shifts = np.zeros((3, 3), dtype=np.float64)
    soft_cost_shifts(field, 4.0, 4.0, 0.1, 1.0, 3.0, 3.0, hole_f, 9.0, 1, True, shifts, NO_UNKNOWN_F)
    soft_cost_shifts(field, 4.0, 4.0, 0.1, 1.0, 3.0, 3.0, hole_f, 9.0, 1, False, shifts, NO_UNKNOWN_F)
    soft_cost(field, 4.0, 4.0, 0.1, 1.0, 3.0, 3.0, hole_f, 9.0, NO_UNKNOWN_F)
    block_mean(hole_f, 2, 0, 0, np.zeros((4, 4), dtype=np.float32))
