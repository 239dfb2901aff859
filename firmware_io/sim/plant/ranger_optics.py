# Optics of the simulated Ranger: what the oblique camera sees of the laser line on the world's surface.
"""Geometry and sensor physics of the simulated range camera (the clock and the stream live in ranger.py).

Set-up: a vertical laser plane across the belt at belt-lab position 0, and a camera inclined along the belt
direction by ``tilt_deg`` from the vertical, on the downstream side (or the upstream side). At time t the
laser falls on the belt-fixed points with x_b = p(t); column j looks at y_b = y_col0_mm + j * y_pitch_mm.

Occlusion. The camera looks back at the laser line from downstream, so the ray from a laser point at height h
rises by d / tan(tilt) per mm of travel downstream. Downstream lies at smaller x_b (points that already
passed the laser), hence the point at x_b is hidden when, for some d > 0, the opaque surface at x_b - d is
higher than h + d / tan(tilt). Laser and camera are fixed relative to each other, so visibility is a
property of the belt-fixed surface alone: for every raster pixel we compute the *horizon*, the lowest height
at which a laser point there is still seen, once per world version. A box of height H then shadows
H * tan(tilt) of belt on its upstream side (behind it as the camera sees it). Between raster rows the
surface is linear, or a step where rows differ by more than CLIFF_MM, both for the heights sampled and for
the occluders, so a smooth slope falling away from the camera is hidden exactly where it is steeper than
the ray (1 / tan(tilt)): that is how much of a rounded upstream edge the camera cannot see. Transparent
walls do not occlude: the horizon is built from the opaque surface.

Sensor effects per pixel (probabilities in SensorModel): Gaussian height noise, rare speckle outliers, missing
returns on glossy and dark material, and for transparent walls mostly no return, sometimes a spurious return
between the surface below and the wall top, sometimes the surface below seen through the wall.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numba
import numpy as np

from firmware_io.sim.plant.world import Material

RASTER_PITCH_MM = 0.2  # along and across the belt; 7 raster columns per 1.4 mm camera column
WINDOW_AHEAD_MM = 160.0  # raster rendered ahead of the laser in the direction of travel
WINDOW_BEHIND_MM = 20.0  # and behind it (so small jitters and a reversal do not re-render at once)
CLIFF_MM = 1.0  # a height change between adjacent raster rows beyond this is an edge, not a slope
WINDOW_FLOOR_MM = -2.0  # lowest height the sensor window reports (the belt sits 2 mm above its floor)
ASSUMED_MAX_HEIGHT_MM = 60.0  # occluder height the shadow margin is first sized for; grows if exceeded
SHADOW_MARGIN_SLACK_MM = 1.0
RENDER_PAD_PX = 2  # extra raster rows asked for on each side of the span that is needed
HORIZON_TOLERANCE_MM = 1e-3  # a point exactly on the horizon is seen (rounding of the recurrence)

# Kernels need plain ints, frozen in at compile time.
MATERIAL_BELT = int(Material.BELT)
MATERIAL_GLOSSY = int(Material.GLOSSY)
MATERIAL_DARK = int(Material.DARK)
MATERIAL_TRANSPARENT = int(Material.TRANSPARENT)


@dataclass(frozen=True)
class SensorModel:
    """Probabilities and magnitudes of the camera's imperfections (per pixel unless said otherwise)."""

    noise_sigma_mm: float = 0.25
    speckle_prob: float = 5e-4  # a wrong laser peak: the height is off by +-speckle_min..max_mm
    speckle_min_mm: float = 5.0
    speckle_max_mm: float = 30.0
    glossy_missing_prob: float = 0.3  # specular spot reflects the laser away from the camera
    dark_missing_prob: float = 0.5  # too little light comes back
    transparent_missing_prob: float = 0.6
    transparent_spurious_prob: float = 0.25  # a return from the wall itself; the rest sees the surface below
    drop_prob: float = 1e-3  # per profile: dropped in the camera, leaves a gap in seq
    latency_min_s: float = 3e-4  # transfer latency of a batch, uniform in [min, max]
    latency_max_s: float = 3e-3

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                raise ValueError(f"SensorModel.{f.name} must be a finite number >= 0, got {v!r}")
            if f.name.endswith("_prob") and v > 1.0:
                raise ValueError(f"SensorModel.{f.name} is a probability, got {v!r}")
        if self.transparent_missing_prob + self.transparent_spurious_prob > 1.0:
            raise ValueError("SensorModel: transparent_missing_prob + transparent_spurious_prob exceeds 1")
        if self.speckle_min_mm > self.speckle_max_mm:
            raise ValueError("SensorModel: speckle_min_mm > speckle_max_mm")
        if self.latency_min_s > self.latency_max_s:
            raise ValueError("SensorModel: latency_min_s > latency_max_s")
        if self.latency_min_s <= 0.0:
            raise ValueError("SensorModel.latency_min_s must be > 0 (a transfer takes time)")


