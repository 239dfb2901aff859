# A line of two stations on one belt: station 1 assembles product A, station 2 downstream adds B's parts.
"""SimLine: two SimCells on one belt, one world, one CAN bus and one encoder.

    feeder -> [station 1: laser, arm + A's dispenser, reject gate] -> [station 2: laser, arm + B's
              dispenser, reject gate] -> end of the belt

Station 1 is a whole SimCell (the line's encoder node, the belt's drive, the feeder). Station 2 is a SimCell
built on station 1 (``upstream``): its own camera, panel node, arm with a dispenser of B's component (e.g.
sausage slices) and reject gate, all seeing the shared world from ``spacing_mm`` downstream
(station_view.StationWorld). What reaches station 2 is whatever station 1's arm really left on the belt.

An incomplete product is not finished by station 2 because it never reaches it: station 1's reject gate,
between the two stations, pushes it off the belt, as lines do (a reject leaves at the station that found
it, so the next station spends neither parts nor cycle time on it, and nothing downstream has to know why
it was rejected). ``spacing_mm`` must therefore be beyond station 1's gate and its arm's reach.

Each station's cell profile is its own (station_profiles: station 2's panel has its own node id, no encoder
node of its own to start, the line's encoder read listen-only, no drive); each station is run by its own
daemon on its own wire profile.

line_operators: the people at the line: each teaches its station once when its panel asks (station 2 with
a finished product A as the substrate: A's bread with A's components already on it), and station 1's feeds
a substrate every interval while both panels show ASSEMBLING (nothing new comes down the line while station
2 is being taught or calibrated).
"""

from __future__ import annotations

import asyncio
import contextlib
from dataclasses import replace

import numpy as np
import structlog

from appliance.config.profiles import CellProfile, ProductProfile
from firmware_io.runtime import clock
from firmware_io.sim.plant.cell import (
    CLEAR_DOWNSTREAM_MM,
    DEFAULT_FEED_INTERVAL_S,
    LINE_WATCH_S,
    SimCell,
    substrate_maker,
)
from firmware_io.sim.plant.items import make_item

log = structlog.get_logger(__name__)

DEFAULT_SPACING_MM = 2000.0  # station 2's laser downstream of station 1's: past station 1's gate (1600 mm)
GATE_CLEARANCE_MM = 150.0  # station 2's laser at least this far past station 1's reject gate line
STATION2_PANEL_OFFSET = 1  # station 2's panel node id: station 1's + this
STATION2_SEED_OFFSET = 1_000  # station 2's sensors and arm draw from their own random streams


class LineError(ValueError):
    """The two stations cannot form a line as given (the message says why)."""


def station_profiles(cell: CellProfile) -> tuple[CellProfile, CellProfile]:
    """Station 1's and station 2's cell profiles from one cell profile: station 2 has the same devices, its
    panel node at the next node id, no conveyor drive (station 1 owns the belt's), the line's encoder read
    listen-only (station 1 brings it up; its range is the node's data sheet value) and its own seed."""
    panel = replace(cell.panel, node_id=cell.panel.node_id + STATION2_PANEL_OFFSET)
    if panel.node_id > 127 or panel.node_id in (cell.encoder.node_id, cell.conveyor.node_id):
        raise LineError(f"{cell.source}: station 2's panel would be node {panel.node_id}, which is not free "
                        f"on the line's bus: give [panel] another node_id")
    encoder = replace(cell.encoder, listen_only=True, measuring_range=cell.sim.encoder_measuring_range)
    second = replace(cell, panel=panel, conveyor=replace(cell.conveyor, backend="none"), encoder=encoder,
                     sim=replace(cell.sim, seed=cell.sim.seed + STATION2_SEED_OFFSET))
    return cell, second


def check_spacing(cell: CellProfile, spacing_mm: float) -> None:
    r = cell.robot
    reach_end_mm = -r.mount_x_mm + r.reach_max_mm  # the arm's reach downstream of its laser
    gate_mm = cell.reject_gate.u_mm if cell.reject_gate.enabled else 0.0
    needed = max(reach_end_mm, gate_mm) + GATE_CLEARANCE_MM
    if not np.isfinite(spacing_mm) or spacing_mm < needed:
        raise LineError(f"station spacing {spacing_mm:g} mm: station 2's laser must lie at least {needed:g} "
                        f"mm downstream of station 1's (past its arm's reach and its reject gate)")


