# The whole simulated plant of a cell profile: belt, world, camera, encoder, panel, robot, conveyor, feeder.
"""SimCell builds every simulated device from a cell profile's device sections and its [sim] table:

    Belt --> World --> SimRanger ..................................... camera object  --> daemon
    Belt --> SimEncoderNode  --virtual CAN channel--\\
             SimPanelNode    --virtual CAN channel---> CanEncoder, PanelDriver (the daemon's real drivers)
    World <-- SimRobot on a pty (picks from its dispenser, places on the belt) <-- RobotLink (daemon)
    Belt <-- SimConveyorDrive <-- daemon
    World <-- SubstrateFeeder (puts naturally varying substrates on the belt at intervals)
    World <-- SimRejectGate (diverts what is across it downstream of the arm) <-- SimPanelNode's spare output

The daemon gets only `endpoints` (channel name, pty path, camera and conveyor objects); the simulation's
truth (world, robot placements, the substrates fed) stays here for demos, tests and benchmarks to score.
A unique virtual CAN channel per SimCell keeps several cells in one process (tests) apart.

A station further down a line (``upstream=`` the first station's SimCell, ``offset_mm`` its laser downstream
of the first's) shares the first station's belt, world and bus: it has its own camera, panel, arm and
dispenser, reject gate, but no encoder (the line's one encoder is the first station's node) and no conveyor
drive (the first station owns the belt's drive); its devices see the shared world through a StationWorld.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import os
from collections.abc import AsyncIterator, Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import structlog

from appliance.calibration.store import CalibrationStore
from appliance.config.profiles import DEFAULT_KIND, CellProfile, DispenserSection, ProductProfile
from appliance.daemon.devices import Endpoints
from firmware_io.camera.base import CameraGeometry
from firmware_io.runtime import clock
from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.conveyor import SimConveyorDrive
from firmware_io.sim.plant.encoder_node import SimEncoderNode
from firmware_io.sim.plant.items import Item, make_item
from firmware_io.sim.plant.panel_node import SimPanelNode
from firmware_io.sim.plant.ranger import SimRanger
from firmware_io.sim.plant.reject_gate import SimRejectGate
from firmware_io.sim.plant.robot import RobotMount, SimRobot, SupplyStation
from firmware_io.sim.plant.robot_arm import ArmGeometry
from firmware_io.sim.plant.station_view import StationWorld
from firmware_io.sim.plant.world import PlacedItem, World, compose_pose
from firmware_io.sim.plant.zoo import GENERATORS as PLANT_ITEMS

log = structlog.get_logger(__name__)

FEED_LEAD_S = 0.5  # a fed substrate reaches the laser this long after it is put on the belt (nominal speed)
FEED_GAP_MM = 60.0  # at least this much bare belt between consecutive substrates
CLEAR_DOWNSTREAM_MM = 1900.0  # items this far past the laser have left the cell (the arm reaches 1350 mm;
#                              scoring is done by 1400 mm): their rasters are freed
DEFAULT_FEED_INTERVAL_S = 10.0  # about what the arm needs for a product of three components
BELT_PREROLL_S = 60.0  # the simulated belt started this long before the cell
TARGET_SIGMA_XY_MM = 0.2  # calibration targets sit in a jig at the dispenser: little presentation variation
TARGET_SIGMA_THETA_DEG = 0.2
_channels = itertools.count()


def component_maker(kind: str, product: ProductProfile | None) -> Callable[[np.random.Generator], Item]:
    """What a dispenser of component ``kind`` holds: for the lone dispenser's "component", the product
    profile's component type; otherwise the plant's item of that name, or of that name with "_slice"."""
    if kind == DEFAULT_KIND:
        item_kind = product.component.type if product is not None else "cucumber_slice"
        return lambda rng: make_item(item_kind, rng)
    for name in (kind, f"{kind}_slice"):
        if name in PLANT_ITEMS:
            return lambda rng, gen=PLANT_ITEMS[name]: gen(rng)
    raise ValueError(f"the simulated plant has no item for dispenser kind {kind!r} (known items: "
                     f"{', '.join(PLANT_ITEMS)}); pass make_components")


def substrate_maker(kind: str) -> Callable[[np.random.Generator], Item]:
    """Generator of the product profile's substrate kind ("artificial_plane" is the control test's plane)."""
    if kind == "artificial_plane":
        return lambda rng: make_item("lettuce_container", rng, flat=True)
    return lambda rng: make_item(kind, rng)


class Dispenser:
    """The SimRobot's make_component: first `targets` calibration targets (rigid 35 mm discs, from a jig with
    little presentation variation), then the product's component. The controller readies each component one
    ahead, so the presentation variation switches back when the first component is made (after the last
    target was presented)."""

    def __init__(self, component_kind: str, targets: int,
                 make_component: Callable[[np.random.Generator], Item] | None = None) -> None:
        self.component_kind = component_kind
        self.make_component = make_component or (lambda rng: make_item(component_kind, rng))
        self.targets = targets
        self.made = 0
        self.robot: SimRobot | None = None
        self.supply_normal: SupplyStation | None = None

    def __call__(self, rng: np.random.Generator) -> Item:
        self.made += 1
        if self.made <= self.targets:
            return make_item("cucumber_slice", rng, artificial=True)
        if self.made == self.targets + 1 and self.robot is not None and self.supply_normal is not None:
            self.robot.supply = self.supply_normal
        return self.make_component(rng)


@dataclass(frozen=True)
class Layer:
    """An item lying on the substrate when it reaches this station, in the substrate's frame."""

    item: Item
    u_mm: float
    v_mm: float
    theta_deg: float


