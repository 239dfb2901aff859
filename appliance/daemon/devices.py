# Opens the devices a cell profile names, through firmware_io's drivers; the plant hands in what it owns.
"""Device factories of the daemon.

The cell profile names a backend per device. The daemon always talks to the real drivers:

- encoder "can" or "sim": firmware_io.encoder.driver.CanEncoder on the profile's CAN bus (for "sim" the
  simulated node sits on python-can's virtual bus, so the driver is the same);
- panel "can" or "sim": firmware_io.panel.driver.PanelDriver on its own filtered bus; "none": no panel;
- robot "serial": firmware_io.robot.link.RobotLink on [robot] port; "sim": the same link on the pseudo-
  terminal the simulated controller opened;
- camera "sim": the camera object the plant injects; "stream": firmware_io.camera.stream.StreamCamera, the
  profile stream over TCP at [camera] stream_host:stream_port; "replay": a recording
  (firmware_io.camera.replay.ReplayCamera);
- conveyor "sim": the drive object the plant injects; "can": firmware_io.conveyor.can_drive.CanConveyorDrive,
  a CiA 402 drive on the CAN bus; "none": no drive (calibration and target practice are refused).

With CAN interface "udp_multicast" the bus spans processes: the simulated plant can run in its own process
(`appliance plant` writes a cell profile whose backends are all real drivers: can, serial, stream), and this
process then holds nothing of the simulation.

appliance/ never imports the simulation. When a profile names a "sim" backend, something outside appliance/
must run the simulated plant in this process and tell the daemon where its devices are (the virtual CAN
channel, the pty path, the camera object): a *plant provider*, registered under a name with
register_plant() (firmware_io.sim's command plugin registers "sim") or found in the entry-point group
PLANT_GROUP. It is an async context manager factory: provider(cell, product, state_dir) -> Endpoints.

The plant's endpoints stand only for the devices whose backend is "sim": a device the profile gives a real
backend is opened from the profile's own keys even when a plant runs beside it, and a real backend that
cannot open is an error naming the profile file and key, never a fall-back to the simulation.

check_devices(cell) is what can be checked of those devices without talking to them (a serial port that is
a character device, a CAN interface that exists, a recording that loads and matches [camera], a plant for
"sim" backends); `appliance run` and `appliance profiles check` both run it (appliance.config.preflight).

Every factory makes a fresh driver object, so the supervisor's restart of a device task opens the device
anew (a stopped CanEncoder or PanelDriver cannot be started again).
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import stat
from collections.abc import Callable
from contextlib import AbstractAsyncContextManager
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from appliance.config.profiles import CellProfile, ProductProfile
from appliance.config.schema import toml_repr
from appliance.daemon.supervisor import DaemonError
from firmware_io.camera.base import CameraGeometry, RangeCamera
from firmware_io.encoder import cia406
from firmware_io.encoder.driver import CanEncoder, EncoderConfig
from firmware_io.errors import DeviceError
from firmware_io.panel.driver import PanelDriver
from firmware_io.robot.link import RobotLink

PLANT_GROUP = "appliance.plants"
SIM_BACKEND = "sim"


class DeviceSetupError(DaemonError):
    """A device named by the cell profile cannot be set up (the message names the device and why)."""


@dataclass
class Endpoints:
    """Where the devices are, beyond what the cell profile says (all optional; None = from the profile)."""

    can_channel: str | None = None  # the virtual CAN channel the simulated nodes joined
    robot_port: str | None = None  # the simulated controller's pty (symlink) path
    camera: RangeCamera | None = None  # an injected camera (the simulated Ranger)
    conveyor: Any | None = None  # a firmware_io.conveyor.base.ConveyorDrive, when the cell has one
    extras: dict[str, Any] = field(default_factory=dict)  # plant-specific handles (never read by appliance/)


PlantProvider = Callable[[CellProfile, "ProductProfile | None", Path],
                         AbstractAsyncContextManager[Endpoints]]
_PLANTS: dict[str, PlantProvider] = {}


def register_plant(name: str, provider: PlantProvider) -> None:
    """Make a plant provider available to `appliance run` for cells with `name` backends."""
    _PLANTS[name] = provider


def find_plant(name: str) -> PlantProvider | None:
    if name in _PLANTS:
        return _PLANTS[name]
    for ep in entry_points(group=PLANT_GROUP):
        if ep.name == name:
            provider = ep.load()
            _PLANTS[name] = provider
            return provider
    return None


def needs_plant(cell: CellProfile) -> bool:
    return SIM_BACKEND in (cell.encoder.backend, cell.panel.backend, cell.camera.backend, cell.robot.backend,
                           cell.conveyor.backend)


def _no_plant(cell: CellProfile) -> str:
    return (f"{_where(cell)}: the cell uses \"sim\" backends, but no simulated plant is installed (register "
            f"one with appliance.daemon.devices.register_plant or the {PLANT_GROUP!r} entry-point group)")


@contextlib.asynccontextmanager
async def plant_for(cell: CellProfile, product: ProductProfile | None, state_dir: Path):
    """The endpoints of the cell's simulated devices (an empty Endpoints when it has none)."""
    if not needs_plant(cell):
        yield Endpoints()
        return
    provider = find_plant(SIM_BACKEND)
    if provider is None:
        raise DeviceSetupError(_no_plant(cell))
    async with provider(cell, product, state_dir) as endpoints:
        yield endpoints


