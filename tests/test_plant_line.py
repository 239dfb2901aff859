# `appliance plant --stations 2`: both stations' wire profiles, and what the line refuses to start without.
"""The two wire profiles of a line: one bus and one encoder node, station 2 with its own panel node, robot
pty, camera port, state directory, product (the one built on station 1's), OPC UA port and server name, no
drive, and the encoder read without bringing it up (a profile the daemon loads). The line is refused, with
the reason and nothing written, while station 2's state directory lacks what its daemon cannot make without
a drive."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import daemon_sim
import pytest

from appliance.calibration.store import CalibrationStore
from appliance.config.profiles import load_cell_profile
from firmware_io.sim.commands.plant import (
    PlantError,
    check_line,
    line_wire_profiles,
    serve_line,
    station_path,
    write_wire_profile,
)
from firmware_io.sim.plant.line import station_profiles


@pytest.fixture
def cell(tmp_path):
    return load_cell_profile(daemon_sim.write_cell_profile(tmp_path, opcua__enabled="true",
                                                           opcua__port="4850"))


def test_station_paths_use_write_cell_as_a_prefix(tmp_path):
    assert station_path(tmp_path / "line.toml", 1) == tmp_path / "line_station1.toml"
    assert station_path(tmp_path / "line", 2) == tmp_path / "line_station2.toml"


def test_the_two_wire_profiles_share_the_bus_and_encoder_and_keep_the_rest_apart(cell, tmp_path):
    _, second = station_profiles(cell)
    dirs = (tmp_path / "s" / "station1", tmp_path / "s" / "station2")
    one, two = line_wire_profiles(cell, second, ("A", "B"), channel="ff15::1", udp_port=40001,
                                  robot_ports=("/tmp/r1", "/tmp/r2"), camera_ports=(5001, 5002),
                                  state_dirs=dirs)
    for raw in (one, two):
        assert (raw["can"]["interface"], raw["can"]["channel"], raw["can"]["udp_port"]) == (
            "udp_multicast", "ff15::1", 40001)
        assert raw["encoder"]["backend"] == "can" and raw["encoder"]["node_id"] == cell.encoder.node_id
    assert [r["cell"]["start_product"] for r in (one, two)] == ["A", "B"]
    assert [r["cell"]["state_dir"] for r in (one, two)] == [str(d.resolve()) for d in dirs]
    assert [r["robot"]["port"] for r in (one, two)] == ["/tmp/r1", "/tmp/r2"]
    assert [r["camera"]["stream_port"] for r in (one, two)] == [5001, 5002]
    assert (one["panel"]["node_id"], two["panel"]["node_id"]) == (cell.panel.node_id, cell.panel.node_id + 1)
    assert one["conveyor"]["backend"] == "can" and two["conveyor"]["backend"] == "none"
    assert "host_node_id" not in two["conveyor"]
    assert one["encoder"].get("listen_only", False) is False and two["encoder"]["listen_only"] is True
    assert two["encoder"]["measuring_range"] == cell.sim.encoder_measuring_range
    assert (one["opcua"]["port"], two["opcua"]["port"]) == (4850, 4851)
    assert one["opcua"]["server_name"] != two["opcua"]["server_name"]
    assert one["cell"]["name"] != two["cell"]["name"]


def test_station_2s_wire_profile_loads_with_the_encoder_listen_only(cell, tmp_path):
    _, second = station_profiles(cell)
    _, two = line_wire_profiles(cell, second, ("A", "B"), channel="ff15::1", udp_port=40001,
                                robot_ports=("/tmp/r1", "/tmp/r2"), camera_ports=(5001, 5002),
                                state_dirs=(tmp_path / "s1", tmp_path / "s2"))
    loaded = load_cell_profile(write_wire_profile(tmp_path / "two.toml", two))
    assert loaded.encoder.listen_only and loaded.encoder.measuring_range == cell.sim.encoder_measuring_range
    assert loaded.conveyor.backend == "none"


def test_the_line_is_refused_without_station_2s_calibration_and_template(cell, tmp_path):
    with pytest.raises(PlantError, match=r"must already hold a calibration"):
        asyncio.run(serve_line(cell, (None, None), tmp_path / "line.toml", tmp_path / "state",
                               feed_interval_s=1.0, stop=asyncio.Event()))
    assert not list(tmp_path.glob("line*.toml"))


def test_station_2_needs_what_its_daemon_cannot_make_without_a_drive(cell, tmp_path):
    state = tmp_path / "station2"
    with pytest.raises(PlantError, match="must already hold a calibration, a target practice, the "
                                         "template and grasp of B"):
        check_line(state, "B")
    state.mkdir()
    daemon_sim.store_calibration(cell, state)
    assert CalibrationStore(state).exists()
    (state / "target_practice.json").write_text("{}")
    with pytest.raises(PlantError, match=r"hold the template and grasp of B$"):
        check_line(state, "B")
    (state / "grasp_B.json").write_text("{}")
    check_line(state, "B")


def test_the_command_says_why_it_will_not_run_a_line(cell, tmp_path):
    out = subprocess.run([sys.executable, "-m", "appliance.cli", "plant", "--stations", "2", "--cell",
                          str(cell.source), "--write-cell", str(tmp_path / "line.toml")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert "appliance plant: --stations 2:" in out.stderr and "must already hold a calibration" in out.stderr
    assert not list(tmp_path.glob("line*.toml"))
