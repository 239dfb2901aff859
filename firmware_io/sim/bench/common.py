# What the benchmarks running the daemon on the simulated cell share: the --state-dir option, a taught state.
from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

from appliance.calibration.store import CalibrationStore
from appliance.teaching.store import TemplateStore
from firmware_io.sim.trial import demo_run

STATE_DIR_HELP = ("calibrated and taught state (e.g. from `appliance demo --state-dir`); default: calibrate "
                  "and teach first in a temporary one")


def add_state_dir_argument(p: argparse.ArgumentParser, help: str = STATE_DIR_HELP) -> None:
    p.add_argument("--state-dir", type=Path, default=None, help=help)


def is_taught(state_dir: Path) -> bool:
    """Whether `state_dir` holds a calibration and a template of the demo's product."""
    return CalibrationStore(state_dir).exists() and TemplateStore(state_dir).exists(demo_run.DEMO_PRODUCT)


def ensure_taught_state(state_dir: Path, seed: int) -> bool:
    """Calibrate and teach the demo's product into `state_dir` by running the demo, unless it is taught
    already (is_taught); False if the demo failed. Its output goes to stderr: stdout is the report's."""
    if is_taught(state_dir):
        return True
    print(f"preparing {state_dir}: calibrating and teaching product {demo_run.DEMO_PRODUCT} (not part of the "
          "figures)...", file=sys.stderr)
    prep = argparse.Namespace(products=1, seed=seed, state_dir=state_dir, interval=10.0, robot_speed=None,
                              log=False)
    with contextlib.redirect_stdout(sys.stderr):
        return demo_run.run(prep) == 0
