# The cell's coordinate frames (belt/scan, conveyor, robot) and the component grasp, as pure functions.
"""Coordinate frames.

Belt frame (what a scan measures; it moves with the belt)
    A scanned point at scan-frame (x_s, y_s) of a scan whose meta says ``belt_x0_mm`` has belt coordinate
    ``X = belt_x0_mm + x_s``: the encoder position (mm) at which it crossed the laser plane. ``y_s`` is across
    the belt. The scanner images on forward travel only. The system frame shares the scan's origin, so
    system-frame mm are scan-frame mm.

Conveyor frame (fixed in the cell, origin on the laser plane)
    At encoder position ``p_mm = count / ticks_per_mm`` a belt point (X, y_s) lies ``u = p_mm - X`` mm
    downstream of the laser, ``v = y_s`` across. The scan x axis maps to -u, so scan -> conveyor is a
    reflection (a ccw turn in the scan frame is a cw turn in (u, v)).

Robot frame
    ``(x_r, y_r) = A (u, v) + t`` with A a 2x2 matrix from calibration: a rotation (possibly with reflection)
    times scales that should be ~1. A scale != 1 along u means the encoder's ticks_per_mm is off: the belt
    really moved ``scale_u`` times what the counts said, so the true value is ``ticks_per_mm / scale_u``.
    The belt's forward direction in the robot frame is A (1, 0) (what the robot's SetBelt wants), and the
    sign of det(A F) (F = diag(-1, 1), scan -> conveyor) says whether a ccw turn in the scan frame is ccw
    (+1) or cw (-1) in the robot frame.

Component grasp (paper 3.2, part acquisition)
    During component learning the robot picks components from the dispenser and places each with the tool
    at a known robot pose at a known count; the scans give each one's reference point (footprint centroid)
    and turn. From those, :func:`grasp_sample` derives where the reference point sat in the tool frame for
    that pick, and :func:`average_grasp` the mean over the picks (in the tool frame; yaw on the circle).
    The dispenser presents every component a little differently (the simulated one 1.5 mm / 2 deg, 1 sigma),
    which no software removes per pick; what averaging removes is the bias a single learning pick would put
    on every later placement. Later picks are assumed to hold the component the mean way, so
    :func:`place_pose` turns "reference point at (x_s, y_s) in a new scan, turned by theta_deg relative to how
    it lay in the component scan" into the tool pose for PlaceTrack, and :func:`component_from_tool` is its
    inverse. Target-practice shots are further picks with a known tool pose and a measured result:
    :func:`fold_samples` adds them to the running mean.

Counts are the encoder counts shared by the host's encoder and the robot controller's tracking input.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from appliance.errors import ApplianceError

_REFLECT_X = np.array([[-1.0, 0.0], [0.0, 1.0]])  # scan (x, y) -> conveyor (u, v) direction part
MIN_SCALE = 0.5  # a calibrated axis scale outside [MIN_SCALE, MAX_SCALE] is a broken fit, not a cell
MAX_SCALE = 2.0


class FramesError(ApplianceError):
    """A transform between the cell's frames is missing, singular or nonsensical."""


def wrap_deg(angle_deg: float) -> float:
    """Angle into [-180, 180)."""
    return (float(angle_deg) + 180.0) % 360.0 - 180.0


