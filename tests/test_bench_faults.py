# `appliance bench faults`: a cheap fault kind through the command, the JSON report's fields, detection.
from __future__ import annotations

import json
import subprocess
import sys

import daemon_sim
import numpy as np
import pytest

from appliance.config.profiles import load_cell_profile
from firmware_io.sim.bench import fault_kinds, faults
from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.encoder_node import SimEncoderNode

CHEAP = ("encoder_silent", "robot_line_garbage")  # cheap kinds; the command test runs the first


def test_the_campaign_has_the_fault_kinds_it_must_and_cheap_ones_for_this_test():
    must = {"can_frames_lost", "can_bus_off", "encoder_silent", "encoder_reset", "panel_unplugged",
            "robot_cable_pulled", "robot_controller_restart", "camera_stream_cut", "camera_stream_garbled",
            "disk_full_template_save", "power_cut", "daemon_stall", "cpu_starved"}
    assert must <= set(fault_kinds.KINDS) and len(fault_kinds.KINDS) >= 20
    assert all(fault_kinds.KINDS[k].cheap for k in CHEAP)
    assert all(k.detect for k in fault_kinds.KINDS.values())


def test_an_unknown_kind_is_refused_naming_it():
    proc = subprocess.run([sys.executable, "-m", "appliance.cli", "bench", "faults", "--only", "no_such"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "unknown fault kind(s) no_such" in proc.stderr and "encoder_silent" in proc.stderr


def test_a_slipping_belt_puts_the_roller_and_its_encoder_ahead_of_the_items():
    belt = Belt(0.0, 100.0)
    belt.slip(1.0, 2.0, 0.1)
    t = np.array([0.5, 1.0, 2.0, 3.0, 10.0])
    ahead = belt.roller_position_mm(t) - belt.position_mm(t)
    assert np.allclose(ahead, [0.0, 0.0, 100.0 * 0.1 / 0.9, 200.0 * 0.1 / 0.9, 200.0 * 0.1 / 0.9])
    node = SimEncoderNode(belt, "unused", node_id=5, ticks_per_mm=40.0)
    assert node.true_count_at(10.0) == round(float(belt.roller_position_mm(10.0)) * 40.0)
    with pytest.raises(ValueError, match="fraction"):
        belt.slip(4.0, 1.0, 1.0)


@pytest.mark.timeout(110)
def test_a_cheap_fault_is_detected_and_reported(tmp_path):
    cell = load_cell_profile(daemon_sim.PROFILES / "cell_sim.toml")
    state = tmp_path / "state"
    daemon_sim.store_all(cell, state)
    cmd = [sys.executable, "-m", "appliance.cli", "bench", "faults", "--json", "--only", CHEAP[0],
           "--state-dir", str(state), "--interval", "7"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=105)
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads(proc.stdout)
    assert [r["kind"] for r in report["runs"]] == [CHEAP[0]]
    for r in report["runs"]:
        assert "error" not in r, r
        assert set(r) >= {"what", "detected", "detect_s", "detected_by", "daemon_did", "products",
                          "recovered", "recovery_s", "nominal_scan_to_done_s", "state", "safe_stop"}
        p = r["products"]
        assert set(p) >= {"fed", "complete", "incomplete_marked", "lost_unmarked", "placed_twice",
                          "placed_off_substrates"}
        assert p["fed"] >= 2 and p["complete"] >= 1
        assert p["placed_twice"] == 0
        assert r["state"] == {"template_unchanged": True, "temp_files_left": []}
    silent = report["runs"][0]
    # No position for 1.5 s: the encoder driver's stale fault comes within a few of its 0.1 s limits.
    assert silent["detected"] and silent["detected_by"].startswith("encoder.fault")
    assert 0.0 <= silent["detect_s"] < 1.0
    assert silent["recovered"] and silent["recovery_s"] > 0
    assert silent["daemon_did"].get("encoder.fault", 0) >= 1
    # The defects list is the report's own reading of the runs.
    assert report["defects"] == faults.defects(report["runs"])


def test_a_span_the_daemon_names_as_unscanned_marks_the_substrates_it_overlaps():
    subs = [faults.SubstrateTruth(i, x0, x0 + 100.0, -50.0, 50.0, 0.0)
            for i, x0 in enumerate((0.0, 300.0, 600.0))]
    events = [{"event": "acquisition.not_scanned", "_epoch": 0, "from_mm": 250.0, "to_mm": 320.0},
              {"event": "acquisition.not_scanned", "_epoch": 0, "from_mm": "bad", "to_mm": 1.0}]
    assert faults._marks(events, subs) == {1: ["acquisition.not_scanned"]}
