# Least-squares fit of the conveyor -> robot transform from calibration targets, with residuals.
"""Fitting the calibration.

Input: for each target, where the robot put it (robot frame, mm) and where the scanner measured it (conveyor
frame (u, v) at the count the robot placed it). Output: a :class:`Calibration` holding the
:class:`appliance.frames.Frames` and the residuals.

Models
    ``affine``: x_r = A (u, v) + t with A a general 2x2 (6 parameters): it absorbs an encoder scale error
    (u) and a camera pitch error (v) separately, which is what a real cell has. Needs 4 targets for any
    redundancy (3 fit exactly, leaving no residual to judge the fit by).
    ``similarity``: A = s Q, Q orthogonal with reflection allowed (Umeyama's closed form without the
    determinant correction), 4 parameters.
The rigid part (rotation, whether it reflects, scale) of every fit is also computed by Umeyama for the
record, so an operator can see "turned 180.0 deg, reflected, scale 1.0003".

A target set with fewer than MIN_TARGETS points, or whose points lie (nearly) on a line, is refused: the fit
would be undetermined across the line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from appliance.errors import ApplianceError
from appliance.frames import Frames, FramesError, wrap_deg
from firmware_io import clock

MIN_TARGETS = 3
MIN_SPREAD_MM = 15.0  # 1-sigma spread of the targets across their best-fit line must exceed this
MODELS = ("affine", "similarity")
N_PARAMS = {"affine": 6, "similarity": 4}


class CalibrationError(ApplianceError):
    """Calibration could not be done, loaded or trusted; the message says which target, file or value."""


@dataclass(frozen=True)
class RigidPart:
    rotation_deg: float  # rotation of the orthogonal part (after the reflection, if any)
    reflected: bool  # the orthogonal part has det -1
    scale: float


def umeyama(src: np.ndarray, dst: np.ndarray, *, allow_reflection: bool = True,
            with_scale: bool = True) -> tuple[np.ndarray, float, np.ndarray]:
    """Least-squares dst ~ s Q src + t (Umeyama 1991). Returns (Q, s, t). With allow_reflection the best
    orthogonal Q of either determinant is returned, otherwise the best rotation."""
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    ps, pd = src - mu_s, dst - mu_d
    var_s = float((ps**2).sum()) / len(src)
    cov = pd.T @ ps / len(src)
    u, sv, vt = np.linalg.svd(cov)
    d = np.ones(2)
    if not allow_reflection and np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[-1] = -1.0
    q = u @ np.diag(d) @ vt
    s = float((sv * d).sum() / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * q @ mu_s
    return q, s, t


def _rigid(q: np.ndarray, s: float) -> RigidPart:
    reflected = bool(np.linalg.det(q) < 0)
    r = q @ np.diag([1.0, -1.0]) if reflected else q
    return RigidPart(wrap_deg(math.degrees(math.atan2(r[1, 0], r[0, 0]))), reflected, s)


def _check_points(name: str, pts: np.ndarray) -> None:
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise CalibrationError(f"calibration: {name} must be [n, 2], got shape {pts.shape}")
    if not np.isfinite(pts).all():
        bad = sorted({int(i) for i in np.nonzero(~np.isfinite(pts))[0]})
        raise CalibrationError(f"calibration: {name} of target(s) {[i + 1 for i in bad]} are not finite")


def _check_spread(name: str, pts: np.ndarray) -> None:
    centred = pts - pts.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False) / math.sqrt(len(pts))
    if sv[-1] < MIN_SPREAD_MM:
        raise CalibrationError(
            f"calibration: the {len(pts)} targets' {name} lie (nearly) on a line (spread across it "
            f"{sv[-1]:.1f} mm, need at least {MIN_SPREAD_MM:.0f} mm): place them on a triangle or wider")


@dataclass(frozen=True)
class Calibration:
    """A fitted conveyor -> robot transform and the evidence for it."""

    frames: Frames
    model: str
    conveyor_uv_mm: tuple[tuple[float, float], ...]  # measured, per target
    robot_xy_mm: tuple[tuple[float, float], ...]  # commanded, per target
    residuals_mm: tuple[float, ...]  # |fitted - commanded| per target, robot frame
    rms_mm: float
    max_mm: float
    rigid: RigidPart
    dof: int  # 2 n - parameters: 0 means the residuals say nothing
    loo_mm: tuple[float, ...] = ()  # per target: error predicting it from a fit of the others (if possible)
    created_unix_s: float = 0.0
    source: dict[str, Any] = field(default_factory=dict)

    @property
    def n_targets(self) -> int:
        return len(self.residuals_mm)

    def check(self, max_residual_mm: float) -> None:
        """Refuse a fit whose worst target is off by more than max_residual_mm (names the target)."""
        if self.max_mm > max_residual_mm:
            # A bad target drags the least-squares fit towards itself and spreads its error over the
            # others; predicting each target from the rest singles it out.
            worst = int(np.argmax(self.loo_mm if self.loo_mm else self.residuals_mm))
            raise CalibrationError(
                f"calibration: target {worst + 1} is {self.max_mm:.2f} mm off the fit "
                f"(RMS {self.rms_mm:.2f} mm over {self.n_targets} targets), more than the limit "
                f"{max_residual_mm:g} mm")

    def summary(self) -> dict[str, Any]:
        f = self.frames
        return {
            "model": self.model, "targets": self.n_targets, "rms_mm": round(self.rms_mm, 4),
            "max_mm": round(self.max_mm, 4), "dof": self.dof,
            "residuals_mm": [round(r, 4) for r in self.residuals_mm],
            "leave_one_out_mm": [round(r, 4) for r in self.loo_mm],
            "rotation_deg": round(self.rigid.rotation_deg, 4), "reflected": self.rigid.reflected,
            "scale": round(self.rigid.scale, 6), "scale_u": round(f.scale_u, 6),
            "scale_v": round(f.scale_v, 6), "skew_deg": round(f.skew_deg, 4),
            "belt_forward_deg": round(f.belt_forward_deg, 4), "ticks_per_mm_used": f.ticks_per_mm,
            "ticks_per_mm_measured": round(f.corrected_ticks_per_mm, 5),
        }


def _solve(uv: np.ndarray, xy: np.ndarray, model: str) -> tuple[np.ndarray, np.ndarray]:
    if model == "similarity":
        q, s, t = umeyama(uv, xy)
        return s * q, t
    design = np.column_stack([uv, np.ones(len(uv))])
    sol, *_ = np.linalg.lstsq(design, xy, rcond=None)
    return sol[:2].T, sol[2]


def fit(conveyor_uv_mm: Any, robot_xy_mm: Any, *, ticks_per_mm: float, model: str | None = None,
        source: dict[str, Any] | None = None) -> Calibration:
    """Fit robot ~ A conveyor + t. model: "affine" (default from 4 targets) or "similarity" (default for 3).

    ticks_per_mm: the encoder scale the conveyor u were computed with (stored in the frames)."""
    uv = np.asarray(conveyor_uv_mm, dtype=float)
    xy = np.asarray(robot_xy_mm, dtype=float)
    _check_points("conveyor points", uv)
    _check_points("robot points", xy)
    n = len(uv)
    if len(xy) != n:
        raise CalibrationError(f"calibration: {n} measured points for {len(xy)} commanded targets")
    if n < MIN_TARGETS:
        raise CalibrationError(f"calibration: {n} target(s), need at least {MIN_TARGETS}")
    _check_spread("commanded robot points", xy)
    _check_spread("measured conveyor points", uv)
    model = model or ("affine" if n >= 4 else "similarity")
    if model not in MODELS:
        raise CalibrationError(f"calibration: unknown model {model!r}; expected one of {', '.join(MODELS)}")
    q, s, _ = umeyama(uv, xy)
    a, t = _solve(uv, xy, model)
    n_params = N_PARAMS[model]
    loo: list[float] = []
    if 2 * (n - 1) > n_params:
        for k in range(n):
            keep = np.arange(n) != k
            a_k, t_k = _solve(uv[keep], xy[keep], model)
            loo.append(float(np.linalg.norm(a_k @ uv[k] + t_k - xy[k])))
    try:
        frames = Frames.from_matrix(a, t, ticks_per_mm)
    except FramesError as exc:
        raise CalibrationError(f"calibration: the fit is unusable: {exc}") from exc
    fitted = uv @ a.T + t
    res = np.linalg.norm(fitted - xy, axis=1)
    return Calibration(
        frames=frames, model=model,
        conveyor_uv_mm=tuple((float(p[0]), float(p[1])) for p in uv),
        robot_xy_mm=tuple((float(p[0]), float(p[1])) for p in xy),
        residuals_mm=tuple(float(r) for r in res), rms_mm=float(np.sqrt((res**2).mean())),
        max_mm=float(res.max()), rigid=_rigid(q, s), dof=2 * n - n_params, loo_mm=tuple(loo),
        created_unix_s=clock.now_s(),
        source=dict(source or {}))
