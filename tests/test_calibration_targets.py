# The daemon's calibration target poses: half at tool yaw 180, so that the fit determines the target's offset.
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from appliance.calibration.fit import OFFSET_GAIN_MAX, fit, offset_gain
from appliance.config.profiles import load_cell_profile
from appliance.daemon.service import Service
from appliance.frames import Frames

PROFILES = Path(__file__).resolve().parent.parent / "profiles"


@pytest.mark.parametrize("name", ["cell_sim.toml", "cell_example_real.toml"])
def test_daemon_targets_turn_half_and_determine_the_targets_offset(name):
    cell = load_cell_profile(PROFILES / name)
    nominal = Frames.from_mount(cell.robot.mount_x_mm, cell.robot.mount_y_mm, cell.robot.mount_yaw_deg,
                                y_col0_mm=cell.camera.y_col0_mm, ticks_per_mm=cell.encoder.ticks_per_mm)
    poses = Service.calibration_targets_robot(SimpleNamespace(cell=cell, nominal=nominal))
    assert len(poses) == cell.calibration.targets and all(len(p) == 3 for p in poses)
    yaws = [p[2] for p in poses]
    assert sorted(set(yaws)) == [0.0, 180.0] and abs(yaws.count(180.0) - yaws.count(0.0)) <= 1
    xy = np.array([p[:2] for p in poses])
    assert offset_gain(xy, yaws) < OFFSET_GAIN_MAX
    # Placed this way with a tool offset, the fit returns the offset and the nominal transform.
    delta_tool = np.array([0.3, -0.2])
    c, s = np.cos(np.radians(yaws)), np.sin(np.radians(yaws))
    centres = xy + np.column_stack([c * delta_tool[0] - s * delta_tool[1],
                                    s * delta_tool[0] + c * delta_tool[1]])
    uv = np.column_stack(nominal.robot_to_conveyor(centres[:, 0], centres[:, 1]))
    cal = fit(uv, xy, ticks_per_mm=cell.encoder.ticks_per_mm, tool_yaw_deg=yaws)
    assert cal.target_offset_tool_mm == pytest.approx(tuple(delta_tool), abs=1e-6)
    np.testing.assert_allclose(cal.frames.matrix, nominal.matrix, atol=1e-8)
    assert len(cal.loo_mm) == len(poses) and max(cal.loo_mm) < 1e-6
