# Analytic test shapes for the matching tests: drawn at known poses on the 0.5 mm system grid.
from __future__ import annotations

import math

import numpy as np

from appliance.matching import api

PITCH_MM = 0.5


def _inside(kind: str, u: np.ndarray, v: np.ndarray, aspect: float = 1.0) -> np.ndarray:
    """Analytic shapes in local mm (origin near the centre); aspect stretches u."""
    u = u / aspect
    if kind == "disc":
        return u**2 + v**2 <= 16.0**2
    if kind == "ellipse":
        return (u / 20.0) ** 2 + (v / 12.0) ** 2 <= 1.0
    if kind == "unique":
        # An ellipse cut diagonally at one end with a notch on one side: no rotational symmetry.
        ell = (u / 22.0) ** 2 + (v / 12.0) ** 2 <= 1.0
        cut = u * math.cos(math.radians(35.0)) + v * math.sin(math.radians(35.0)) <= 13.0
        notch = (u + 6.0) ** 2 + (v - 12.0) ** 2 >= 5.0**2
        return ell & cut & notch
    raise ValueError(kind)


def draw(kind: str, x_mm: float, y_mm: float, theta_deg: float, shape=(110, 110), scale: float = 1.0,
         aspect: float = 1.0) -> np.ndarray:
    """The shape placed with its local origin at (x, y) mm, turned by theta, sampled at pixel centres."""
    di = np.arange(shape[0])[:, None] * PITCH_MM - x_mm
    dj = np.arange(shape[1])[None, :] * PITCH_MM - y_mm
    c, s = math.cos(math.radians(theta_deg)), math.sin(math.radians(theta_deg))
    return _inside(kind, (c * di + s * dj) / scale, (-s * di + c * dj) / scale, aspect)


def component(kind: str, symmetry: int, rng: np.random.Generator):
    """A component model drawn at a sub-pixel offset; returns (model, (x, y) of its local origin)."""
    xc, yc = 28.0 + rng.uniform(0, PITCH_MM), 28.0 + rng.uniform(0, PITCH_MM)
    mask = draw(kind, xc, yc, 0.0, shape=(112, 112))
    return api.ComponentModel.from_mask(mask, PITCH_MM, symmetry=symmetry), (xc, yc)


def true_ref_xy(comp: api.ComponentModel, origin_c, x_mm, y_mm, theta_deg, scale=1.0):
    """Where the component's reference point lands when its shape is placed at the pose."""
    du, dv = comp.ref_xy_mm[0] - origin_c[0], comp.ref_xy_mm[1] - origin_c[1]
    c, s = math.cos(math.radians(theta_deg)), math.sin(math.radians(theta_deg))
    return x_mm + scale * (c * du - s * dv), y_mm + scale * (s * du + c * dv)


def _errors(r, truth_xy, truth_theta, symmetry):
    pos = math.hypot(r.x_mm - truth_xy[0], r.y_mm - truth_xy[1])
    return pos, api.angle_error_deg(r.theta_deg, truth_theta, symmetry)