@numba.njit(cache=True, nogil=True)  # runs in a worker thread during realtime streaming
def shadow_horizon_kernel(opaque_mm, pitch_mm, tilt_deg, occluders_at_low_x):
    """Lowest visible height at each row centre of a [nx, ncol] opaque surface (rows along x_b, from x0 up).

    occluders_at_low_x: the camera is downstream, so the surface at smaller x_b (lower rows) can hide a
    point. The surface between row centres is the one measure_kernel samples: linear where adjacent rows
    differ by at most CLIFF_MM, a step halfway between them where they differ more. The highest ray over a
    linear piece touches it at one of its ends, so H[i] = max over k < i of opaque[k] - (i - k) * drop; a
    step down (away from the camera) adds the top's far corner, half a pitch nearer than its row centre:
    opaque[k] - (i - k - 0.5) * drop. Computed as a running maximum. (Treating every row as a flat square,
    corners everywhere, would invent a staircase on a smooth slope and hide any surface falling away faster
    than half the ray's slope instead of the ray's slope.)
    """
    nx, nc = opaque_mm.shape
    horizon = np.empty((nx, nc), np.float32)
    drop_per_row = pitch_mm / math.tan(math.radians(tilt_deg))
    for j in range(nc):
        h = -np.inf
        prev = 0.0
        for s in range(nx):
            i = s if occluders_at_low_x else nx - 1 - s
            cur = opaque_mm[i, j]
            if s > 0 and prev - cur > CLIFF_MM:
                h = max(h, prev - 0.5 * drop_per_row)
            horizon[i, j] = h
            h = max(h, cur) - drop_per_row
            prev = cur
    return horizon


@numba.njit(cache=True)
def uniforms_kernel(seed32, n):
    """n uniforms in [0, 1) from Numba's generator seeded with seed32 (a per-batch stream)."""
    np.random.seed(seed32)
    return np.random.random(n)


