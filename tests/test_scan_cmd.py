# `appliance scan` end to end in real time: sim belt, camera and CAN encoder through the real drivers.
from __future__ import annotations

import json

import numpy as np
import pytest

from appliance.cli import main
from appliance.scanfile import read_scan


def _footprint(scan, threshold_mm):
    mask = np.nan_to_num(scan.range_mm, nan=0.0) > threshold_mm
    ii, jj = np.nonzero(mask)
    return mask, ii * scan.x_pitch_mm, jj * scan.y_pitch_mm


def test_scan_writes_raw_and_repaired_files_true_to_the_world(tmp_path, capsys):
    out = tmp_path / "disc.npz"
    truth_path = tmp_path / "truth.json"
    rc = main(["scan", "--item", "cucumber", "--artificial", "--seed", "4", "--variation", "0.2",
               "-o", str(out), "--truth-out", str(truth_path)])
    assert rc == 0
    raw = read_scan(tmp_path / "disc.raw.npz")
    repaired = read_scan(out)
    assert raw.meta["frame"] == "scanner" and raw.y_pitch_mm == pytest.approx(1.4)
    assert repaired.meta["frame"] == "system" and repaired.is_isotropic
    assert repaired.meta["belt_x0_mm"] == pytest.approx(raw.meta["belt_x0_mm"])
    truth = json.loads(truth_path.read_text())["items"][0]
    mask, x_mm, y_mm = _footprint(repaired, 2.5)  # the artificial disc is 5 mm thick
    # Centroid and size against the world's truth, in the scan frame the file defines.
    assert x_mm.mean() == pytest.approx(truth["x_mm"], abs=0.5)
    assert y_mm.mean() == pytest.approx(truth["y_mm"], abs=0.5)
    area_mm2 = mask.sum() * repaired.x_pitch_mm * repaired.y_pitch_mm
    assert area_mm2 == pytest.approx(truth["area_mm2"], rel=0.05)


def test_scan_refuses_bad_arguments(tmp_path, capsys):
    rc = main(["scan", "--item", "bread", "--speed", "5000", "-o", str(tmp_path / "x.npz")])
    assert rc == 2
    assert "--speed" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
