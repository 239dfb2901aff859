# The cell and product profiles: every key the daemon reads, with its type, range and default (see schema.py).
#
# A cell profile (profiles/cell_*.toml) describes one machine: which backend drives each device ("sim" for
# the simulated cell, a real driver otherwise), the CAN bus and node ids, the encoder scale, the camera, the
# robot's geometry and limits, the belt, and where state and the Numba cache live. A product profile
# (profiles/product_*.toml) describes one product the cell can be taught: its label, substrate, component,
# search method and the tolerances under which a placement or the whole cell is refused.
from __future__ import annotations

import ipaddress
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

from appliance.config.schema import TABLE, Invalid, internal, key, load_toml
from appliance.errors import ProfileError
from firmware_io.camera.genicam_framing import PIXEL_FORMATS as GENICAM_PIXEL_FORMATS

# A product label becomes a template file name, so it is restricted to a safe, short file-name alphabet.
LABEL_PATTERN = r"[A-Za-z0-9][A-Za-z0-9_-]{0,31}"
NAME_PATTERN = LABEL_PATTERN

# python-can interface names we have tested. virtual: in-process only (the sim nodes and the drivers in one
# process); udp_multicast: a bus across processes of one host (the simulated plant in its own process, as
# `appliance plant` runs it), channel = the IPv6/IPv4 multicast group; socketcan: a real bus.
CAN_INTERFACES = ("virtual", "udp_multicast", "socketcan")
CAN_BITRATES = (125_000, 250_000, 500_000, 1_000_000)
ENCODER_BACKENDS = ("sim", "can")                 # sim: simulated node on the virtual bus + the CAN driver
PANEL_BACKENDS = ("sim", "can", "none")           # none: no panel; teaching only through the command line
# stream: profiles over TCP (firmware_io.camera.stream); genicam: GigE Vision through Aravis (camera.genicam)
CAMERA_BACKENDS = ("sim", "stream", "replay", "genicam")
CONVEYOR_BACKENDS = ("sim", "can", "none")        # can: a CiA 402 velocity-mode drive on the CAN bus
ROBOT_BACKENDS = ("sim", "serial")                # sim: simulated controller on a pseudo-terminal
SERIAL_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)

SUBSTRATE_KINDS = ("bread_slice", "lettuce_container", "artificial_plane")
COMPONENT_TYPES = ("cucumber_slice", "sausage_slice", "chicken_diagonal", "chicken_strip")
SEARCH_METHODS = ("improved", "paper")
SYMMETRIES = ("auto", 0, 1, 2)                    # 0 circular, 1 unique orientation, 2 two-fold

CELL_PREFIX = "cell_"
PRODUCT_PREFIX = "product_"


def _expand(path: str) -> Path:
    return Path(os.path.expanduser(path))


# ---------------------------------------------------------------- cell profile


@dataclass(frozen=True, kw_only=True)
class CellSection:
    name: str = key(pattern=NAME_PATTERN, doc="short name of this cell, shown in logs")
    state_dir: str = key(doc="templates and calibration; under systemd use /var/lib/appliance")
    numba_cache_dir: str = key(doc="compiled kernels; $NUMBA_CACHE_DIR, when set, wins")
    products_dir: str = key(".", doc="product profiles, relative to this file's directory")
    start_product: str = key("", pattern=f"|{LABEL_PATTERN}", doc="assembled at start; empty = last taught")


@dataclass(frozen=True, kw_only=True)
class CanSection:
    interface: str = key(choices=CAN_INTERFACES)
    channel: str = key(pattern=r"\S+")
    bitrate: int = key(500_000, choices=CAN_BITRATES, doc="informative on socketcan (set with ip link)")
    # Linux hands a socket bound to a UDP port every multicast group joined on that port, so two buses on one
    # host stay apart only by their ports (python-can's default is 43113).
    udp_port: int = key(43113, ge=1024, le=65_535, doc="udp_multicast only: the bus's UDP port")

    def check(self) -> None:
        if self.interface == "udp_multicast":
            try:
                multicast = ipaddress.ip_address(self.channel).is_multicast
            except ValueError:
                multicast = False
            if not multicast:
                raise Invalid("channel", "must be an IP multicast group address (e.g. \"239.74.163.2\" or "
                              "\"ff15::6173\") for interface = \"udp_multicast\"")

    @property
    def bus_kwargs(self) -> dict[str, int]:
        """Extra python-can Bus arguments of this interface."""
        return {"port": self.udp_port} if self.interface == "udp_multicast" else {}


