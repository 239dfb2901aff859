# The README stays true to the code: the test command CI runs, the LED table, the robot protocol's CRC.
from __future__ import annotations

from pathlib import Path

from appliance.leds import markdown_table
from firmware_io.robot import protocol

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_ci_runs_exactly_the_readme_test_command():
    ci_lines = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    command = ci_lines[-1]
    assert command.startswith("python3 -m venv .venv")
    assert f"    {command}\n" in README


def test_led_table_in_readme_is_the_one_the_daemon_uses():
    assert markdown_table().strip() in README


def test_robot_protocol_crc_is_named_in_readme():
    assert protocol.CRC_NAME in README
    assert f"0x{protocol.CRC_CHECK:04X}" in README
