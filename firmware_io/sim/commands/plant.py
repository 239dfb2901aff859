# `appliance plant`: the simulated cell in a process of its own, reached only through wire protocols.
"""The simulated plant as a separate process, so the daemon's process holds nothing of the simulation.

    appliance plant --cell profiles/cell_sim.toml --write-cell /tmp/cell_wire.toml &
    appliance run --cell /tmp/cell_wire.toml

The plant runs SimCell (belt, world, camera optics, encoder, panel, robot, conveyor, feeder) and the line
operator (teaches once when the panel asks for it, feeds a substrate every --feed-interval s while the panel
shows ASSEMBLING), and serves every device on the wire a real cell would use:

- encoder and panel: CANopen nodes on python-can's udp_multicast bus, a CAN bus across the processes of one
  host (channel = an IPv6 multicast group chosen per run, so two plants on one machine stay apart);
- conveyor: a CiA 402 drive node on the same bus (firmware_io.sim.plant.conveyor_node);
- robot: the controller's line protocol on a pseudo-terminal (firmware_io.sim.plant.robot);
- camera: the profile stream over TCP on localhost (firmware_io.sim.plant.ranger_server).

It then writes --write-cell: the same cell profile with every backend set to the real driver (encoder/panel/
conveyor "can" on udp_multicast, robot "serial" on the pty, camera "stream" on the TCP port), validated by the
daemon's own loader before it is announced. The file is written atomically and removed when the plant stops
(the devices it names are gone then). One JSON line on stdout, event "plant.ready", gives its path.
SIGTERM or SIGINT stops the plant.

A line of two stations (firmware_io.sim.plant.line):

    appliance plant --stations 2 --cell profiles/cell_sim.toml --write-cell /tmp/line.toml &
    appliance run --cell /tmp/line_station1.toml &
    appliance run --cell /tmp/line_station2.toml

one belt, one encoder and one bus; station 1 makes --product (default A) and owns the belt's drive;
station 2, downstream, adds the parts of --product-2 (default: the product built on station 1's, B). Each
station's daemon has its own wire profile (--write-cell as a prefix: <stem>_station1.toml and
<stem>_station2.toml), its own state directory (<state dir>/station1, <state dir>/station2), its own panel
node and, with [opcua] enabled, its own OPC UA port (station 2: station 1's + 1) and server name.
Station 2 has no drive of its own, so its daemon cannot run what carries parts back under its laser
(calibration, target practice, component learning): its state directory must hold them already, and what
is missing is refused at start with the reason. Station 2 reads the line's encoder without bringing the node
up ([encoder] listen_only in its wire profile): station 1's daemon brings it up and restarts it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import secrets
import signal
import socket
import sys
from pathlib import Path
from typing import Any

import structlog
import tomli_w

from appliance import logs
from appliance.calibration.store import CalibrationStore
from appliance.config import examples
from appliance.config.profiles import CellProfile, load_all, load_cell_profile
from appliance.config.schema import read_toml
from appliance.errors import ApplianceError
from firmware_io.runtime import clock
from firmware_io.runtime.atomic import atomic_write

log = structlog.get_logger(__name__)

CAN_INTERFACE = "udp_multicast"
GROUP_PREFIX = "ff15:7079:7468:6f6e:6465:6d6f"  # python-can udp_multicast default, less low 32 bits
LOOPBACK = "127.0.0.1"
HOST_NODE_ID = 127  # the daemon's heartbeat id on the plant's bus, unless the cell profile names one
DEFAULT_CELL = examples.example_dir() / "cell_sim.toml"


class PlantError(ApplianceError):
    """The plant cannot be run on this cell profile (the message says why)."""


def multicast_group() -> str:
    """A transient IPv6 multicast group of its own for one plant run (the low 32 bits random)."""
    word = secrets.randbits(32)
    return f"{GROUP_PREFIX}:{word >> 16:04x}:{word & 0xFFFF:04x}"


def free_udp_port() -> int:
    """A UDP port nothing on this host uses now. A group alone does not keep two plants apart: Linux gives
    a socket bound to a port the datagrams of every group joined on that port (IPV6_MULTICAST_ALL)."""
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::", 0))
        return int(s.getsockname()[1])


def wire_profile(cell: CellProfile, *, channel: str, udp_port: int, robot_port: str, camera_port: int,
                 state_dir: Path) -> dict[str, Any]:
    """The cell profile of the running plant as the daemon must see it: the file the plant was started from,
    every simulated backend replaced by the real driver on the plant's wire endpoints."""
    raw = read_toml(cell.source)
    raw.setdefault("cell", {})
    raw["cell"]["products_dir"] = str(cell.products_path.resolve())
    raw["cell"]["state_dir"] = str(state_dir.resolve())
    raw["can"] = {**raw.get("can", {}), "interface": CAN_INTERFACE, "channel": channel, "udp_port": udp_port}
    raw["encoder"] = {**raw.get("encoder", {}), "backend": "can"}
    if cell.panel.backend == "sim":
        raw["panel"] = {**raw.get("panel", {}), "backend": "can"}
    raw["camera"] = {**raw.get("camera", {}), "backend": "stream", "stream_host": LOOPBACK,
                     "stream_port": camera_port}
    raw["robot"] = {**raw.get("robot", {}), "backend": "serial", "port": robot_port}
    # The simulated drive supervises the daemon's heartbeat as a real one would (1016h, 6007h quick stop).
    raw["conveyor"] = {**raw.get("conveyor", {}), "backend": "can", "node_id": cell.conveyor.node_id,
                       "host_node_id": cell.conveyor.host_node_id or HOST_NODE_ID}
    return raw