class SimLine:
    """Two stations on one belt (module doc). ``async with SimLine(cell, product_a, product_b) as line:``
    then hand ``line.stations[k].endpoints`` to station k+1's daemon."""

    def __init__(self, cell: CellProfile, first: ProductProfile, second: ProductProfile, *,
                 spacing_mm: float = DEFAULT_SPACING_MM, calibration_targets: tuple[int, int] = (0, 0),
                 speed_factor: float | None = None, can_interface: str = "virtual",
                 can_channel: str | None = None, can_bus_kwargs: dict[str, object] | None = None) -> None:
        check_spacing(cell, spacing_mm)
        if second.substrate.built_on and second.substrate.built_on != first.label:
            raise LineError(f"product {second.label} is built on {second.substrate.built_on!r}, not on "
                            f"{first.label!r}, which station 1 makes")
        cell1, cell2 = station_profiles(cell)
        self.spacing_mm = float(spacing_mm)
        self.products = (first, second)
        bus = {"can_interface": can_interface, "can_bus_kwargs": can_bus_kwargs}
        station1 = SimCell(cell1, first, calibration_targets=calibration_targets[0],
                           speed_factor=speed_factor, can_channel=can_channel,
                           clear_downstream_mm=spacing_mm + CLEAR_DOWNSTREAM_MM, **bus)  # type: ignore[arg-type]
        station2 = SimCell(cell2, second, calibration_targets=calibration_targets[1],
                           speed_factor=speed_factor, upstream=station1, offset_mm=spacing_mm,
                           **bus)  # type: ignore[arg-type]
        self.stations = (station1, station2)

    @property
    def world(self):
        return self.stations[0].world

    @property
    def feeder(self):
        return self.stations[0].feeder

    async def start(self) -> None:
        await self.stations[0].start()
        try:
            await self.stations[1].start()
        except BaseException:
            await self.stations[0].stop()
            raise

    async def stop(self) -> None:
        await self.stations[1].stop()
        await self.stations[0].stop()

    async def __aenter__(self) -> SimLine:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()


def finished_a_layers(product_a: ProductProfile, rng: np.random.Generator):
    """A finished product A for teaching station 2, as station 2's operator takes one off the line: A's
    substrate and its components (arranged by a person; station 2's teaching does not depend on where)."""
    from firmware_io.sim.plant.teach_operator import plan_layout

    base = substrate_maker(product_a.substrate.kind)(rng)
    comps = [make_item(product_a.component.type, rng) for _ in range(product_a.component.count)]
    layout = plan_layout(base, comps, rng)
    return base, [(c, pose) for c, pose in zip(comps, layout, strict=True)]


async def line_operators(line: SimLine, interval_s: float = DEFAULT_FEED_INTERVAL_S) -> None:
    """The people at the line (module doc): teach each station once when asked, feed while both assemble."""
    from appliance.leds import Indication
    from firmware_io.sim.plant.teach_operator import LedReader, OperatorError, TeachOperator

    loop = asyncio.get_running_loop()
    readers = [LedReader(st.panel_node) if st.panel_node is not None else None for st in line.stations]
    taught = [False, False]
    teaching: list[asyncio.Task[None] | None] = [None, None]
    next_s = loop.time()

    async def teach(k: int) -> None:
        st = line.stations[k]
        assert st.panel_node is not None and st.product is not None
        rng = np.random.default_rng([st.cell.sim.seed, 0x7EAC, k])
        fixtures = []
        if k == 0:
            substrate = substrate_maker(st.product.substrate.kind)(rng)
        else:
            substrate, fixtures = finished_a_layers(line.products[0], rng)
        comps = [make_item(st.product.component.type, rng) for _ in range(st.product.component.count)]
        op = TeachOperator(st.world, st.panel_node, long_press_s=st.cell.panel.long_press_s, rng=rng)
        try:
            report = await op.teach(substrate, comps, fixtures=fixtures)
            log.info("sim.line_operator_taught", station=k + 1, final=report.final.value)
        except OperatorError as exc:
            log.warning("sim.line_operator_gave_up", station=k + 1, error=str(exc))

    try:
        while True:
            await asyncio.sleep(LINE_WATCH_S)
            now = clock.now_s()
            showing = [Indication.ASSEMBLING if r is None else
                       r.read((Indication.IDLE, Indication.ASSEMBLING), since_s=now - 3.0) for r in readers]
            for k in (0, 1):
                if showing[k] is Indication.IDLE and not taught[k] and readers[k] is not None:
                    taught[k] = True
                    teaching[k] = loop.create_task(teach(k), name=f"sim-line-teach-{k + 1}")
            busy = any(t is not None and not t.done() for t in teaching)
            if not busy and all(s is Indication.ASSEMBLING for s in showing) and loop.time() >= next_s:
                line.feeder.feed_one()
                next_s = loop.time() + interval_s
    finally:
        for t in teaching:
            if t is not None:
                t.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await t