class DeviceFactory:
    """Fresh, unstarted (or, for the robot, connected) drivers for the devices of one cell."""

    def __init__(self, cell: CellProfile, endpoints: Endpoints | None = None) -> None:
        self.cell = cell
        self.endpoints = endpoints or Endpoints()
        # The plant's virtual channel carries the sim encoder and panel nodes; the profile allows them only
        # on a "virtual" bus, where every CAN node is then simulated. A cell without sim nodes keeps its bus.
        sim_can = SIM_BACKEND in (cell.encoder.backend, cell.panel.backend)
        self.can_channel = (self.endpoints.can_channel if sim_can else None) or cell.can.channel
        if cell.camera.backend == SIM_BACKEND and self.endpoints.camera is None:
            raise DeviceSetupError(f"{cell.source}: [camera] backend = \"sim\" needs the simulated camera "
                                   "from the plant, and none was given")
        if cell.robot.backend == SIM_BACKEND and not self.endpoints.robot_port:
            raise DeviceSetupError(f"{cell.source}: [robot] backend = \"sim\" needs the simulated "
                                   "controller's port from the plant, and none was given")
        if cell.conveyor.backend == SIM_BACKEND and self.endpoints.conveyor is None:
            raise DeviceSetupError(f"{cell.source}: [conveyor] backend = \"sim\" needs the simulated drive "
                                   "from the plant, and none was given")
        # A plant's camera and drive stand in only for "sim" backends, never for a real one.
        sim_camera = cell.camera.backend == SIM_BACKEND
        self._camera: RangeCamera | None = self.endpoints.camera if sim_camera else None
        self._conveyor: Any | None = (self.endpoints.conveyor if cell.conveyor.backend == SIM_BACKEND
                                      else None)

    # ---- encoder -------------------------------------------------------------------------------------------

    def encoder(self) -> CanEncoder:
        e = self.cell.encoder
        try:
            return CanEncoder(EncoderConfig(
                self.can_channel, self.cell.can.interface, node_id=e.node_id, ticks_per_mm=e.ticks_per_mm,
                cycle_ms=e.cycle_ms, stale_periods=e.stale_periods,
                heartbeat_timeout_s=e.heartbeat_timeout_ms / 1000.0,
                heartbeat_producer_ms=e.heartbeat_producer_ms or None,
                measuring_range=e.measuring_range or None,
                listen_only=e.listen_only,
                bus_kwargs={**self.cell.can.bus_kwargs, "can_filters": [
                    {"can_id": cob, "can_mask": 0x7FF}
                    for cob in (cia406.tpdo1_cob_id(e.node_id), cia406.heartbeat_cob_id(e.node_id),
                                cia406.sdo_response_cob_id(e.node_id))]}))
        except ValueError as exc:
            raise DeviceSetupError(f"{self.cell.source}: [encoder]: {exc}") from exc

    # ---- panel ---------------------------------------------------------------------------------------------

    @property
    def has_panel(self) -> bool:
        return self.cell.panel.backend != "none"

    def panel(self) -> PanelDriver:
        p = self.cell.panel
        if not self.has_panel:
            raise DeviceSetupError(f"{self.cell.source}: [panel] backend = \"none\": the cell has no panel")
        return PanelDriver.open(self.cell.can.interface, self.can_channel, p.node_id,
                                bus_kwargs=self.cell.can.bus_kwargs, debounce_s=p.debounce_ms / 1000.0,
                                long_press_s=p.long_press_s,
                                heartbeat_timeout_s=p.heartbeat_timeout_ms / 1000.0)

    # ---- robot ---------------------------------------------------------------------------------------------

    @property
    def robot_port(self) -> str:
        if self.cell.robot.backend == SIM_BACKEND:
            return self.endpoints.robot_port or ""
        return self.cell.robot.port

    async def robot(self) -> RobotLink:
        """A connected link (DeviceInitError from the link when the port is absent or the robot silent)."""
        return await RobotLink.connect(self.robot_port, baudrate=self.cell.robot.baud)

    # ---- camera --------------------------------------------------------------------------------------------

    def camera(self) -> RangeCamera:
        """The camera (one object for the daemon's life: start() and stop() it per acquisition run)."""
        if self._camera is None:
            c = self.cell.camera
            if c.backend == "stream":
                from firmware_io.camera.stream import StreamCamera  # only a streaming camera needs it

                self._camera = StreamCamera(c.stream_host, c.stream_port,
                                            CameraGeometry(c.n_cols, c.y_pitch_mm, c.z_mm_per_count),
                                            rate_hz=c.rate_hz)
                return self._camera
            if c.backend == "genicam":
                self._camera = self._genicam_camera()
                return self._camera
            if c.backend != "replay":
                raise DeviceSetupError(f"{self.cell.source}: [camera] backend {c.backend!r} has no driver")
            from firmware_io.camera.replay import ReplayCamera  # only a replay cell needs it

            try:
                camera = ReplayCamera(c.replay_path, realtime=True)
            except DeviceError as exc:
                raise _replay_error(self.cell, exc) from exc
            check_recorded_geometry(self.cell, camera.geometry)
            self._camera = camera
        return self._camera

    def _genicam_camera(self) -> RangeCamera:
        from firmware_io.camera.genicam import GenicamCamera  # only a GigE Vision camera needs Aravis

        c = self.cell.camera
        geometry = CameraGeometry(c.n_cols, c.y_pitch_mm, c.z_mm_per_count)
        return GenicamCamera(geometry, genicam_settings(self.cell))

    @property
    def camera_geometry(self) -> CameraGeometry:
        return self.camera().geometry

    @property
    def y_col0_mm(self) -> float:
        """Belt y of column 0 (the profile's value; the simulated camera is built from the same profile)."""
        return self.cell.camera.y_col0_mm

    @property
    def conveyor(self) -> Any | None:
        """The belt drive (one object for the daemon's life), or None for a cell without one."""
        if self._conveyor is None and self.cell.conveyor.backend == "can":
            from firmware_io.conveyor.can_drive import CanConveyorDrive, CanDriveConfig  # only a CAN drive

            c = self.cell.conveyor
            self._conveyor = CanConveyorDrive(CanDriveConfig(
                self.can_channel, self.cell.can.interface, c.node_id,
                command_timeout_s=c.command_timeout_ms / 1000.0,
                heartbeat_timeout_s=c.heartbeat_timeout_ms / 1000.0, bus_kwargs=self.cell.can.bus_kwargs,
                host_node_id=c.host_node_id or None, host_heartbeat_ms=c.host_heartbeat_ms,
                consumer_heartbeat_ms=c.consumer_heartbeat_ms, abort_option=c.abort_option))
        return self._conveyor