def write_wire_profile(path: Path, raw: dict[str, Any]) -> Path:
    """Write atomically, then load it as the daemon will: a profile the daemon refuses is not announced."""
    text = ("# Written by `appliance plant` for the plant process it runs; removed when that plant stops.\n"
            + tomli_w.dumps(raw))
    atomic_write(path, lambda fh: fh.write(text.encode()))
    try:
        load_cell_profile(path)
    except ApplianceError:
        path.unlink(missing_ok=True)
        raise
    return path


def station_path(write_cell: Path, station: int) -> Path:
    """Station k's wire profile, --write-cell used as a prefix: /tmp/line.toml -> /tmp/line_station2.toml."""
    return write_cell.with_name(f"{write_cell.stem}_station{station}{write_cell.suffix or '.toml'}")


def line_wire_profiles(cell: CellProfile, second: CellProfile, labels: tuple[str, str], *, channel: str,
                       udp_port: int, robot_ports: tuple[str, str], camera_ports: tuple[int, int],
                       state_dirs: tuple[Path, Path]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Both stations' wire profiles: station 1 as a lone cell's; station 2 its own panel node, no drive, the
    line's encoder read without bringing it up, its own OPC UA port and server name, its own product."""
    raws = []
    for k, (c, label) in enumerate(zip((cell, second), labels, strict=True)):
        raw = wire_profile(c, channel=channel, udp_port=udp_port, robot_port=robot_ports[k],
                           camera_port=camera_ports[k], state_dir=state_dirs[k])
        raw["cell"]["start_product"] = label
        raw["cell"]["name"] = f"{raw['cell'].get('name', 'cell')}-station{k + 1}"
        raws.append(raw)
    second_raw = raws[1]
    second_raw["panel"]["node_id"] = second.panel.node_id
    second_raw["conveyor"] = {key: v for key, v in second_raw["conveyor"].items() if key != "host_node_id"}
    second_raw["conveyor"]["backend"] = "none"
    # The line's encoder is station 1's to bring up; station 2 reads it, knowing its range from its data.
    second_raw["encoder"]["listen_only"] = True
    second_raw["encoder"]["measuring_range"] = cell.sim.encoder_measuring_range
    second_raw.setdefault("sim", {})["seed"] = second.sim.seed
    opcua = second_raw.setdefault("opcua", {})
    opcua["port"] = cell.opcua.port + 1
    opcua["server_name"] = f"{cell.opcua.server_name}_station2"
    return raws[0], raws[1]


def check_line(state_dir: Path, label: str) -> None:
    """What station 2's daemon needs in its state directory before the line runs (PlantError naming what
    is missing and why)."""
    missing = []
    if not CalibrationStore(state_dir).exists():
        missing.append("a calibration")
    if not (state_dir / "target_practice.json").exists():
        missing.append("a target practice")
    if not (state_dir / f"grasp_{label}.json").exists():
        missing.append(f"the template and grasp of {label}")
    if missing:
        raise PlantError(f"--stations 2: station 2 has no belt drive of its own, so its daemon cannot run "
                         f"what carries parts back under its laser; {state_dir} must already hold "
                         f"{', '.join(missing)}")


def check_simulated(cell: CellProfile) -> None:
    wrong = [f"[{name}] backend = {backend!r}" for name, backend in (
        ("encoder", cell.encoder.backend), ("camera", cell.camera.backend), ("robot", cell.robot.backend),
        ("conveyor", cell.conveyor.backend)) if backend != "sim"]
    if cell.panel.backend not in ("sim", "none"):
        wrong.append(f"[panel] backend = {cell.panel.backend!r}")
    if wrong:
        raise PlantError(f"{cell.source}: the plant simulates a cell whose devices are all \"sim\"; "
                         f"this one has {', '.join(wrong)}")


async def serve(cell: CellProfile, product_label: str | None, write_cell: Path, state_dir: Path, *,
                feed_interval_s: float, stop: asyncio.Event) -> None:
    from firmware_io.sim.plant.cell import SimCell, line_operator
    from firmware_io.sim.plant.conveyor_node import SimConveyorNode
    from firmware_io.sim.plant.ranger_server import RangerStreamServer

    products = load_all(cell.products_path).products
    label = product_label or cell.cell.start_product or (sorted(products)[0] if products else "")
    if label not in products:
        raise PlantError(f"{cell.products_path}: no product {label!r} (known: {', '.join(sorted(products))})")
    product = products[label]
    calibrated = CalibrationStore(state_dir).exists()
    targets = 0 if calibrated else cell.calibration.targets
    channel, udp_port = multicast_group(), free_udp_port()
    bus_kwargs = {"port": udp_port}
    async with SimCell(cell, product, calibration_targets=targets, can_interface=CAN_INTERFACE,
                       can_channel=channel, can_bus_kwargs=bus_kwargs) as sim:
        camera = RangerStreamServer(sim.camera, host=LOOPBACK, port=0)
        drive = SimConveyorNode(sim.conveyor, channel, cell.conveyor.node_id, interface=CAN_INTERFACE,
                                seed=cell.sim.seed, bus_kwargs=bus_kwargs)
        await camera.start()
        await drive.start()
        line: asyncio.Task[None] | None = None
        try:
            write_wire_profile(write_cell, wire_profile(cell, channel=channel, udp_port=udp_port,
                                                        robot_port=sim.robot.port_path,
                                                        camera_port=camera.port, state_dir=state_dir))
            line = asyncio.get_running_loop().create_task(line_operator(sim, feed_interval_s),
                                                          name="sim-line")
            log.info("plant.ready", cell_profile=str(write_cell), product=label, can_channel=channel,
                     udp_port=udp_port,
                     robot_port=sim.robot.port_path, camera_port=camera.port, calibrated=calibrated,
                     pid=os.getpid())
            await stop.wait()
        finally:
            write_cell.unlink(missing_ok=True)
            if line is not None:
                line.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await line
            await drive.stop()
            await camera.stop()
            log.info("plant.stopped", fed=len(sim.feeder.fed), placed=len(sim.robot.placed))


async def serve_line(cell: CellProfile, labels: tuple[str | None, str | None], write_cell: Path,
                     state_dir: Path, *, feed_interval_s: float, stop: asyncio.Event,
                     spacing_mm: float | None = None, can_interface: str = CAN_INTERFACE) -> None:
    """The line of two stations (module doc) until `stop` is set."""
    from firmware_io.sim.plant.conveyor_node import SimConveyorNode
    from firmware_io.sim.plant.line import DEFAULT_SPACING_MM, LineError, SimLine, line_operators
    from firmware_io.sim.plant.line import station_profiles as line_profiles
    from firmware_io.sim.plant.ranger_server import RangerStreamServer

    products = load_all(cell.products_path).products
    first = labels[0] or cell.cell.start_product or "A"
    built_on_first = [p.label for p in products.values() if p.substrate.built_on == first]
    second_label = labels[1] or (sorted(built_on_first)[0] if built_on_first else "")
    for label in (first, second_label):
        if label not in products:
            raise PlantError(f"{cell.products_path}: no product {label!r} for the line (known: "
                             f"{', '.join(sorted(products))})")
    try:
        _, second = line_profiles(cell)
    except LineError as exc:
        raise PlantError(str(exc)) from exc
    dirs = (state_dir / "station1", state_dir / "station2")
    check_line(dirs[1], second_label)
    targets = 0 if CalibrationStore(dirs[0]).exists() else cell.calibration.targets
    channel, udp_port = multicast_group(), free_udp_port()
    try:
        line = SimLine(cell, products[first], products[second_label], calibration_targets=(targets, 0),
                       spacing_mm=DEFAULT_SPACING_MM if spacing_mm is None else spacing_mm,
                       can_interface=can_interface, can_channel=channel, can_bus_kwargs={"port": udp_port})
    except LineError as exc:
        raise PlantError(str(exc)) from exc

    paths = (station_path(write_cell, 1), station_path(write_cell, 2))
    async with line:
        s1, s2 = line.stations
        cameras = [RangerStreamServer(st.camera, host=LOOPBACK, port=0) for st in line.stations]
        assert s1.conveyor is not None
        drive = SimConveyorNode(s1.conveyor, channel, cell.conveyor.node_id, interface=can_interface,
                                seed=cell.sim.seed, bus_kwargs={"port": udp_port})
        for camera in cameras:
            await camera.start()
        await drive.start()
        operators: asyncio.Task[None] | None = None
        try:
            raws = line_wire_profiles(cell, second, (first, second_label), channel=channel, udp_port=udp_port,
                                      robot_ports=(s1.robot.port_path, s2.robot.port_path),
                                      camera_ports=(cameras[0].port, cameras[1].port), state_dirs=dirs)
            for path, raw in zip(paths, raws, strict=True):
                write_wire_profile(path, raw)
            operators = asyncio.get_running_loop().create_task(line_operators(line, feed_interval_s),
                                                               name="sim-line")
            log.info("plant.ready", cell_profile=str(paths[0]), cell_profile_2=str(paths[1]), product=first,
                     product_2=second_label, spacing_mm=line.spacing_mm, can_channel=channel,
                     udp_port=udp_port, state_dirs=[str(d) for d in dirs], pid=os.getpid())
            await stop.wait()
        finally:
            for path in paths:
                path.unlink(missing_ok=True)
            if operators is not None:
                operators.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await operators
            await drive.stop()
            for camera in cameras:
                await camera.stop()
            log.info("plant.stopped", fed=len(line.feeder.fed), placed_1=len(s1.robot.placed),
                     placed_2=len(s2.robot.placed))


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    from firmware_io.sim.plant.cell import DEFAULT_FEED_INTERVAL_S

    p = subparsers.add_parser(
        "plant", help="run the simulated cell in its own process, on the wire protocols of a real cell",
        description=__doc__.split("\n\n")[0] if __doc__ else None)
    p.add_argument("--cell", type=Path, default=DEFAULT_CELL,
                   help="a cell profile whose devices are \"sim\" (default: profiles/cell_sim.toml)")
    p.add_argument("--product", default=None,
                   help="product label (default: [cell] start_product, else the first)")
    p.add_argument("--write-cell", type=Path, required=True,
                   help="where to write the cell profile the daemon is started with")
    p.add_argument("--state-dir", type=Path, default=None,
                   help="the daemon's state directory (default: the profile's [cell] state_dir): a stored "
                        "calibration means no calibration targets in the dispenser")
    p.add_argument("--stations", type=int, choices=(1, 2), default=1,
                   help="1: one cell; 2: a line of two stations on one belt (see the description)")
    p.add_argument("--product-2", default=None,
                   help="--stations 2: station 2's product (default: the product built on station 1's)")
    p.add_argument("--feed-interval", type=float, default=DEFAULT_FEED_INTERVAL_S,
                   help=f"seconds between substrates while assembling (default {DEFAULT_FEED_INTERVAL_S:g})")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    logs.configure(json_stdout=True, level=logging.INFO)
    try:
        cell = load_cell_profile(args.cell)
        check_simulated(cell)
        if args.feed_interval <= 0:
            raise PlantError(f"--feed-interval {args.feed_interval:g} must be > 0 s")
    except ApplianceError as exc:
        print(f"appliance plant: {exc}", file=sys.stderr)
        return 2
    state_dir = (args.state_dir or cell.state_path).expanduser()

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        if args.stations == 2:
            await serve_line(cell, (args.product, args.product_2), args.write_cell, state_dir,
                             feed_interval_s=args.feed_interval, stop=stop)
        else:
            await serve(cell, args.product, args.write_cell, state_dir, feed_interval_s=args.feed_interval,
                        stop=stop)

    try:
        clock.run(main())
    except ApplianceError as exc:
        print(f"appliance plant: {exc}", file=sys.stderr)
        return 2
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    add_parser(subparsers)