def _rot(theta_deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(theta_deg)), math.sin(math.radians(theta_deg))
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class Frames:
    """Conveyor -> robot transform, and the encoder scale the conveyor coordinates were measured with."""

    a: tuple[tuple[float, float], tuple[float, float]]  # 2x2, rows: (a11, a12), (a21, a22)
    t_mm: tuple[float, float]
    ticks_per_mm: float  # what count / ticks_per_mm meant when the conveyor points were measured

    def __post_init__(self) -> None:
        m = np.asarray(self.a, dtype=float)
        if m.shape != (2, 2) or not np.isfinite(m).all():
            raise FramesError(f"frames: A must be a finite 2x2 matrix, got {self.a!r}")
        if len(self.t_mm) != 2 or not all(math.isfinite(v) for v in self.t_mm):
            raise FramesError(f"frames: t_mm must be two finite numbers, got {self.t_mm!r}")
        if not (math.isfinite(self.ticks_per_mm) and self.ticks_per_mm > 0):
            raise FramesError(f"frames: ticks_per_mm must be positive, got {self.ticks_per_mm!r}")
        if abs(np.linalg.det(m)) < 1e-6:
            raise FramesError(f"frames: A is singular (det {np.linalg.det(m):.3g}): {self.a!r}")

    # ---- construction ----------------------------------------------------------------------------------

    @classmethod
    def from_matrix(cls, a: np.ndarray, t_mm: np.ndarray | tuple[float, float],
                    ticks_per_mm: float) -> Frames:
        m = np.asarray(a, dtype=float)
        if m.shape != (2, 2):
            raise FramesError(f"frames: A must be 2x2, got shape {m.shape}")
        t = np.asarray(t_mm, dtype=float).reshape(-1)
        return cls(((float(m[0, 0]), float(m[0, 1])), (float(m[1, 0]), float(m[1, 1]))),
                   (float(t[0]), float(t[1])), float(ticks_per_mm))

    @classmethod
    def from_mount(cls, mount_x_mm: float, mount_y_mm: float, mount_yaw_deg: float, *, y_col0_mm: float,
                   ticks_per_mm: float) -> Frames:
        """The nominal transform from the cell profile's robot mount (the calibration's starting guess).

        The mount maps robot -> the belt ground frame (x along the belt, upstream positive, at belt
        position 0; y across, centre line 0): ground = R(yaw) robot + (mount_x, mount_y). A ground point is
        u = -gx downstream of the laser and scan column y_s = gy - y_col0_mm.
        """
        r_inv = _rot(-mount_yaw_deg)
        a = r_inv @ _REFLECT_X
        t = r_inv @ (np.array([0.0, y_col0_mm]) - np.array([mount_x_mm, mount_y_mm]))
        return cls.from_matrix(a, t, ticks_per_mm)

    # ---- the matrices ----------------------------------------------------------------------------------

    @property
    def matrix(self) -> np.ndarray:
        return np.asarray(self.a, dtype=float)

    @property
    def translation(self) -> np.ndarray:
        return np.asarray(self.t_mm, dtype=float)

    @property
    def scan_matrix(self) -> np.ndarray:
        """Linear part of scan/belt (x_s, y_s) -> robot: A F."""
        return self.matrix @ _REFLECT_X

    @property
    def orientation_sign(self) -> int:
        """+1 when a ccw turn in the scan frame is ccw in the robot frame, -1 when the map reflects."""
        return 1 if np.linalg.det(self.scan_matrix) > 0 else -1

    @property
    def scale_u(self) -> float:
        """Robot mm per conveyor mm along the belt; != 1 means ticks_per_mm is off."""
        return float(np.linalg.norm(self.matrix[:, 0]))

    @property
    def scale_v(self) -> float:
        """Robot mm per conveyor mm across the belt (the camera's y pitch)."""
        return float(np.linalg.norm(self.matrix[:, 1]))

    @property
    def skew_deg(self) -> float:
        """How far the images of the u and v axes are from perpendicular (0 for a similarity)."""
        c = float(self.matrix[:, 0] @ self.matrix[:, 1]) / (self.scale_u * self.scale_v)
        return 90.0 - math.degrees(math.acos(max(-1.0, min(1.0, abs(c)))))

    @property
    def belt_forward_deg(self) -> float:
        """Direction of belt travel in the robot frame (A applied to (1, 0)), for SetBelt."""
        d = self.matrix[:, 0]
        return wrap_deg(math.degrees(math.atan2(d[1], d[0])))

    @property
    def corrected_ticks_per_mm(self) -> float:
        """Encoder ticks per true mm of belt travel, as the calibration measured it."""
        return self.ticks_per_mm / self.scale_u

    def set_belt_args(self) -> tuple[float, float]:
        """(dir_deg, ticks_per_mm) for the robot's SetBelt: its tracking moves count / tpm along dir."""
        return self.belt_forward_deg, self.corrected_ticks_per_mm

    def check_plausible(self) -> None:
        """Refuse a transform whose axis scales are far from 1 (a mismatched target, not a real cell)."""
        for name, s in (("u (along the belt)", self.scale_u), ("v (across the belt)", self.scale_v)):
            if not MIN_SCALE <= s <= MAX_SCALE:
                raise FramesError(f"frames: scale along {name} is {s:.3f}, outside {MIN_SCALE}..{MAX_SCALE}: "
                                  f"the targets were probably matched to the wrong measurements")

    # ---- points ----------------------------------------------------------------------------------------

    def p_mm(self, count: float) -> float:
        return float(count) / self.ticks_per_mm

    def conveyor_to_robot(self, u_mm: Any, v_mm: Any) -> tuple[Any, Any]:
        u, v = np.asarray(u_mm, dtype=float), np.asarray(v_mm, dtype=float)
        (a11, a12), (a21, a22) = self.a
        x = a11 * u + a12 * v + self.t_mm[0]
        y = a21 * u + a22 * v + self.t_mm[1]
        return (float(x), float(y)) if x.ndim == 0 else (x, y)

    def robot_to_conveyor(self, x_mm: Any, y_mm: Any) -> tuple[Any, Any]:
        inv = np.linalg.inv(self.matrix)
        dx = np.asarray(x_mm, dtype=float) - self.t_mm[0]
        dy = np.asarray(y_mm, dtype=float) - self.t_mm[1]
        u = inv[0, 0] * dx + inv[0, 1] * dy
        v = inv[1, 0] * dx + inv[1, 1] * dy
        return (float(u), float(v)) if u.ndim == 0 else (u, v)

    def belt_to_robot(self, x_belt_mm: Any, y_s_mm: Any, count: float) -> tuple[Any, Any]:
        """Where belt point (X, y_s) is in the robot frame when the encoder reads `count`."""
        return self.conveyor_to_robot(self.p_mm(count) - np.asarray(x_belt_mm, dtype=float), y_s_mm)

    def robot_to_belt(self, x_mm: Any, y_mm: Any, count: float) -> tuple[Any, Any]:
        """The belt point (X, y_s) under robot point (x_r, y_r) when the encoder reads `count`."""
        u, v = self.robot_to_conveyor(x_mm, y_mm)
        x_belt = self.p_mm(count) - np.asarray(u, dtype=float)
        return (float(x_belt), v) if x_belt.ndim == 0 else (x_belt, v)

    def scan_to_robot(self, x_s_mm: Any, y_s_mm: Any, belt_x0_mm: float, count: float) -> tuple[Any, Any]:
        """Scan point (x_s, y_s) of a scan starting at belt_x0_mm, in the robot frame at `count`."""
        return self.belt_to_robot(belt_x0_mm + np.asarray(x_s_mm, dtype=float), y_s_mm, count)

    def downstream_mm(self, x_belt_mm: float, count: float) -> float:
        """u of a belt point at `count`: how far past the laser it is."""
        return self.p_mm(count) - float(x_belt_mm)

    # ---- directions ------------------------------------------------------------------------------------

    def scan_dir_to_robot_deg(self, theta_scan_deg: float) -> float:
        """Direction in the robot frame of the scan-frame direction theta_scan_deg (exact for any A)."""
        d = self.scan_matrix @ np.array([math.cos(math.radians(theta_scan_deg)),
                                         math.sin(math.radians(theta_scan_deg))])
        return wrap_deg(math.degrees(math.atan2(d[1], d[0])))

    def robot_dir_to_scan_deg(self, theta_robot_deg: float) -> float:
        d = np.linalg.solve(self.scan_matrix, np.array([math.cos(math.radians(theta_robot_deg)),
                                                          math.sin(math.radians(theta_robot_deg))]))
        return wrap_deg(math.degrees(math.atan2(d[1], d[0])))

    def vector_scan_to_robot(self, dx_s_mm: float, dy_s_mm: float) -> np.ndarray:
        return self.scan_matrix @ np.array([dx_s_mm, dy_s_mm], dtype=float)

    def vector_robot_to_scan(self, dx_mm: float, dy_mm: float) -> np.ndarray:
        return np.linalg.solve(self.scan_matrix, np.array([dx_mm, dy_mm], dtype=float))

    # ---- persistence -----------------------------------------------------------------------------------

    def to_json(self) -> dict[str, Any]:
        return {"a": [list(self.a[0]), list(self.a[1])], "t_mm": list(self.t_mm),
                "ticks_per_mm": self.ticks_per_mm}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Frames:
        return cls.from_matrix(np.asarray(d["a"], dtype=float), np.asarray(d["t_mm"], dtype=float),
                               float(d["ticks_per_mm"]))