# ---- what can be checked without talking to the devices ---------------------------------------------------


def _where(cell: CellProfile) -> str:
    return cell.source or "cell profile"


def check_serial_port(cell: CellProfile) -> None:
    """A "serial" robot's port must be a character device (a tty, or a symlink to one, e.g. by-id)."""
    r = cell.robot
    if r.backend != "serial":
        return
    what = f"{_where(cell)}: [robot] port = {toml_repr(r.port)}: cannot open"
    try:
        mode = os.stat(r.port).st_mode
    except OSError as exc:
        raise DeviceSetupError(f"{what}: {exc.strerror or exc}") from exc
    if not stat.S_ISCHR(mode):
        kind = ("a directory" if stat.S_ISDIR(mode) else "a regular file" if stat.S_ISREG(mode)
                else "a pipe or socket")
        raise DeviceSetupError(f"{what}: {kind}, not a serial device")


def check_can_interface(cell: CellProfile) -> None:
    """A socketcan bus with real nodes on it must be a network interface of this host."""
    if cell.can.interface != "socketcan" or "can" not in (cell.encoder.backend, cell.panel.backend,
                                                          cell.conveyor.backend):
        return
    try:
        socket.if_nametoindex(cell.can.channel)
    except OSError as exc:
        raise DeviceSetupError(f"{_where(cell)}: [can] channel = {toml_repr(cell.can.channel)}: no such "
                               f"network interface on this host (bring up the CAN interface first)") from exc