@dataclass(frozen=True, kw_only=True)
class EncoderSection:
    backend: str = key(choices=ENCODER_BACKENDS)
    node_id: int = key(ge=1, le=127)
    ticks_per_mm: float = key(40.0, gt=0, le=100_000)
    cycle_ms: int = key(2, ge=1, le=65_535, doc="TPDO1 period (6200h), written at bring-up")
    stale_periods: int = key(5, ge=1, le=1000, doc="this many periods without a position is a fault")
    heartbeat_timeout_ms: float = key(500.0, gt=0, le=60_000)
    heartbeat_producer_ms: int = key(100, ge=0, le=65_535, doc="written to 1017h; 0 = leave the node's")
    measuring_range: int = key(0, ge=0, le=2**32, doc="counts before wrap; 0 = read 6002h from the node")
    listen_only: bool = key(False, doc="read a node another host brings up (a line's shared encoder): no "
                                       "NMT, no SDO; needs measuring_range")

    def check(self) -> None:
        if self.heartbeat_producer_ms and self.heartbeat_timeout_ms < 2 * self.heartbeat_producer_ms:
            raise Invalid("heartbeat_timeout_ms",
                          f"must be at least twice heartbeat_producer_ms ({2 * self.heartbeat_producer_ms})")
        if self.measuring_range == 1:
            raise Invalid("measuring_range", "must be 0 (read from the node) or at least 2")
        if self.listen_only and not self.measuring_range:
            raise Invalid("listen_only", "needs measuring_range > 0: a driver that only listens reads no "
                                         "6002h from the node")


@dataclass(frozen=True, kw_only=True)
class PanelSection:
    backend: str = key(choices=PANEL_BACKENDS)
    node_id: int = key(ge=1, le=127)
    debounce_ms: float = key(30.0, ge=1, le=500)
    long_press_s: float = key(1.5, ge=0.5, le=10)
    heartbeat_timeout_ms: float = key(1000.0, ge=50, le=60_000)


@dataclass(frozen=True, kw_only=True)
class CameraSection:
    backend: str = key(choices=CAMERA_BACKENDS)
    rate_hz: float = key(1000.0, gt=0, le=100_000)
    tilt_deg: float = key(35.0, gt=0, lt=90)
    batch_size: int = key(10, ge=1, le=10_000)
    n_cols: int = key(179, ge=1, le=8192)
    y_col0_mm: float = key(-125.0, ge=-5000, le=5000)
    y_pitch_mm: float = key(1.4, gt=0, le=100)
    z_mm_per_count: float = key(0.05, gt=0, le=10)
    replay_path: str = key("", doc="recorded stream, for backend = replay")
    stream_host: str = key("127.0.0.1", pattern=r"\S+", doc="the camera's address, for backend = stream")
    stream_port: int = key(0, ge=0, le=65_535, doc="its profile-stream TCP port, for backend = stream")
    # backend = genicam (batch_size is the lines per buffer, rate_hz the line rate):
    genicam_device_id: str = key("", doc="Aravis device id (Vendor-Model-Serial) or IP address; \"\" = the "
                                         "first camera found")
    genicam_pixel_format: str = key("Coord3D_C16", choices=tuple(sorted(GENICAM_PIXEL_FORMATS)),
                                    doc="the range image's PFNC pixel format")
    genicam_chunk_mode: str = key("auto", choices=("auto", "on", "off"),
                                  doc="per-line EncoderValue and Timestamp chunks: auto = where the camera "
                                      "has them, on = refuse a camera without them")
    genicam_triggered: bool = key(False, doc="true: the camera's line trigger is the encoder, rate_hz is not "
                                             "written to it")
    genicam_n_buffers: int = key(32, ge=2, le=4096, doc="buffers in the stream's pool")
    genicam_packet_size: int = key(0, ge=0, le=65_535, doc="GVSP packet bytes; 0 = the largest the path "
                                                          "carries")
    genicam_silence_timeout_s: float = key(2.0, gt=0, le=60, doc="no buffer this long from a free-running "
                                                                 "camera is a stream fault")

    def check(self) -> None:
        if self.backend == "replay" and not self.replay_path:
            raise Invalid("replay_path", "must name a recording when backend = \"replay\"")
        if self.backend == "stream" and not self.stream_port:
            raise Invalid("stream_port", "must name the camera's TCP port when backend = \"stream\"")
        if self.genicam_packet_size and self.genicam_packet_size < 576:
            raise Invalid("genicam_packet_size", "must be 0 (negotiate) or 576..65535")