# ---- the component grasp -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class GraspSample:
    """One pick measured through the chain: where the component's reference point sat in the tool frame
    (robot mm, x along the tool yaw) and the tool yaw that would have laid it as in the component scan."""

    ref_tool_mm: tuple[float, float]
    tool_yaw_deg: float
    source: str = "learning"  # "learning" (component-learning stage), "practice" (a target-practice shot)

    def to_json(self) -> dict[str, Any]:
        return {"ref_tool_mm": list(self.ref_tool_mm), "tool_yaw_deg": self.tool_yaw_deg,
                "source": self.source}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> GraspSample:
        ref = [float(v) for v in d["ref_tool_mm"]]
        yaw = float(d["tool_yaw_deg"])
        if len(ref) != 2 or not all(math.isfinite(v) for v in (*ref, yaw)):
            raise FramesError(f"grasp sample: bad values {d!r}")
        return cls((ref[0], ref[1]), yaw, str(d.get("source", "learning")))


@dataclass(frozen=True)
class ComponentGrasp:
    """How the gripper holds a component from the dispenser (learned once per component type).

    ref_tool_mm: the component's reference point in the tool frame (x along the tool yaw), robot mm.
    tool_yaw_deg: the tool yaw (robot frame) that lays the component as it lay in the component scan.
    samples: the picks the estimate averages (see average_grasp); empty for a grasp given directly. The
    dispenser presents every component a little differently, so one pick's offset is that pick's scatter;
    the mean of n picks carries 1/sqrt(n) of it as a bias into every later placement.
    symmetry: the component's rotational symmetry the yaw was averaged under (0: yaw carries no information).
    """

    ref_tool_mm: tuple[float, float]
    tool_yaw_deg: float
    samples: tuple[GraspSample, ...] = ()
    symmetry: int = 1

    @property
    def n_samples(self) -> int:
        return max(1, len(self.samples))

    @property
    def spread_xy_mm(self) -> tuple[float, float] | None:
        """Sample standard deviation of the samples' reference point along the tool x and y axes: the
        dispenser's presentation repeatability (None with fewer than 2 samples)."""
        if len(self.samples) < 2:
            return None
        ref = np.array([s.ref_tool_mm for s in self.samples])
        sd = ref.std(axis=0, ddof=1)
        return float(sd[0]), float(sd[1])

    @property
    def spread_deg(self) -> float | None:
        """Sample standard deviation of the samples' yaw (modulo the symmetry period); None with fewer than
        2 samples or for a circular component."""
        period = _period_deg(self.symmetry)
        if len(self.samples) < 2 or period == 0.0:
            return None
        d = np.array([_wrap_period(s.tool_yaw_deg - self.tool_yaw_deg, period) for s in self.samples])
        return float(math.sqrt(float(np.sum(d * d)) / (len(d) - 1)))

    def spread_summary(self) -> dict[str, Any]:
        sxy, sdeg = self.spread_xy_mm, self.spread_deg
        return {"samples": self.n_samples,
                "spread_xy_mm": None if sxy is None else [round(v, 3) for v in sxy],
                "spread_deg": None if sdeg is None else round(sdeg, 3)}

    def to_json(self) -> dict[str, Any]:
        return {"ref_tool_mm": list(self.ref_tool_mm), "tool_yaw_deg": self.tool_yaw_deg,
                "symmetry": self.symmetry, **self.spread_summary(),
                "sample_list": [s.to_json() for s in self.samples]}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> ComponentGrasp:
        ref = [float(v) for v in d["ref_tool_mm"]]
        yaw = float(d["tool_yaw_deg"])
        if len(ref) != 2 or not all(math.isfinite(v) for v in (*ref, yaw)):
            raise FramesError(f"component grasp: bad values {d!r}")
        samples = tuple(GraspSample.from_json(s) for s in d.get("sample_list", ()))
        symmetry = int(d.get("symmetry", 1))
        if symmetry < 0:
            raise FramesError(f"component grasp: symmetry must be >= 0, got {symmetry}")
        return cls((ref[0], ref[1]), yaw, samples, symmetry)


