# The simulated line of two stations: one belt and world seen from two lasers, station 1's rejects gone.
"""SimLine against its own truth: what passes station 1's laser passes station 2's `spacing_mm` of belt
travel later and looks the same there (each camera with its own noise); what station 1's reject gate pushes
off never reaches station 2; station 2's profile has its own panel node, no drive and reads the line's
encoder listen-only; a spacing inside station 1's reach or gate, or a product not built on station 1's, is
refused."""

from __future__ import annotations

import asyncio
from dataclasses import replace

import daemon_sim
import numpy as np
import pytest

from appliance.config.profiles import load_cell_profile, load_product_profile
from firmware_io.runtime import clock
from firmware_io.sim.plant.items import make_item
from firmware_io.sim.plant.line import DEFAULT_SPACING_MM, LineError, SimLine, check_spacing, station_profiles
from firmware_io.sim.plant.station_view import StationBelt

PROFILES = daemon_sim.PROFILES


@pytest.fixture
def cell(tmp_path):
    return load_cell_profile(daemon_sim.write_cell_profile(tmp_path))


def products():
    return tuple(load_product_profile(PROFILES / f"product_{label}.toml") for label in "AB")


def time_at(belt, x_b_mm: float, t0_s: float) -> float:
    """When `belt`'s laser (position_mm) reaches belt point x_b_mm, to 1 ms."""
    t = t0_s + np.arange(0.0, 200.0, 0.001)
    p = belt.position_mm(t)
    k = int(np.searchsorted(p, x_b_mm))
    assert 0 < k < len(t), "the belt does not get there within 200 s"
    return float(t[k])


def heights(camera, t_s: float, half_window_s: float = 0.25) -> np.ndarray:
    batches = camera.profiles_between(t_s - half_window_s, t_s + half_window_s)
    return np.concatenate([b.range_mm for b in batches])


def test_what_passes_station_1_passes_station_2_spacing_later(cell):
    line = SimLine(cell, *products())
    s1, s2 = line.stations
    assert s2.world.world is s1.world and s2.belt is s1.belt
    now = clock.now_s()
    x_b = float(s1.belt.position_mm(now)) + 80.0
    bread = s1.world.place(make_item("bread_slice", np.random.default_rng(5)), x_b, 0.0, 20.0)
    t1 = time_at(s1.belt, x_b, now)
    t2 = time_at(StationBelt(s1.belt, DEFAULT_SPACING_MM), x_b, now)
    assert t2 - t1 == pytest.approx(DEFAULT_SPACING_MM / cell.belt.speed_mm_s, rel=0.15)  # +-10 % speed
    at_1, at_2 = heights(s1.camera, t1), heights(s2.camera, t2)
    top_1, top_2 = np.nanpercentile(at_1, 99), np.nanpercentile(at_2, 99)
    assert top_1 > 5.0 and top_2 == pytest.approx(top_1, abs=1.0)  # the same slice, seen twice
    assert np.nanmean(at_2 > 2.0) == pytest.approx(np.nanmean(at_1 > 2.0), abs=0.05)
    assert np.nanpercentile(heights(s2.camera, t1), 99) < 2.0  # not yet at station 2
    assert line.world.get(bread.id) is bread


@pytest.mark.asyncio
async def test_a_product_station_1_diverts_never_reaches_station_2(cell):
    line = SimLine(cell, *products())
    s1, s2 = line.stations
    gate_u_mm = cell.reject_gate.u_mm
    now = clock.now_s()
    x_b = float(s1.belt.position_mm(now)) - gate_u_mm  # on station 1's gate line now
    reject = s1.world.place(make_item("bread_slice", np.random.default_rng(6)), x_b, 0.0, 0.0)
    s1.reject_gate.start()
    try:
        s1.reject_gate.set_coil(True)
        for _ in range(100):
            if s1.reject_gate.diverted:
                break
            await asyncio.sleep(0.01)
        s1.reject_gate.set_coil(False)
    finally:
        await s1.reject_gate.stop()
    assert [d.placed.id for d in s1.reject_gate.diverted] == [reject.id]
    assert reject.id not in {p.id for p in s2.world.items}
    t2 = time_at(StationBelt(s1.belt, DEFAULT_SPACING_MM), x_b, now)
    assert np.nanpercentile(heights(s2.camera, t2), 99) < 2.0  # station 2's laser sees bare belt


@pytest.mark.asyncio
async def test_both_stations_come_up_on_one_bus_and_stop(cell):
    async with SimLine(cell, *products(), speed_factor=4.0) as line:
        s1, s2 = line.stations
        assert s1.encoder_node is not None and s2.encoder_node is None  # the line's one encoder
        assert s1.conveyor is not None and s2.conveyor is None and s2.endpoints.conveyor is None
        assert s2.channel == s1.channel and s2.robot.port_path != s1.robot.port_path
        assert s2.panel_node is not None and s2.panel_node.node_id == cell.panel.node_id + 1
        assert s2.dispenser.component_kind == "sausage_slice"
        assert s1.dispenser.component_kind == "cucumber_slice"
    assert s1.robot.port_path != s2.robot.port_path


def test_station_profiles_and_the_spacing_and_products_refused(cell):
    first, second = station_profiles(cell)
    assert first is cell
    assert second.panel.node_id == cell.panel.node_id + 1 and second.conveyor.backend == "none"
    assert not first.encoder.listen_only and second.encoder.listen_only  # station 1 brings the node up
    assert second.encoder.measuring_range == cell.sim.encoder_measuring_range
    assert second.sim.seed != cell.sim.seed and second.robot == cell.robot
    with pytest.raises(LineError, match="past its arm's reach and its reject gate"):
        check_spacing(cell, cell.reject_gate.u_mm)
    with pytest.raises(LineError, match="not free on the line's bus"):
        station_profiles(replace(cell, panel=replace(cell.panel, node_id=cell.encoder.node_id - 1)))
    b = products()[1]
    with pytest.raises(LineError, match="built on 'A', not on 'B'"):
        SimLine(cell, b, b)