@dataclass(frozen=True, kw_only=True)
class ConveyorSection:
    """The belt drive the daemon commands (forward, stop, and reverse to carry calibration targets and
    practice shots back through the laser)."""

    backend: str = key("none", choices=CONVEYOR_BACKENDS,
                       doc="sim: the plant's drive; can: CiA 402 drive; none: calibration impossible")
    node_id: int = key(30, ge=1, le=127)
    heartbeat_timeout_ms: float = key(1000.0, ge=50, le=60_000)
    command_timeout_ms: float = key(200.0, ge=10, le=10_000, doc="a speed command unanswered this long fails")
    host_node_id: int = key(0, ge=0, le=127, doc="can: the host's own heartbeat id, which the drive "
                                                 "supervises (1016h) and stops the belt without; 0: not "
                                                 "supervised")
    host_heartbeat_ms: int = key(100, ge=10, le=65_535, doc="can: the host's heartbeat period")
    consumer_heartbeat_ms: int = key(1000, ge=20, le=65_535,
                                     doc="can: the drive reacts after this long without the host's heartbeat "
                                         "(longer than the host's worst stall)")
    abort_option: int = key(3, choices=(0, 1, 2, 3), doc="can: 6007h, the drive's reaction to a lost host: "
                                                          "0 none, 1 fault, 2 disable voltage, 3 quick stop")


def min_reach_mm(link1_mm: float, link2_mm: float, joint2_limit_deg: float) -> float:
    """Closest the tool can come to the shoulder axis with the elbow at its limit."""
    c = math.cos(math.radians(min(joint2_limit_deg, 180.0)))
    return math.sqrt(max(0.0, link1_mm**2 + link2_mm**2 + 2 * link1_mm * link2_mm * c))