def _period_deg(symmetry: int) -> float:
    return 0.0 if symmetry <= 0 else 360.0 / symmetry


def _wrap_period(angle_deg: float, period_deg: float) -> float:
    """Angle into [-period/2, period/2)."""
    return (float(angle_deg) + 0.5 * period_deg) % period_deg - 0.5 * period_deg


def average_grasp(samples: Sequence[GraspSample], *, symmetry: int) -> ComponentGrasp:
    """The grasp as the mean of samples: reference points averaged in the tool frame, yaws averaged on the
    circle modulo the symmetry period (a two-fold part at yaw 179 and -179 is one orientation, 180). For a
    circular part (symmetry 0) the yaw says nothing about the part, so the first sample's yaw is kept."""
    if not samples:
        raise FramesError("component grasp: no samples to average")
    if symmetry < 0:
        raise FramesError(f"component grasp: symmetry must be >= 0, got {symmetry}")
    ref = np.mean(np.array([s.ref_tool_mm for s in samples], dtype=float), axis=0)
    period = _period_deg(symmetry)
    yaw0 = samples[0].tool_yaw_deg
    if period == 0.0:
        yaw = yaw0
    else:
        k = 360.0 / period  # angles times k live on the full circle
        z = np.mean([np.exp(1j * math.radians(k * s.tool_yaw_deg)) for s in samples])
        if abs(z) < 1e-9:
            raise FramesError("component grasp: the samples' yaws cancel out (no mean orientation)")
        mean = math.degrees(math.atan2(z.imag, z.real)) / k
        yaw = yaw0 + _wrap_period(mean - yaw0, period)  # the representative nearest the first sample
    return ComponentGrasp((float(ref[0]), float(ref[1])), wrap_deg(yaw), tuple(samples), int(symmetry))