@numba.njit(cache=True)
def measure_kernel(rows, batch_row, n_batch, seed32, height_mm, opaque_mm, material, horizon_mm, drop_per_row,
                   occluders_at_low_x, sigma_mm, p_glossy, p_dark, p_t_missing, p_t_spurious, p_speckle,
                   speckle_min, speckle_max, tol_mm):
    """Heights [n, ncol] (NaN = no return) seen at fractional raster rows ``rows`` (outside = bare belt).

    The horizon at a fractional row is carried on from the row centre on the camera's side of it (the ray
    drops by drop_per_row per row), with that row's own surface and, past the middle of a step down, the
    step's top corner as further occluders, so that a point between rows is judged on the same surface it
    is sampled from.

    Profile k is row batch_row[k] (increasing) of a batch of n_batch rows. The random draws come from
    Numba's generator seeded with seed32 and are made for every row of the batch, kept or not, so a
    profile's noise does not depend on which other profiles of its batch were dropped or asked for.
    Heights below WINDOW_FLOOR_MM are clamped: the sensor's measuring window starts 2 mm below the belt.
    """
    np.random.seed(seed32)
    n = rows.shape[0]
    nc = height_mm.shape[1]
    nx = height_mm.shape[0]
    out = np.empty((n, nc), np.float32)
    k = 0
    for br in range(n_batch):
        wanted = k < n and batch_row[k] == br
        r = rows[k] if wanted else 0.0
        inside = wanted and nx > 0 and r >= 0.0 and r <= nx - 1
        i0 = 0
        i1 = 0
        f = 0.0
        inear = 0
        if inside:
            i0 = min(int(r), nx - 1)  # r >= 0, so truncation is floor
            i1 = min(i0 + 1, nx - 1)
            f = r - i0
            inear = i1 if f >= 0.5 else i0
        for j in range(nc):
            z = np.random.standard_normal()
            u_return = np.random.random()
            u_spurious = np.random.random()
            u_speckle = np.random.random()
            if not wanted:
                continue
            h = 0.0
            hz = -np.inf
            if inside:
                m = material[inear, j]
                o0 = opaque_mm[i0, j]
                o1 = opaque_mm[i1, j]
                cliff = abs(o1 - o0) > CLIFF_MM
                if occluders_at_low_x:
                    hz = max(horizon_mm[i0, j], o0) - f * drop_per_row
                    if cliff and o0 > o1 and f >= 0.5:
                        hz = max(hz, o0 - (f - 0.5) * drop_per_row)
                else:
                    hz = max(horizon_mm[i1, j], o1) - (i1 - i0 - f) * drop_per_row
                    if cliff and o1 > o0 and f < 0.5:
                        hz = max(hz, o1 - (0.5 - f) * drop_per_row)
                if cliff:
                    # The laser hits one side of an edge or the other: blending rows across a cliff would
                    # invent a slope, which the neighbouring row then hides from the camera.
                    floor_mm = opaque_mm[inear, j]
                else:
                    floor_mm = opaque_mm[i0, j] * (1.0 - f) + opaque_mm[i1, j] * f
                h = floor_mm
                if m == MATERIAL_TRANSPARENT:
                    if u_return < p_t_missing:
                        out[k, j] = np.nan
                        continue
                    if u_return < p_t_missing + p_t_spurious:
                        top_mm = height_mm[i0, j] * (1.0 - f) + height_mm[i1, j] * f
                        h = floor_mm + u_spurious * max(top_mm - floor_mm, 0.0)
                elif (m == MATERIAL_GLOSSY and u_return < p_glossy) or (
                        m == MATERIAL_DARK and u_return < p_dark):
                    out[k, j] = np.nan
                    continue
            if h < hz - tol_mm:
                out[k, j] = np.nan
                continue
            h += sigma_mm * z
            if u_speckle < p_speckle:
                frac = u_speckle / p_speckle  # uniform in [0, 1): lower half negative, upper half positive
                size = speckle_min + (speckle_max - speckle_min) * abs(2.0 * frac - 1.0)
                h += size if frac >= 0.5 else -size
            out[k, j] = max(h, WINDOW_FLOOR_MM)
        if wanted:
            k += 1
    return out


def warm_up() -> None:
    """Compile the kernels (or load them from Numba's cache) on tiny inputs of the types a stream passes, so
    that a stream's first batch does not compile them on the event loop (seconds, on a cold cache)."""
    f = np.zeros((2, 2), np.float32)
    shadow_horizon_kernel(f, 0.5, 35.0, True)
    uniforms_kernel(1, 2)
    measure_kernel(np.zeros(1), np.zeros(1, np.int64), 1, 1, f, f, np.zeros((2, 2), np.uint8), f, 0.5, True,
                   0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.2, HORIZON_TOLERANCE_MM)


@dataclass
class SurfaceWindow:
    """The belt-fixed surface under the camera columns for belt positions [cover_lo_mm, cover_hi_mm].

    Inside the covered span, positions outside the raster rows are bare belt. The raster arrays are
    [nx, n_cols]: row i at x_b = x0_mm + i * pitch_mm, camera column j.
    """

    version: int
    cover_lo_mm: float
    cover_hi_mm: float
    x0_mm: float
    pitch_mm: float
    height_mm: np.ndarray
    opaque_mm: np.ndarray
    material: np.ndarray
    horizon_mm: np.ndarray

    def covers(self, version: int, x_lo_mm: float, x_hi_mm: float) -> bool:
        return version == self.version and self.cover_lo_mm <= x_lo_mm and x_hi_mm <= self.cover_hi_mm