@dataclass(frozen=True, kw_only=True)
class RobotSection:
    backend: str = key(choices=ROBOT_BACKENDS)
    port: str = key("", doc="serial device; the sim backend opens its own pseudo-terminal")
    baud: int = key(115200, choices=SERIAL_BAUDS)
    link1_mm: float = key(425.0, gt=0, le=3000)
    link2_mm: float = key(375.0, gt=0, le=3000)
    joint1_limit_deg: float = key(150.0, gt=0, le=180)
    joint2_limit_deg: float = key(147.0, gt=0, le=180)
    reach_min_mm: float = key(240.0, ge=0, le=6000, doc="planning limit, at least the kinematic minimum")
    reach_max_mm: float = key(790.0, gt=0, le=6000, doc="planning limit, at most link1 + link2")
    z_max_mm: float = key(200.0, gt=0, le=2000, doc="top of the quill stroke above the belt plane")
    z_travel_mm: float = key(100.0, gt=0, le=2000, doc="travel height between stations")
    speed_factor: float = key(1.0, gt=0, le=1, doc="fraction of the controller's rated joint speeds")
    # Nominal robot -> belt ground frame (ground = R(yaw) * robot + (x, y)): the sim's truth and the
    # calibration's starting guess; the calibration measures the real transform.
    mount_x_mm: float = key(-700.0, ge=-10_000, le=10_000)
    mount_y_mm: float = key(450.0, ge=-10_000, le=10_000)
    mount_yaw_deg: float = key(180.0, ge=-360, le=360)
    # The reject bin, where a picked part that will not be placed is released (robot frame, at travel
    # height). Both 0 (the shoulder, never reachable): worked out from the calibrated frames, 60 mm off the
    # belt edge nearer the robot.
    reject_x_mm: float = key(0.0, ge=-10_000, le=10_000, doc="reject bin x; 0 and 0 = beside the belt")
    reject_y_mm: float = key(0.0, ge=-10_000, le=10_000, doc="reject bin y; 0 and 0 = beside the belt")

    @property
    def reject_xy_robot(self) -> tuple[float, float] | None:
        """The configured reject bin, or None when it is to be worked out from the frames."""
        if self.reject_x_mm == 0.0 and self.reject_y_mm == 0.0:
            return None
        return (self.reject_x_mm, self.reject_y_mm)

    def check(self) -> None:
        if self.reject_xy_robot is not None:
            from appliance.motion.jobs import REJECT_REACH_MARGIN_MM  # the motion queue's own rule

            r_mm = math.hypot(self.reject_x_mm, self.reject_y_mm)
            margin_mm = REJECT_REACH_MARGIN_MM
            lo_mm, hi_mm = self.reach_min_mm + margin_mm, self.reach_max_mm - margin_mm
            if not lo_mm <= r_mm <= hi_mm:
                raise Invalid("reject_x_mm", f"and reject_y_mm = {self.reject_y_mm:g} are {r_mm:.0f} mm from "
                              f"the shoulder: the reject bin must be {REJECT_REACH_MARGIN_MM:g} mm inside "
                              f"[reach_min_mm, reach_max_mm], i.e. within [{lo_mm:g}, {hi_mm:g}] mm")
        if self.backend == "serial" and not self.port:
            raise Invalid("port", "must name the serial device when backend = \"serial\"")
        if self.reach_max_mm > self.link1_mm + self.link2_mm:
            total_mm = self.link1_mm + self.link2_mm
            raise Invalid("reach_max_mm", f"must be <= link1_mm + link2_mm ({total_mm:g})")
        kinematic_mm = min_reach_mm(self.link1_mm, self.link2_mm, self.joint2_limit_deg)
        if self.reach_min_mm < kinematic_mm:
            raise Invalid("reach_min_mm", f"must be >= {kinematic_mm:.1f}, the closest the arm can reach "
                          f"with joint2_limit_deg = {self.joint2_limit_deg:g}")
        if self.reach_min_mm >= self.reach_max_mm:
            raise Invalid("reach_min_mm", f"must be < reach_max_mm ({self.reach_max_mm:g})")
        if self.z_travel_mm > self.z_max_mm:
            raise Invalid("z_travel_mm", f"must be <= z_max_mm ({self.z_max_mm:g})")


DEFAULT_KIND = "component"       # the kind of a product's only component, and of a lone [dispenser]
MAX_DISPENSERS = 16              # the robot protocol's PICK index range


@dataclass(frozen=True, kw_only=True)
class DispenserSection:
    """Where a supply station presents each new component, in robot coordinates, and which kind it holds."""

    kind: str = key(DEFAULT_KIND, pattern=NAME_PATTERN, doc="the component kind it holds (ham, cheese, ...); "
                                                            "the name teaching gives the kind it learns here")
    x_robot_mm: float = key(150.0, ge=-5000, le=5000)
    y_robot_mm: float = key(-420.0, ge=-5000, le=5000)
    theta_robot_deg: float = key(0.0, ge=-180, le=180)
    grasp_samples: int = key(3, ge=1, le=20, doc="components placed and scanned to learn the grasp")
    size_mm: float = key(100.0, gt=0, le=1000, doc="diameter of the plate a part is presented on: "
                                                   "two dispensers' plates may not overlap")

    @property
    def xy_robot(self) -> tuple[float, float]:
        return (self.x_robot_mm, self.y_robot_mm)