def fold_samples(grasp: ComponentGrasp, more: Sequence[GraspSample]) -> ComponentGrasp:
    """The running mean over the grasp's samples and `more` (a grasp given without samples counts as one)."""
    base = grasp.samples or (GraspSample(grasp.ref_tool_mm, grasp.tool_yaw_deg, "given"),)
    return average_grasp((*base, *more), symmetry=grasp.symmetry)


@dataclass(frozen=True)
class ToolPose:
    """Arguments of PlaceTrack: the tool pose (robot frame) at encoder count `count`."""

    x_mm: float
    y_mm: float
    theta_deg: float
    count: int


def grasp_sample(frames: Frames, tool: ToolPose, ref_xy_robot_mm: tuple[float, float],
                 turn_scan_deg: float = 0.0, source: str = "learning") -> GraspSample:
    """One grasp sample from a release: the tool let go at `tool`, and the chain then measured the
    component's reference point at ref_xy_robot_mm (robot frame at tool.count) turned turn_scan_deg (scan
    frame, ccw) from how it lay in the component scan."""
    d = np.array(ref_xy_robot_mm, dtype=float) - np.array([tool.x_mm, tool.y_mm])
    g = _rot(-tool.theta_deg) @ d
    yaw = wrap_deg(tool.theta_deg - frames.orientation_sign * turn_scan_deg)
    return GraspSample((float(g[0]), float(g[1])), yaw, source)


def learn_grasp(frames: Frames, tool: ToolPose, ref_xy_scan_mm: tuple[float, float],
                belt_x0_mm: float, *, symmetry: int = 1) -> ComponentGrasp:
    """The grasp from the component-learning placement: the tool released the component at `tool` (robot
    pose at tool.count, belt stopped or tracked) and the component scan (starting at belt_x0_mm) put its
    reference point at ref_xy_scan_mm. A grasp of one sample (see average_grasp for more)."""
    ref_r = frames.scan_to_robot(ref_xy_scan_mm[0], ref_xy_scan_mm[1], belt_x0_mm, tool.count)
    return average_grasp([grasp_sample(frames, tool, ref_r)], symmetry=symmetry)


def place_pose(frames: Frames, grasp: ComponentGrasp, ref_xy_scan_mm: tuple[float, float],
               belt_x0_mm: float, theta_deg: float, count: int) -> ToolPose:
    """The PlaceTrack tool pose that puts the component's reference point on scan point ref_xy_scan_mm of a
    scan starting at belt_x0_mm, turned by theta_deg (scan frame, ccw) from how it lay in the component
    scan, expressed at encoder count `count`."""
    yaw = wrap_deg(grasp.tool_yaw_deg + frames.orientation_sign * theta_deg)
    ref_r = np.array(frames.scan_to_robot(ref_xy_scan_mm[0], ref_xy_scan_mm[1], belt_x0_mm, count))
    tool_xy = ref_r - _rot(yaw) @ np.array(grasp.ref_tool_mm)
    return ToolPose(float(tool_xy[0]), float(tool_xy[1]), yaw, int(count))


def component_from_tool(frames: Frames, grasp: ComponentGrasp, tool: ToolPose) -> tuple[float, float, float]:
    """Inverse of place_pose: where the component's reference point lands (belt X, y_s) and its turn
    theta_deg (scan frame) relative to the component scan, for a release at `tool`."""
    ref_r = np.array([tool.x_mm, tool.y_mm]) + _rot(tool.theta_deg) @ np.array(grasp.ref_tool_mm)
    x_belt, y_s = frames.robot_to_belt(ref_r[0], ref_r[1], tool.count)
    theta = wrap_deg(frames.orientation_sign * (tool.theta_deg - grasp.tool_yaw_deg))
    return float(x_belt), float(y_s), theta
