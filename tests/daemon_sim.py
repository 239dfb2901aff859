# Test helpers for whole-daemon scenarios: a temporary sim cell profile and a stored calibration + template.
"""The stored state a restarted daemon resumes from, made without running the slow procedures:

- calibration: an exact fit of the simulated arm's true mount (what a perfect calibration would find);
- template of product A: taught offline from rendered scans (firmware_io/sim/bench/teach_scenarios.py), same
  frames as
  the camera's;
- grasp: the simulated gripper holds a component at its centroid, laid as in the component scan when the
  tool yaw is the scan angle minus the mount yaw.

Tests may read the simulation's truth; the daemon under test never does.
"""

from __future__ import annotations

import asyncio
import json
import re
import socket
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from appliance.calibration.fit import fit
from appliance.calibration.store import CalibrationStore
from appliance.config.profiles import CellProfile, load_cell_profile, load_product_profile
from appliance.frames import ComponentGrasp, Frames, wrap_deg
from appliance.teaching.store import TemplateStore
from appliance.teaching.teach import teach
from firmware_io.sim.bench import teach_scenarios as teaching_sim

REPO = Path(__file__).resolve().parent.parent
PROFILES = REPO / "profiles"
COMPONENT_SCAN_THETA_DEG = 30.0


def write_cell_profile(tmp_path: Path, **overrides: str) -> Path:
    """cell_sim.toml with the state dir in tmp_path, products from the repository, and key overrides
    given as table__key="TOML value" (e.g. encoder__stale_periods="50")."""
    text = (PROFILES / "cell_sim.toml").read_text()
    overrides = {"cell__state_dir": json.dumps(str(tmp_path / "state")),
                 "cell__products_dir": json.dumps(str(PROFILES)),
                 "cell__numba_cache_dir": json.dumps(str(tmp_path / "numba")),
                 # asyncio pacing jitter of the simulated node on a loaded 2-core box (see tools/rig.py)
                 "encoder__stale_periods": "50", **overrides}
    for name, value in overrides.items():
        table, key = name.split("__")
        pattern = re.compile(rf"(\[{table}\][^\[]*?^){key}\s*=.*?$", re.S | re.M)
        text, n = pattern.subn(lambda m, k=key, v=value: f"{m.group(1)}{k} = {v}", text, count=1)
        assert n == 1, f"no key {key} in [{table}] of cell_sim.toml"
    path = tmp_path / "cell_test.toml"
    path.write_text(text)
    return path


def true_frames(cell: CellProfile) -> Frames:
    r = cell.robot
    return Frames.from_mount(r.mount_x_mm, r.mount_y_mm, r.mount_yaw_deg, y_col0_mm=cell.camera.y_col0_mm,
                             ticks_per_mm=cell.encoder.ticks_per_mm)


def store_calibration(cell: CellProfile, state_dir: Path) -> Frames:
    f = true_frames(cell)
    uv = np.array([[500, 60], [700, 200], [900, 100], [650, 30], [800, 230], [600, 150]], float)
    xy = np.array([f.conveyor_to_robot(u, v) for u, v in uv])
    CalibrationStore(state_dir).save(fit(uv, xy, ticks_per_mm=cell.encoder.ticks_per_mm))
    return f


def store_template_a(cell: CellProfile, state_dir: Path, seed: int = 3) -> None:
    sc = teaching_sim.product_a(seed)
    sc.teach_poses = [(120.0, 125.0, 0.0)] * len(sc.teach_poses)  # the line loads slices about this way up

    def scene(pose, n):
        out = [(sc.substrate, *pose)]
        out += [(sc.components[k], *teaching_sim.on(pose, sc.locals_[k])) for k in range(n)]
        return out

    n = len(sc.components)
    sub = teaching_sim.scan_of(scene(sc.teach_poses[0], 0), 1)
    stages = [teaching_sim.scan_of(scene(sc.teach_poses[k], k), 10 + k) for k in range(1, n + 1)]
    comp = teaching_sim.scan_of([(sc.comp_item, 60.0, 60.0, COMPONENT_SCAN_THETA_DEG)], 3)
    template = teach("A", sub, stages, comp)
    TemplateStore(state_dir).save(template)
    grasp = ComponentGrasp((0.0, 0.0), wrap_deg(COMPONENT_SCAN_THETA_DEG - cell.robot.mount_yaw_deg))
    (state_dir / "grasp_A.json").write_text(json.dumps(grasp.to_json()))


def profiles(tmp_path: Path, **overrides: str):
    path = write_cell_profile(tmp_path, **overrides)
    return load_cell_profile(path), load_product_profile(PROFILES / "product_A.toml"), path


def store_practice(state_dir: Path, mean_error_mm: float = 1.0) -> None:
    """A passed target practice, so a resumed daemon assembles at once."""
    doc = {"shots": 3, "mean_error_mm": mean_error_mm, "max_error_mm": mean_error_mm * 1.5,
           "errors_mm": [mean_error_mm] * 3, "symmetry": 0, "product": "A"}
    (state_dir / "target_practice.json").write_text(json.dumps(doc))


def store_all(cell: CellProfile, state_dir: Path, *, practice_mm: float = 1.0) -> None:
    state_dir.mkdir(parents=True, exist_ok=True)
    store_calibration(cell, state_dir)
    store_template_a(cell, state_dir)
    store_practice(state_dir, practice_mm)


def free_port() -> int:
    """A TCP port on the loopback that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def until(predicate: Callable[[], bool], what: str, timeout_s: float) -> None:
    """Wait until predicate() is true, polling every 50 ms; AssertionError naming `what` after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.05)