@dataclass(frozen=True, kw_only=True)
class BeltSection:
    speed_mm_s: float = key(100.0, gt=0, le=2000, doc="nominal forward speed")
    half_width_mm: float = key(150.0, gt=0, le=2000, doc="usable half width either side of the centre line")


@dataclass(frozen=True, kw_only=True)
class RejectGateSection:
    """A diverter downstream of the arm, switched by the panel node's auxiliary output bit 1: an incomplete
    product is pushed off the belt there."""

    enabled: bool = key(False, doc="the cell has a reject gate on the panel node's auxiliary output bit 1")
    u_mm: float = key(1600.0, gt=0, le=100_000, doc="its line, mm downstream of the laser (past the arm's "
                                                     "reach)")
    margin_mm: float = key(20.0, ge=0, le=1000, doc="out this far before a product's leading edge and after "
                                                    "its tail")


@dataclass(frozen=True, kw_only=True)
class RecordsSection:
    """The production records (records.sqlite3 in the state directory): how much is kept."""

    max_products: int = key(1_000_000, ge=1, le=10**10, doc="products kept; the oldest are deleted beyond it")
    max_bytes: int = key(256 * 1024 * 1024, ge=1024 * 1024, le=2**50, doc="the database's size kept")
    queue_max: int = key(1000, ge=1, le=10**6, doc="products waiting for the writer thread before a new one "
                                                   "is refused (logged in full)")


@dataclass(frozen=True, kw_only=True)
class OpcUaSection:
    """The OPC UA server a plant's SCADA/MES reads the PackML state and PackTags from."""

    def check(self) -> None:
        for i, net in enumerate(self.clients):
            try:
                ipaddress.ip_network(net, strict=False)
            except ValueError as exc:
                raise Invalid("clients", f"item {i}, {net!r}, is not an address or network (CIDR)") from exc

    enabled: bool = key(False, doc="serve OPC UA")
    host: str = key("0.0.0.0", pattern=r"\S+", doc="the address to listen on")
    port: int = key(4840, ge=1, le=65_535)
    clients: tuple[str, ...] = key((), doc="the addresses or networks (CIDR) the SCADA/MES connects from; "
                                           "the unit's drop-in lets exactly these in (loopback always)")
    cert_dir: str = key("opcua/pki", doc="the server's certificate and key, generated when missing "
                                         "(relative: to the state directory)")
    users_file: str = key("", doc="password hashes of the users who may write (relative: to this profile's "
                                  "directory); \"\" = none")
    writer_certs_dir: str = key("", doc="client certificates whose holders may write; \"\" = none")
    server_name: str = key("appliance", pattern=NAME_PATTERN)
    namespace_uri: str = key("urn:appliance:packml", pattern=r"\S+")
    own_thread: bool = key(True, doc="run the server on a thread of its own, off the daemon's event loop")
    publish_period_s: float = key(0.1, ge=0.01, le=10, doc="how often the counters are sampled")
    speed_window_s: float = key(60.0, ge=1, le=3600, doc="Status.CurMachSpeed: products per minute over this")
    command_timeout_s: float = key(5.0, ge=0.1, le=60, doc="a command the daemon has not answered by then is "
                                                           "refused")
    records_slots: int = key(10, ge=1, le=100, doc="the newest products shown under Records")


@dataclass(frozen=True, kw_only=True)
class CalibrationSection:
    targets: int = key(6, ge=3, le=50)
    max_residual_mm: float = key(1.0, gt=0, le=20)


@dataclass(frozen=True, kw_only=True)
class SimSection:
    seed: int = key(0, ge=0, le=2**32 - 1)
    belt_variation: float = key(0.0, ge=0, lt=1, doc="+-fraction of random belt speed variation")
    pick_fail_rate: float = key(0.0, ge=0, le=1, doc="picks that find no vacuum")
    drop_rate: float = key(0.0, ge=0, le=1, doc="components lost between pick and place")
    dispenser_sigma_xy_mm: float = key(1.5, ge=0, le=50, doc="1-sigma variation of the presented pose")
    dispenser_sigma_theta_deg: float = key(2.0, ge=0, le=45)
    encoder_measuring_range: int = key(2**24, ge=2, le=2**32)