class RangerOptics:
    """Renders the world lazily near the laser and turns belt positions into measured heights."""

    def __init__(self, world, y_cols_mm: np.ndarray, *, tilt_deg: float, camera_downstream: bool,
                 raster_pitch_mm: float = RASTER_PITCH_MM) -> None:
        self.world = world
        self.y_cols_mm = np.asarray(y_cols_mm, np.float64)
        self.tilt_deg = float(tilt_deg)
        self.camera_downstream = bool(camera_downstream)
        self.raster_pitch_mm = float(raster_pitch_mm)
        self._assumed_height_mm = ASSUMED_MAX_HEIGHT_MM
        self._window: SurfaceWindow | None = None
        self.renders = 0  # how many times the world was rendered (for tests and the benchmark)

    def shadow_length_mm(self, height_mm: float) -> float:
        """Length of belt hidden behind an opaque step of this height."""
        return height_mm * math.tan(math.radians(self.tilt_deg))

    def needs_render(self, p_mm: np.ndarray) -> bool:
        """Whether measuring at these belt positions would render the world first."""
        p = np.asarray(p_mm)
        return p.size > 0 and self._valid(float(p.min()), float(p.max())) is None

    def prepare(self, p_mm: np.ndarray) -> SurfaceWindow | None:
        """Render the window for these positions now (so that a caller can do it off its event loop) and
        return it, for measure(window=...); None for no positions."""
        p = np.asarray(p_mm, np.float64)
        if p.size:
            return self.window(float(p.min()), float(p.max()), bool(p[-1] >= p[0]))
        return None

    def _valid(self, x_lo_mm: float, x_hi_mm: float) -> SurfaceWindow | None:
        """The current window if it covers [x_lo_mm, x_hi_mm] and the world has not changed since."""
        w = self._window
        if w is None or not w.covers(int(self.world.version), x_lo_mm, x_hi_mm):
            return None
        return w

    def window(self, x_lo_mm: float, x_hi_mm: float, forward: bool) -> SurfaceWindow:
        """A window covering belt positions [x_lo_mm, x_hi_mm], re-rendered only when needed."""
        w = self._valid(x_lo_mm, x_hi_mm)
        if w is not None:
            return w
        version = int(self.world.version)
        # x_b under the laser grows while the belt runs forward, so "ahead" is toward larger x_b then.
        if forward:
            cover_lo, cover_hi = x_lo_mm - WINDOW_BEHIND_MM, x_hi_mm + WINDOW_AHEAD_MM
        else:
            cover_lo, cover_hi = x_lo_mm - WINDOW_AHEAD_MM, x_hi_mm + WINDOW_BEHIND_MM
        self._window = self._render(version, cover_lo, cover_hi)
        return self._window

    def _render(self, version: int, cover_lo: float, cover_hi: float) -> SurfaceWindow:
        pitch = self.raster_pitch_mm
        empty = SurfaceWindow(version, cover_lo, cover_hi, 0.0, pitch, *(np.zeros((0, self.y_cols_mm.size),
                              dt) for dt in (np.float32, np.float32, np.uint8, np.float32)))
        extent = self.world.extent_mm()
        if extent is None:
            return empty
        for _ in range(4):
            margin = self.shadow_length_mm(self._assumed_height_mm) + SHADOW_MARGIN_SLACK_MM
            # Occluders of the covered span lie on the camera side of it, so the raster reaches `margin`
            # further that way. Outside the items' extent there is bare belt, and beyond it on the far side
            # from the camera only the shadows' reach matters, so nothing else is rendered.
            if self.camera_downstream:
                lo = max(cover_lo - margin, extent[0] - pitch)
                hi = min(cover_hi, extent[1] + margin)
            else:
                lo = max(cover_lo, extent[0] - margin)
                hi = min(cover_hi + margin, extent[1] + pitch)
            if hi <= lo:
                return empty
            y_lo = float(self.y_cols_mm[0]) - pitch
            y_hi = float(self.y_cols_mm[-1]) + pitch
            # Padded by RENDER_PAD_PX so that however the renderer rounds its grid, rows cover [lo, hi].
            pad = RENDER_PAD_PX * pitch
            raster = self.world.render(lo - pad, hi + pad, y_lo, y_hi, pitch)
            self.renders += 1
            x_last = raster.x0_mm + (raster.height_mm.shape[0] - 1) * raster.pitch_mm
            if raster.x0_mm > lo + 1e-6 or x_last < hi - 1e-6:
                raise ValueError(f"world.render rows span {raster.x0_mm:.3f}..{x_last:.3f} mm, asked for "
                                 f"{lo - pad:.3f}..{hi + pad:.3f} mm")
            cols = np.rint((self.y_cols_mm - raster.y0_mm) / raster.pitch_mm).astype(np.int64)
            ny = raster.height_mm.shape[1]
            if ny == 0 or cols.min() < 0 or cols.max() >= ny:
                raise ValueError(f"world.render returned {ny} columns from y0 {raster.y0_mm}, which does not "
                                 f"cover the camera columns {self.y_cols_mm[0]}..{self.y_cols_mm[-1]} mm")
            opaque = np.ascontiguousarray(raster.opaque_mm[:, cols], np.float32)
            top_mm = float(opaque.max()) if opaque.size else 0.0
            if top_mm > self._assumed_height_mm:
                self._assumed_height_mm = top_mm * 1.25  # shadows may reach beyond the margin: widen, retry
                continue
            height = np.ascontiguousarray(raster.height_mm[:, cols], np.float32)
            material = np.ascontiguousarray(raster.material[:, cols], np.uint8)
            horizon = shadow_horizon_kernel(opaque, float(raster.pitch_mm), self.tilt_deg,
                                            self.camera_downstream)
            return SurfaceWindow(version, cover_lo, cover_hi, float(raster.x0_mm), float(raster.pitch_mm),
                                 height, opaque, material, horizon)
        raise ValueError(f"world surface reaches {self._assumed_height_mm:.0f} mm: not a plausible food item")

    def measure(self, p_mm: np.ndarray, model: SensorModel, batch_row: np.ndarray, n_batch: int,
                seed32: int, *, window: SurfaceWindow | None = None) -> np.ndarray:
        """Heights float32 [n, n_cols] (NaN = no return) for profiles taken at belt positions p_mm.

        batch_row: each profile's row in its batch of n_batch; seed32 seeds the batch's random stream.
        window: a window prepare() rendered for these positions (in a worker thread): the world as it was
        then, however it changed since; None: the current window, rendered now if needed.
        """
        p = np.asarray(p_mm, np.float64)
        if p.size == 0:
            return np.zeros((0, self.y_cols_mm.size), np.float32)
        forward = bool(p[-1] >= p[0])
        w = window
        if w is None or not (w.cover_lo_mm <= float(p.min()) and float(p.max()) <= w.cover_hi_mm):
            w = self.window(float(p.min()), float(p.max()), forward)
        rows = (p - w.x0_mm) / w.pitch_mm
        drop_per_row = w.pitch_mm / math.tan(math.radians(self.tilt_deg))
        return measure_kernel(rows, np.asarray(batch_row, np.int64), int(n_batch), int(seed32), w.height_mm,
                              w.opaque_mm, w.material, w.horizon_mm, drop_per_row, self.camera_downstream,
                              model.noise_sigma_mm,
                              model.glossy_missing_prob, model.dark_missing_prob,
                              model.transparent_missing_prob,
                              model.transparent_spurious_prob, model.speckle_prob, model.speckle_min_mm,
                              model.speckle_max_mm, HORIZON_TOLERANCE_MM)