@dataclass(frozen=True)
class Substrate:
    """What the feeder (or the teaching operator) puts on the belt: a base item and what lies on it."""

    base: Item
    layers: tuple[Layer, ...] = ()


@dataclass
class FedSubstrate:
    placed: PlacedItem
    t_s: float  # when it was put on the belt
    index: int  # 1, 2, ... in feeding order
    layers: list[PlacedItem] = field(default_factory=list)  # items already on it (product B: A's cucumbers)

    @property
    def parts(self) -> list[PlacedItem]:
        return [self.placed, *self.layers]


@dataclass
class SubstrateFeeder:
    """Puts substrates on the belt upstream of the laser, one per interval (absolute deadlines), never
    closer than FEED_GAP_MM to the previous one."""

    world: World
    make: Callable[[np.random.Generator], Item | Substrate]
    speed_mm_s: float
    seed: int = 0
    fed: list[FedSubstrate] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng([self.seed, 0x5EED])
        self._task: asyncio.Task[None] | None = None

    def feed_one(self, *, lead_s: float = FEED_LEAD_S, theta_deg: float | None = None,
                 y_b_mm: float | None = None) -> FedSubstrate:
        made = self.make(self.rng)
        spec = made if isinstance(made, Substrate) else Substrate(made)
        item = spec.base
        now = clock.now_s()
        half_mm = 0.5 * math.hypot(*item.height_mm.shape) * item.pitch_mm
        x_b = float(self.world.belt.position_mm(now)) + lead_s * self.speed_mm_s + half_mm
        if self.fed:
            prev = self.fed[-1].placed.bbox_b_mm()
            x_b = max(x_b, prev[1] + FEED_GAP_MM + half_mm)
        theta = float(self.rng.uniform(-25.0, 25.0)) if theta_deg is None else float(theta_deg)
        y_b = float(self.rng.normal(0.0, 8.0)) if y_b_mm is None else float(y_b_mm)
        placed = self.world.place(item, x_b, y_b, theta)
        layers = [self.world.place(layer.item, *compose_pose((x_b, y_b, theta),
                                                             (layer.u_mm, layer.v_mm, layer.theta_deg)))
                  for layer in spec.layers]
        fed = FedSubstrate(placed, now, len(self.fed) + 1, layers)
        self.fed.append(fed)
        log.info("sim.substrate_fed", index=fed.index, kind=item.kind, x_b_mm=round(x_b, 1),
                 y_b_mm=round(y_b, 1), theta_deg=round(theta, 1))
        return fed

    def start(self, interval_s: float, count: int | None = None) -> None:
        if self._task is not None and not self._task.done():
            raise RuntimeError("substrate feeder already running")
        self._task = asyncio.get_running_loop().create_task(self._run(interval_s, count), name="sim-feeder")

    async def stop(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    @property
    def running(self) -> bool:
        return self._task is not None and not self._task.done()

    async def _run(self, interval_s: float, count: int | None) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time()
        n = 0
        while count is None or n < count:
            self.feed_one()
            n += 1
            deadline += interval_s
            await asyncio.sleep(max(0.0, deadline - loop.time()))


class SimCell:
    """The simulated plant. ``async with SimCell(cell, product) as sim:`` then hand ``sim.endpoints`` to the
    daemon. `product` chooses the substrate the feeder puts down and the component the dispenser holds."""

    def __init__(self, cell: CellProfile, product: ProductProfile | None = None, *,
                 speed_factor: float | None = None, calibration_targets: int = 0,
                 t0_s: float | None = None,
                 make_substrate: Callable[[np.random.Generator], Item | Substrate] | None = None,
                 make_component: Callable[[np.random.Generator], Item] | None = None,
                 make_components: Mapping[str, Callable[[np.random.Generator], Item]] | None = None,
                 nest: bool = False, can_interface: str = "virtual", can_channel: str | None = None,
                 can_bus_kwargs: dict[str, object] | None = None, upstream: SimCell | None = None,
                 offset_mm: float = 0.0, clear_downstream_mm: float = CLEAR_DOWNSTREAM_MM) -> None:
        """make_substrate / make_component replace the product profile's kinds (the trial's test
        conditions); make_components: what each dispenser kind of a cell with several [[dispensers]] holds
        (default: component_maker; make_component, when given, fills the first dispenser); nest: components
        come from a nest with the calibration jig's repeatability instead of the dispenser plate's [sim]
        variation (rigid artificial parts). can_interface / can_channel / can_bus_kwargs: the bus the
        simulated nodes join (default: a virtual channel of this process; "udp_multicast", a group address
        and {"port": ...} for a plant in its own process, see firmware_io.sim.commands.plant). upstream,
        offset_mm: this is a station offset_mm downstream of `upstream` on its line (module doc);
        clear_downstream_mm: items this far past the (first) laser are retired from the world."""
        s = cell.sim
        self.cell = cell
        self.product = product
        # The belt has been running for a while, so belt positions stay positive even after a carry-back
        # (item scans at negative belt positions come out wrong: reported to the acquisition's owner).
        self.upstream = upstream
        self.clear_downstream_mm = clear_downstream_mm
        self.world: World | StationWorld
        if upstream is None:
            self.t0_s = clock.now_s() - BELT_PREROLL_S if t0_s is None else t0_s
            self.belt = Belt(self.t0_s, cell.belt.speed_mm_s, variation=s.belt_variation, seed=s.seed)
            self.world = World(self.belt)
            self.channel = can_channel or f"{cell.can.channel}-{os.getpid()}-{next(_channels)}"
        else:
            self.t0_s, self.belt = upstream.t0_s, upstream.belt
            self.world = StationWorld(upstream.world if isinstance(upstream.world, World)
                                      else upstream.world.world, offset_mm)
            self.channel = upstream.channel
        self.can_interface = can_interface
        cam = cell.camera
        self.camera = SimRanger(self.world, geometry=CameraGeometry(cam.n_cols, cam.y_pitch_mm,
                                                                    cam.z_mm_per_count),
                                y_col0_mm=cam.y_col0_mm, tilt_deg=cam.tilt_deg, rate_hz=cam.rate_hz,
                                batch_size=cam.batch_size, seed=s.seed)
        e = cell.encoder
        self.encoder_node = None if upstream is not None else SimEncoderNode(
            self.belt, self.channel, node_id=e.node_id, ticks_per_mm=e.ticks_per_mm,
            measuring_range=s.encoder_measuring_range, cycle_ms=e.cycle_ms,
            heartbeat_ms=e.heartbeat_producer_ms or 100, seed=s.seed, interface=can_interface,
            bus_kwargs=can_bus_kwargs)
        self.panel_node = (SimPanelNode(self.channel, cell.panel.node_id, seed=s.seed,
                                        interface=can_interface, bus_kwargs=can_bus_kwargs)
                           if cell.panel.backend == "sim" else None)
        r = cell.robot
        component_kind = product.component.type if product is not None else "cucumber_slice"
        stations = cell.stations
        makers = dict(make_components or {})
        for st in stations[1:] if make_component is not None else stations:
            if st.kind not in makers:
                makers[st.kind] = component_maker(st.kind, product)
        self.component_makers = makers
        d = stations[0]
        first = make_component if make_component is not None else makers[d.kind]
        self.dispenser = Dispenser(component_kind, calibration_targets, first)

        def station(st: DispenserSection, jig: bool) -> SupplyStation:
            if jig:
                return SupplyStation(st.x_robot_mm, st.y_robot_mm, st.theta_robot_deg, TARGET_SIGMA_XY_MM,
                                     TARGET_SIGMA_THETA_DEG)
            return SupplyStation(st.x_robot_mm, st.y_robot_mm, st.theta_robot_deg,
                                 s.dispenser_sigma_xy_mm, s.dispenser_sigma_theta_deg)

        jig = station(d, True)
        supply = station(d, nest)
        more = [(station(st, nest), makers[st.kind]) for st in stations[1:]]
        self.robot = SimRobot(
            self.world, self.dispenser, more_stations=more,
            geometry=ArmGeometry(l1_mm=r.link1_mm, l2_mm=r.link2_mm, q1_limit_deg=r.joint1_limit_deg,
                                 q2_limit_deg=r.joint2_limit_deg, z_max_mm=r.z_max_mm),
            mount=RobotMount(r.mount_x_mm, r.mount_y_mm, r.mount_yaw_deg),
            supply=jig if calibration_targets else supply,
            speed_factor=r.speed_factor if speed_factor is None else speed_factor,
            pick_fail_rate=s.pick_fail_rate, drop_rate=s.drop_rate, encoder_ticks_per_mm=e.ticks_per_mm,
            belt_half_width_mm=cell.belt.half_width_mm, seed=s.seed)
        self.dispenser.robot, self.dispenser.supply_normal = self.robot, supply
        self.conveyor = SimConveyorDrive(self.belt) if upstream is None else None
        kind = product.substrate.kind if product is not None else "bread_slice"
        self.feeder = SubstrateFeeder(self.world, make_substrate or substrate_maker(kind),
                                      cell.belt.speed_mm_s, seed=s.seed)
        # The diverter downstream of the arm; its valve on the panel node's spare output (a sim panel).
        self.reject_gate = SimRejectGate(self.world, u_mm=cell.reject_gate.u_mm)
        self._started: list[object] = []
        self._reaper: asyncio.Task[None] | None = None

    @property
    def endpoints(self) -> Endpoints:
        return Endpoints(can_channel=self.channel, robot_port=self.robot.port_path, camera=self.camera,
                         conveyor=self.conveyor, extras={"sim_cell": self})

    async def start(self) -> None:
        try:
            if self.encoder_node is not None:
                await self.encoder_node.start()
                self._started.append(self.encoder_node)
            if self.panel_node is not None:
                await self.panel_node.start()
                self._started.append(self.panel_node)
            await self.robot.start()
            self._started.append(self.robot)
            self.reject_gate.start()
            if self.panel_node is not None:
                self.reject_gate.follow_panel(self.panel_node)
        except BaseException:
            await self.stop()
            raise
        if self.upstream is None:  # the first station's world is the line's
            self._reaper = asyncio.get_running_loop().create_task(self._reap(), name="sim-reaper")
        log.info("sim.cell_started", channel=self.channel, robot_port=self.robot.port_path)

    async def stop(self) -> None:
        await self.feeder.stop()
        await self.reject_gate.stop()
        if self._reaper is not None:
            self._reaper.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._reaper
            self._reaper = None
        with contextlib.suppress(Exception):
            await self.camera.stop()
        for dev in reversed(self._started):
            with contextlib.suppress(Exception):
                if isinstance(dev, SimRobot):
                    await dev.close()
                else:
                    await dev.stop()  # type: ignore[attr-defined]
        self._started.clear()

    async def __aenter__(self) -> SimCell:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def _reap(self) -> None:
        """Items far downstream have left the cell: drop them from the world so renders stay cheap (their
        PlacedItem records stay with the feeder and the robot for scoring)."""
        while True:
            await asyncio.sleep(1.0)
            p = float(self.belt.position_mm(clock.now_s()))
            for placed in self.world.items:
                if placed.bbox_b_mm()[1] < p - self.clear_downstream_mm:
                    self.world.retire(placed.id)  # frees its rasters; scoring facts stay


LINE_WATCH_S = 0.25  # the line operator looks at the panel this often


async def line_operator(sim: SimCell, interval_s: float = DEFAULT_FEED_INTERVAL_S) -> None:
    """The person at a sim cell run by `appliance run`: reads the panel as a person would (teach_operator's
    LedReader); when it asks for teaching (IDLE, no template) teaches the product once with the simulated
    teach operator (on a cell with several dispensers, stage k adds a part of the k-th dispenser's kind);
    while it shows ASSEMBLING puts a substrate on the belt every interval_s. Calibration and target practice
    are left alone."""
    from appliance.leds import Indication
    from firmware_io.sim.plant.teach_operator import LedReader, OperatorError, TeachOperator

    loop = asyncio.get_running_loop()
    next_s = loop.time()
    taught = False
    node = sim.panel_node
    reader = LedReader(node) if node is not None else None
    product = sim.product
    while True:
        await asyncio.sleep(LINE_WATCH_S)
        now = clock.now_s()
        if reader is None:
            showing = Indication.ASSEMBLING  # a cell without a panel: the line just runs
        else:
            showing = reader.read((Indication.IDLE, Indication.ASSEMBLING), since_s=now - 3.0)
        if showing is Indication.IDLE and not taught and product is not None and node is not None:
            taught = True
            rng = np.random.default_rng([sim.cell.sim.seed, 0x7EAC])
            substrate = substrate_maker(product.substrate.kind)(rng)
            n = product.component.count
            if len(sim.cell.stations) > 1:  # one of each dispenser's kind per stage, in dispenser order
                kinds = [st.kind for st in sim.cell.stations]
                comps = [sim.component_makers[kinds[k % len(kinds)]](rng) for k in range(n)]
            else:
                comps = [make_item(product.component.type, rng) for _ in range(n)]
            op = TeachOperator(sim.world, node, long_press_s=sim.cell.panel.long_press_s, rng=rng)
            try:
                report = await op.teach(substrate, comps)
                log.info("sim.line_operator_taught", final=report.final.value)
            except OperatorError as exc:
                log.warning("sim.line_operator_gave_up", error=str(exc))
        elif showing is Indication.ASSEMBLING and loop.time() >= next_s:
            sim.feeder.feed_one()
            next_s = loop.time() + interval_s


@contextlib.asynccontextmanager
async def open_plant(cell: CellProfile, product: ProductProfile | None,
                     state_dir: Path | None = None) -> AsyncIterator[Endpoints]:
    """Plant provider for `appliance run` on a cell with "sim" backends (see appliance.daemon.devices): the
    simulated cell with its line operator (line_operator: teaches once when asked, feeds a substrate every
    DEFAULT_FEED_INTERVAL_S while the daemon assembles). Its dispenser starts with calibration targets when
    the state directory holds no calibration (the operator would load the jig for a first calibration)."""
    calibrated = CalibrationStore(state_dir or cell.state_path).exists()
    targets = 0 if calibrated else cell.calibration.targets
    async with SimCell(cell, product, calibration_targets=targets) as sim:
        line = asyncio.get_running_loop().create_task(line_operator(sim), name="sim-line")
        try:
            yield sim.endpoints
        finally:
            line.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await line