@dataclass(frozen=True, kw_only=True)
class CellProfile:
    cell: CellSection = field(default_factory=CellSection, metadata=TABLE)
    can: CanSection = field(default_factory=CanSection, metadata=TABLE)
    encoder: EncoderSection = field(default_factory=EncoderSection, metadata=TABLE)
    panel: PanelSection = field(default_factory=PanelSection, metadata=TABLE)
    camera: CameraSection = field(default_factory=CameraSection, metadata=TABLE)
    conveyor: ConveyorSection = field(default_factory=ConveyorSection, metadata=TABLE)
    robot: RobotSection = field(default_factory=RobotSection, metadata=TABLE)
    dispenser: DispenserSection = field(default_factory=DispenserSection, metadata=TABLE)
    # Several supply stations, one per component kind ([[dispensers]]); none: the one [dispenser] above.
    dispensers: tuple[DispenserSection, ...] = field(default=(), metadata=TABLE)
    belt: BeltSection = field(default_factory=BeltSection, metadata=TABLE)
    calibration: CalibrationSection = field(default_factory=CalibrationSection, metadata=TABLE)
    reject_gate: RejectGateSection = field(default_factory=RejectGateSection, metadata=TABLE)
    records: RecordsSection = field(default_factory=RecordsSection, metadata=TABLE)
    opcua: OpcUaSection = field(default_factory=OpcUaSection, metadata=TABLE)
    sim: SimSection = field(default_factory=SimSection, metadata=TABLE)  # only sim backends read it
    source: str = internal()

    def check(self) -> None:
        if self.panel.backend != "none" and self.panel.node_id == self.encoder.node_id:
            raise Invalid("node_id", "is already the encoder's node id", table="panel")
        if self.conveyor.backend == "can" and self.conveyor.node_id in (self.encoder.node_id,
                                                                         self.panel.node_id):
            raise Invalid("node_id", "is already the encoder's or the panel's node id", table="conveyor")
        cv = self.conveyor
        if cv.backend == "can" and cv.host_node_id:
            if cv.host_node_id in (self.encoder.node_id, self.panel.node_id, cv.node_id):
                raise Invalid("host_node_id", "is already the encoder's, the panel's or the drive's node id",
                              table="conveyor")
            if cv.consumer_heartbeat_ms < 2 * cv.host_heartbeat_ms:
                raise Invalid("consumer_heartbeat_ms", f"must be at least twice host_heartbeat_ms "
                              f"({cv.host_heartbeat_ms})", table="conveyor")
        can_nodes = (self.encoder.backend, self.panel.backend, self.conveyor.backend)
        if self.can.interface == "virtual" and "can" in can_nodes:
            raise Invalid("interface", "is in-process only and has no real node; use backend = \"sim\" on "
                          "the encoder, panel and conveyor, or \"udp_multicast\" for a plant in its own "
                          "process", table="can")
        if self.can.interface != "virtual" and "sim" in (self.encoder.backend, self.panel.backend):
            raise Invalid("interface", "cannot host the sim encoder or panel node; they need \"virtual\"",
                          table="can")
        self._check_dispensers()

    def _check_dispensers(self) -> None:
        if self.dispensers and self.dispenser != DispenserSection():
            raise Invalid("dispensers", "and [dispenser] are both given: list every supply station as a "
                          "[[dispensers]] entry (with its kind), or give the one [dispenser]",
                          show_value=False)
        if len(self.dispensers) > MAX_DISPENSERS:
            raise Invalid("dispensers", f"lists {len(self.dispensers)} supply stations; the robot addresses "
                          f"at most {MAX_DISPENSERS}", show_value=False)
        r = self.robot
        seen: dict[str, int] = {}
        stations = self.stations
        for i, d in enumerate(stations):
            if d.kind in seen:
                raise Invalid("dispensers", f"entry {i + 1} has kind = {d.kind!r}, as entry "
                              f"{seen[d.kind] + 1} has: each kind comes from one dispenser", show_value=False)
            seen[d.kind] = i
            reach_mm = math.hypot(*d.xy_robot)
            if not r.reach_min_mm <= reach_mm <= r.reach_max_mm:
                bounds = f"[{r.reach_min_mm:g}, {r.reach_max_mm:g}] mm ([robot] reach_min_mm, reach_max_mm)"
                if self.dispensers:
                    raise Invalid("dispensers", f"entry {i + 1} ({d.kind}) at ({d.x_robot_mm:g}, "
                                  f"{d.y_robot_mm:g}) is {reach_mm:.0f} mm from the shoulder, outside "
                                  f"{bounds}", show_value=False)
                raise Invalid("x_robot_mm", f"and y_robot_mm = {d.y_robot_mm:g} are {reach_mm:.0f} mm from "
                              f"the shoulder, outside {bounds}", table="dispenser")
            for j in range(i):
                o = stations[j]
                gap_mm = math.hypot(d.x_robot_mm - o.x_robot_mm, d.y_robot_mm - o.y_robot_mm)
                if gap_mm < (d.size_mm + o.size_mm) / 2:
                    raise Invalid("dispensers", f"entry {i + 1} ({d.kind}) is {gap_mm:.0f} mm from entry "
                                  f"{j + 1} ({o.kind}): their plates ({d.size_mm:g} and {o.size_mm:g} mm) "
                                  f"overlap", show_value=False)

    @property
    def stations(self) -> tuple[DispenserSection, ...]:
        """Every supply station in PICK index order: the [[dispensers]] entries, or the one [dispenser]."""
        return self.dispensers or (self.dispenser,)

    def station_index(self, kind: str) -> int:
        """The PICK index of the dispenser holding ``kind``; a kind no dispenser holds is a ProfileError.
        A lone dispenser also holds "component", the kind of a template taught with one kind."""
        for i, d in enumerate(self.stations):
            if d.kind == kind:
                return i
        if kind == DEFAULT_KIND and len(self.stations) == 1:
            return 0
        raise ProfileError(f"{self.source or 'cell profile'}: no dispenser holds component kind {kind!r} "
                           f"(dispensers: {', '.join(d.kind for d in self.stations)})")

    @property
    def state_path(self) -> Path:
        return _expand(self.cell.state_dir)

    @property
    def numba_cache_path(self) -> Path:
        return _expand(self.cell.numba_cache_dir)

    @property
    def products_path(self) -> Path:
        base = Path(self.source).parent if self.source else Path.cwd()
        return base / _expand(self.cell.products_dir)