def check_recorded_geometry(cell: CellProfile, geometry: CameraGeometry) -> None:
    """A recording is decoded with its own geometry; the profile's [camera] must say the same, or the
    profile would describe a camera that is not the one running."""
    c = cell.camera
    for name, recorded, profiled in (("n_cols", geometry.n_cols, c.n_cols),
                                     ("y_pitch_mm", geometry.y_pitch_mm, c.y_pitch_mm),
                                     ("z_mm_per_count", geometry.z_mm_per_count, c.z_mm_per_count)):
        if not math.isclose(recorded, profiled, rel_tol=1e-9, abs_tol=0.0):
            raise DeviceSetupError(f"{_where(cell)}: [camera] {name} = {profiled:g}, but the recording "
                                   f"{c.replay_path} was made with {name} = {recorded:g}")


def check_replay(cell: CellProfile) -> None:
    """A "replay" camera's recording must load and match the profile's [camera] geometry."""
    c = cell.camera
    if c.backend != "replay":
        return
    from firmware_io.camera.replay import load_recording  # only a replay cell needs it

    try:
        geometry, _ = load_recording(c.replay_path)
    except DeviceError as exc:
        raise _replay_error(cell, exc) from exc
    check_recorded_geometry(cell, geometry)


def genicam_settings(cell: CellProfile) -> Any:
    """The GenicamSettings of a "genicam" camera's [camera] keys (batch_size: lines per buffer, rate_hz: the
    line rate unless the camera is triggered by the encoder)."""
    from firmware_io.camera.genicam import GenicamSettings

    c = cell.camera
    try:
        return GenicamSettings(
            device_id=c.genicam_device_id, lines_per_buffer=c.batch_size, pixel_format=c.genicam_pixel_format,
            line_rate_hz=0.0 if c.genicam_triggered else c.rate_hz, chunk_mode=c.genicam_chunk_mode,
            n_buffers=c.genicam_n_buffers, packet_size=c.genicam_packet_size,
            silence_timeout_s=c.genicam_silence_timeout_s)
    except ValueError as exc:
        raise DeviceSetupError(f"{_where(cell)}: [camera] {exc}") from exc


def check_genicam(cell: CellProfile) -> None:
    """A "genicam" camera's settings must be valid and Aravis loadable in this Python (the device itself is
    looked for only when the camera starts)."""
    if cell.camera.backend != "genicam":
        return
    genicam_settings(cell)
    from firmware_io.camera.genicam import check_aravis

    try:
        check_aravis()
    except DeviceError as exc:
        raise DeviceSetupError(f"{_where(cell)}: [camera] backend = \"genicam\": {exc}") from exc


def _replay_error(cell: CellProfile, exc: DeviceError) -> DeviceSetupError:
    path = cell.camera.replay_path
    why = str(exc).removeprefix(f"{path}: ")
    return DeviceSetupError(f"{_where(cell)}: [camera] replay_path = {toml_repr(path)}: {why}")


def check_plant(cell: CellProfile) -> None:
    """"sim" backends need a simulated plant installed (what plant_for would refuse)."""
    if needs_plant(cell) and find_plant(SIM_BACKEND) is None:
        raise DeviceSetupError(_no_plant(cell))


def check_devices(cell: CellProfile) -> None:
    """Everything about the cell's devices that can be checked without opening them (DeviceSetupError
    naming the profile file and key)."""
    check_plant(cell)
    check_can_interface(cell)
    check_serial_port(cell)
    check_replay(cell)
    check_genicam(cell)