# ---------------------------------------------------------------- product profile


@dataclass(frozen=True, kw_only=True)
class ProductSection:
    label: str = key(pattern=LABEL_PATTERN, doc="template name; one template per label")
    description: str = key("")


@dataclass(frozen=True, kw_only=True)
class SubstrateSection:
    kind: str = key(choices=SUBSTRATE_KINDS)
    built_on: str = key("", pattern=f"|{LABEL_PATTERN}", doc="label of the product this substrate comes from")


@dataclass(frozen=True, kw_only=True)
class ComponentSection:
    type: str = key(choices=COMPONENT_TYPES)
    count: int = key(ge=1, le=16)
    symmetry: int | str = key("auto", choices=SYMMETRIES)


@dataclass(frozen=True, kw_only=True)
class MatchingSection:
    search: str = key("improved", choices=SEARCH_METHODS)
    morph_substrate: bool = key(True, doc="register each new substrate to the taught one")
    orientation_band_deg: float = key(180.0, gt=0, le=180, doc="new substrates arrive within this of the "
                                      "taught orientation: equally good fits go to the nearest turn, a best "
                                      "fit beyond it is refused (180: any turn)")


@dataclass(frozen=True, kw_only=True)
class TolerancesSection:
    max_residual_fraction: float = key(0.25, gt=0, le=1)
    max_target_practice_error_mm: float = key(3.0, gt=0, le=50)


@dataclass(frozen=True, kw_only=True)
class PlacementSection:
    """The planner's edge margin (appliance/teaching/edge_margin.py; its defaults are the same numbers)."""

    edge_margin: bool = key(True, doc="pull a planned part that would come near or over the substrate's edge "
                                      "inward; false: place exactly as matched (the paper)")
    edge_margin_mm: float = key(0.5, ge=0, le=20, doc="clearance kept between a planned part and the edge")
    edge_max_shift_mm: float = key(3.0, gt=0, le=20, doc="never move a part further than this for the margin")
    edge_taught_overhang_mm: float = key(2.0, ge=0, le=100, doc="a part the example laid this far over the "
                                                                "edge was put there on purpose: left alone")


@dataclass(frozen=True, kw_only=True)
class StageSection:
    note: str = key("", doc="what the operator adds at this stage, shown while teaching")


@dataclass(frozen=True, kw_only=True)
class ProductProfile:
    product: ProductSection = field(default_factory=ProductSection, metadata=TABLE)
    substrate: SubstrateSection = field(default_factory=SubstrateSection, metadata=TABLE)
    component: ComponentSection = field(default_factory=ComponentSection, metadata=TABLE)
    matching: MatchingSection = field(default_factory=MatchingSection, metadata=TABLE)
    tolerances: TolerancesSection = field(default_factory=TolerancesSection, metadata=TABLE)
    placement: PlacementSection = field(default_factory=PlacementSection, metadata=TABLE)
    stages: tuple[StageSection, ...] = field(default=(), metadata=TABLE)
    source: str = internal()

    def check(self) -> None:
        if self.stages and len(self.stages) != self.component.count:
            raise Invalid("stages", f"has {len(self.stages)} entries but [component] count = "
                          f"{self.component.count}; give one [[stages]] per component, or none",
                          show_value=False)
        if self.substrate.built_on == self.product.label:
            raise Invalid("substrate", f"built_on names this product itself ({self.product.label!r})",
                          show_value=False)

    @property
    def label(self) -> str:
        return self.product.label


# ---------------------------------------------------------------- loading


def load_cell_profile(path: str | os.PathLike[str]) -> CellProfile:
    """Read and validate one cell profile; any problem is a ProfileError naming file, table and key."""
    return load_toml(Path(path), CellProfile)


def load_product_profile(path: str | os.PathLike[str]) -> ProductProfile:
    """Read and validate one product profile; any problem is a ProfileError naming file, table and key."""
    return load_toml(Path(path), ProductProfile)


@dataclass(frozen=True)
class ProfileSet:
    """Every profile of a directory: cells by file stem (cell_sim.toml -> "sim"), products by label."""

    cells: Mapping[str, CellProfile]
    products: Mapping[str, ProductProfile]


def load_all(directory: str | os.PathLike[str]) -> ProfileSet:
    """Load every *.toml in `directory` (cell_*.toml and product_*.toml; any other name is refused) and check
    what spans files: product labels are unique and built_on names a known product."""
    root = Path(directory)
    if not root.is_dir():
        raise ProfileError(f"{root}: not a profile directory")
    cells: dict[str, CellProfile] = {}
    products: dict[str, ProductProfile] = {}
    for path in sorted(root.glob("*.toml")):
        if path.name.startswith(CELL_PREFIX):
            cells[path.stem[len(CELL_PREFIX):]] = load_cell_profile(path)
        elif path.name.startswith(PRODUCT_PREFIX):
            product = load_product_profile(path)
            if product.label in products:
                raise ProfileError(f"{path}: [product] label = {product.label!r} is already used by "
                                   f"{products[product.label].source}")
            products[product.label] = product
        else:
            raise ProfileError(f"{path}: profile names must start with {CELL_PREFIX!r} or {PRODUCT_PREFIX!r}")
    for product in products.values():
        base = product.substrate.built_on
        if base and base not in products:
            raise ProfileError(f"{product.source}: [substrate] built_on = {base!r} is not a product "
                               f"in {root}")
    return ProfileSet(cells=MappingProxyType(cells), products=MappingProxyType(products))
