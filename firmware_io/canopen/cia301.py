# CANopen CiA 301 framing: COB-IDs, NMT, heartbeat, EMCY and expedited SDO; no I/O.
"""Byte-level encode/decode of the CiA 301 frames the cell's CANopen nodes exchange with the host.

Only the subset the drivers need is implemented: NMT node control, heartbeat (producer 1017h, and the
consumer heartbeat time 1016h a node supervises another's heartbeat by), EMCY and expedited SDO
transfers of at most 4 bytes. Segmented and block SDO are refused with FrameError. Every decoder checks length
and content and raises FrameError naming what was wrong. The device profiles (firmware_io.encoder.cia406,
firmware_io.conveyor.cia402) add their PDOs and objects on top.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

from firmware_io.errors import FrameError

# --- COB-ID function codes of the CANopen predefined connection set ---
NMT_COB_ID = 0x000
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
SDO_RESPONSE_BASE = 0x580  # server (node) -> client (host)
SDO_REQUEST_BASE = 0x600  # client (host) -> server (node)
HEARTBEAT_BASE = 0x700

NODE_ID_MIN = 1
NODE_ID_MAX = 127

# --- Object dictionary entries of the communication profile ---
OD_CONSUMER_HEARTBEAT_TIME = 0x1016  # ARRAY of UNSIGNED32: sub 0 = entries, sub n = node id << 16 | time ms
OD_PRODUCER_HEARTBEAT_TIME = 0x1017  # UNSIGNED16, ms; 0 = no heartbeat
CONSUMER_HEARTBEAT_TIME_MS_MAX = 0xFFFF  # bits 0-15 of a 1016h entry
CONSUMER_HEARTBEAT_DISABLED = 0  # a 1016h entry that supervises nothing

SDO_DLC = 8  # every SDO frame carries 8 bytes
EMCY_DLC = 8  # error code u16 LE | error register 1001h u8 | 5 vendor bytes
UINT16_MAX = 0xFFFF
UINT32_MAX = 0xFFFF_FFFF

EMCY_ERROR_RESET = 0x0000  # "error reset or no error"
EMCY_HEARTBEAT = 0x8130  # "life guard error or heartbeat error" (a consumed heartbeat timed out)
EMCY_PDO_LENGTH = 0x8210  # "PDO not processed due to length error"

# The communication error codes of CiA 301 (device profiles add their own, e.g. CiA 402's 2310h).
EMCY_DESCRIPTIONS = {
    EMCY_ERROR_RESET: "error reset or no error",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    EMCY_HEARTBEAT: "life guard error or heartbeat error",
    0x8140: "recovered from bus off",
    EMCY_PDO_LENGTH: "PDO not processed due to length error",
}

_EMCY = struct.Struct("<HB5s")


class NmtCommand(enum.IntEnum):
    """NMT node-control command specifiers (byte 0 of a frame on COB-ID 0)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """Node states as reported in a heartbeat frame."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


# --- SDO command specifiers and abort codes ---
_CCS_DOWNLOAD_INITIATE = 1
_CCS_UPLOAD_INITIATE = 2
_SCS_UPLOAD_INITIATE = 2
_SCS_DOWNLOAD_INITIATE = 3
_CS_ABORT = 4

SDO_ABORT_COMMAND_INVALID = 0x0504_0001
SDO_ABORT_WRITE_ONLY = 0x0601_0001
SDO_ABORT_READ_ONLY = 0x0601_0002
SDO_ABORT_OBJECT_NOT_FOUND = 0x0602_0000
SDO_ABORT_PARAMETER_INCOMPATIBLE = 0x0604_0043  # "general parameter incompatibility reason"
SDO_ABORT_LENGTH_MISMATCH = 0x0607_0010
SDO_ABORT_SUBINDEX_NOT_FOUND = 0x0609_0011
SDO_ABORT_VALUE_RANGE = 0x0609_0030
SDO_ABORT_GENERAL = 0x0800_0000


class SdoKind(enum.Enum):
    DOWNLOAD_REQUEST = "download_request"  # client writes an object
    UPLOAD_REQUEST = "upload_request"  # client reads an object
    DOWNLOAD_RESPONSE = "download_response"  # server confirms a write
    UPLOAD_RESPONSE = "upload_response"  # server returns the value read
    ABORT = "abort"  # either side aborts the transfer


@dataclass(frozen=True, slots=True)
class SdoFrame:
    """One decoded expedited SDO frame.

    data: the payload bytes (1..4) of a download request or upload response, b"" otherwise.
    abort_code: the abort code of an ABORT frame, else None.
    """

    kind: SdoKind
    index: int
    subindex: int
    data: bytes = b""
    abort_code: int | None = None

    @property
    def value(self) -> int:
        """The payload as an unsigned little-endian integer."""
        if self.kind not in (SdoKind.DOWNLOAD_REQUEST, SdoKind.UPLOAD_RESPONSE):
            raise FrameError(
                f"SDO {self.kind.value} frame for {self.index:04X}h:{self.subindex} has no value"
            )
        return int.from_bytes(self.data, "little")


def check_node_id(node_id: int) -> int:
    """Return node_id if it is a valid CANopen node id (1..127), else raise ValueError."""
    if not isinstance(node_id, int) or isinstance(node_id, bool) or not NODE_ID_MIN <= node_id <= NODE_ID_MAX:
        raise ValueError(f"CANopen node id must be an integer {NODE_ID_MIN}..{NODE_ID_MAX}, got {node_id!r}")
    return node_id


def tpdo1_cob_id(node_id: int) -> int:
    return TPDO1_BASE + check_node_id(node_id)


def rpdo1_cob_id(node_id: int) -> int:
    return RPDO1_BASE + check_node_id(node_id)


def emcy_cob_id(node_id: int) -> int:
    return EMCY_BASE + check_node_id(node_id)


def sdo_request_cob_id(node_id: int) -> int:
    return SDO_REQUEST_BASE + check_node_id(node_id)


def sdo_response_cob_id(node_id: int) -> int:
    return SDO_RESPONSE_BASE + check_node_id(node_id)


def heartbeat_cob_id(node_id: int) -> int:
    return HEARTBEAT_BASE + check_node_id(node_id)


def as_bytes(data: bytes | bytearray | memoryview, what: str) -> bytes:
    """`data` as bytes; FrameError naming `what` for anything else."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise FrameError(f"{what}: expected bytes, got {type(data).__name__}")
    return bytes(data)


# --- NMT ---


def encode_nmt(command: NmtCommand | int, node_id: int) -> bytes:
    """NMT frame payload [command, node]; node 0 addresses all nodes."""
    try:
        cmd = NmtCommand(command)
    except ValueError as exc:
        raise ValueError(f"unknown NMT command 0x{command:02X}") from exc
    if node_id != 0:
        check_node_id(node_id)
    return bytes((int(cmd), node_id))


def decode_nmt(data: bytes | bytearray | memoryview) -> tuple[NmtCommand, int]:
    """(command, node id) from an NMT frame; node id 0 means all nodes."""
    payload = as_bytes(data, "NMT")
    if len(payload) != 2:
        raise FrameError(f"NMT: DLC {len(payload)}, expected 2; data {payload.hex()}")
    cs, node_id = payload
    try:
        cmd = NmtCommand(cs)
    except ValueError as exc:
        raise FrameError(f"NMT: unknown command specifier 0x{cs:02X}") from exc
    if node_id > NODE_ID_MAX:
        raise FrameError(f"NMT: node id {node_id} out of range 0..{NODE_ID_MAX}")
    return cmd, node_id


# --- Heartbeat ---


def encode_heartbeat(state: NmtState | int) -> bytes:
    return bytes((int(NmtState(state)),))


def decode_heartbeat(data: bytes | bytearray | memoryview) -> NmtState:
    """NMT state from a heartbeat payload (1 byte). Bit 7 (node-guarding toggle) is ignored."""
    payload = as_bytes(data, "heartbeat")
    if len(payload) != 1:
        raise FrameError(f"heartbeat: DLC {len(payload)}, expected 1; data {payload.hex()}")
    state = payload[0] & 0x7F
    # A boot-up message is exactly 0x00; reading 0x80 as boot-up would trigger a needless node-reset recovery.
    if payload[0] == 0x80:
        raise FrameError("heartbeat: state byte 0x80 is not a valid NMT state")
    try:
        return NmtState(state)
    except ValueError as exc:
        raise FrameError(f"heartbeat: unknown NMT state 0x{payload[0]:02X}") from exc


def encode_host_heartbeat() -> bytes:
    """The heartbeat a host (an NMT master that is itself a heartbeat producer) sends: OPERATIONAL."""
    return encode_heartbeat(NmtState.OPERATIONAL)


# --- Consumer heartbeat time 1016h ---


def encode_consumer_heartbeat(producer_node_id: int, time_ms: int) -> int:
    """A 1016h entry (UNSIGNED32): bits 16-23 the producer's node id, bits 0-15 the consumer time in ms
    (bits 24-31 reserved, 0). Both must be set here: an entry that supervises nothing is
    CONSUMER_HEARTBEAT_DISABLED."""
    check_node_id(producer_node_id)
    if not (isinstance(time_ms, int) and not isinstance(time_ms, bool)
            and 1 <= time_ms <= CONSUMER_HEARTBEAT_TIME_MS_MAX):
        raise ValueError(f"consumer heartbeat time must be an integer 1..{CONSUMER_HEARTBEAT_TIME_MS_MAX} "
                         f"ms, got {time_ms!r}")
    return producer_node_id << 16 | time_ms


def decode_consumer_heartbeat(value: int) -> tuple[int, int] | None:
    """(producer node id, time ms) of a 1016h entry, or None if the entry supervises nothing (CiA 301: time 0,
    node id 0 or above 127). FrameError if the reserved bits 24-31 are set."""
    if not 0 <= value <= UINT32_MAX:
        raise FrameError(f"1016h entry {value!r} is not UNSIGNED32")
    if value >> 24:
        raise FrameError(f"1016h entry 0x{value:08X}: reserved bits 24-31 are set")
    node_id, time_ms = value >> 16 & 0xFF, value & 0xFFFF
    if time_ms == 0 or not NODE_ID_MIN <= node_id <= NODE_ID_MAX:
        return None
    return node_id, time_ms


# --- EMCY ---


def encode_emcy(error_code: int, error_register: int = 0x01) -> bytes:
    """EMCY payload; error register 1001h bit 0 is "generic error" (0 with the error-reset code 0000h)."""
    if not (isinstance(error_code, int) and 0 <= error_code <= UINT16_MAX):
        raise ValueError(f"EMCY error code must be UNSIGNED16, got {error_code!r}")
    if not 0 <= error_register <= 0xFF:
        raise ValueError(f"error register 1001h must be UNSIGNED8, got {error_register!r}")
    return _EMCY.pack(error_code, error_register, bytes(5))


def describe_emcy(code: int) -> str:
    """'0x8130 (life guard error or heartbeat error)' for the CiA 301 codes, '0x2310' for any other."""
    name = EMCY_DESCRIPTIONS.get(code)
    return f"0x{code:04X}" if name is None else f"0x{code:04X} ({name})"


def decode_emcy(data: bytes | bytearray | memoryview, *, cob_id: int) -> tuple[int, int]:
    """(error code, error register) from an EMCY payload; FrameError unless it is 8 bytes."""
    payload = as_bytes(data, f"EMCY (COB-ID 0x{cob_id:03X})")
    if len(payload) != EMCY_DLC:
        raise FrameError(f"EMCY (COB-ID 0x{cob_id:03X}): DLC {len(payload)}, expected {EMCY_DLC}; "
                         f"data {payload.hex()}")
    error_code, register, _ = _EMCY.unpack(payload)
    return error_code, register


# --- SDO, expedited only ---


def _check_object(index: int, subindex: int) -> None:
    if not 0 <= index <= 0xFFFF:
        raise ValueError(f"SDO object index must be 0..0xFFFF, got {index!r}")
    if not 0 <= subindex <= 0xFF:
        raise ValueError(f"SDO subindex must be 0..0xFF, got {subindex!r}")


def _pack_sdo(command: int, index: int, subindex: int, payload: bytes = b"") -> bytes:
    _check_object(index, subindex)
    return struct.pack("<BHB", command, index, subindex) + payload.ljust(4, b"\x00")


def _expedited_payload(value: int, size: int) -> bytes:
    if size not in (1, 2, 3, 4):
        raise ValueError(f"expedited SDO carries 1..4 bytes, got size {size}")
    if not 0 <= value < 1 << (8 * size):
        raise ValueError(f"value {value} does not fit in {size} unsigned byte(s)")
    return value.to_bytes(size, "little")


def encode_sdo_download_request(index: int, subindex: int, value: int, size: int) -> bytes:
    """Expedited download (write) of an unsigned value of `size` bytes, size indicated."""
    payload = _expedited_payload(value, size)
    command = (_CCS_DOWNLOAD_INITIATE << 5) | ((4 - size) << 2) | 0b11
    return _pack_sdo(command, index, subindex, payload)


def encode_sdo_upload_request(index: int, subindex: int) -> bytes:
    return _pack_sdo(_CCS_UPLOAD_INITIATE << 5, index, subindex)


def encode_sdo_download_response(index: int, subindex: int) -> bytes:
    return _pack_sdo(_SCS_DOWNLOAD_INITIATE << 5, index, subindex)


def encode_sdo_upload_response(index: int, subindex: int, value: int, size: int) -> bytes:
    """Expedited upload response carrying an unsigned value of `size` bytes, size indicated."""
    payload = _expedited_payload(value, size)
    command = (_SCS_UPLOAD_INITIATE << 5) | ((4 - size) << 2) | 0b11
    return _pack_sdo(command, index, subindex, payload)


def encode_sdo_abort(index: int, subindex: int, abort_code: int) -> bytes:
    if not 0 <= abort_code <= UINT32_MAX:
        raise ValueError(f"SDO abort code must be UNSIGNED32, got {abort_code!r}")
    return _pack_sdo(_CS_ABORT << 5, index, subindex, struct.pack("<I", abort_code))


def _split_sdo(data: bytes | bytearray | memoryview, direction: str) -> tuple[int, int, int, bytes]:
    payload = as_bytes(data, f"SDO {direction}")
    if len(payload) != SDO_DLC:
        raise FrameError(f"SDO {direction}: DLC {len(payload)}, expected {SDO_DLC}; data {payload.hex()}")
    command, index, subindex = struct.unpack_from("<BHB", payload)
    return command, index, subindex, payload[4:]


def _expedited_data(command: int, body: bytes, where: str) -> bytes:
    expedited = bool(command & 0b10)
    size_indicated = bool(command & 0b01)
    if not expedited:
        raise FrameError(f"{where}: segmented SDO transfer (command 0x{command:02X}) is not supported")
    n_unused = (command >> 2) & 0b11 if size_indicated else 0
    return body[: 4 - n_unused]


# direction -> {command specifier: (kind, carries data)}
_SDO_KINDS: dict[str, dict[int, tuple[SdoKind, bool]]] = {
    "request": {
        _CCS_DOWNLOAD_INITIATE: (SdoKind.DOWNLOAD_REQUEST, True),
        _CCS_UPLOAD_INITIATE: (SdoKind.UPLOAD_REQUEST, False),
        _CS_ABORT: (SdoKind.ABORT, False),
    },
    "response": {
        _SCS_UPLOAD_INITIATE: (SdoKind.UPLOAD_RESPONSE, True),
        _SCS_DOWNLOAD_INITIATE: (SdoKind.DOWNLOAD_RESPONSE, False),
        _CS_ABORT: (SdoKind.ABORT, False),
    },
}


def _decode_sdo(data: bytes | bytearray | memoryview, direction: str) -> SdoFrame:
    command, index, subindex, body = _split_sdo(data, direction)
    cs = command >> 5
    where = f"SDO {direction} {index:04X}h:{subindex}"
    try:
        kind, carries_data = _SDO_KINDS[direction][cs]
    except KeyError:
        side = "client" if direction == "request" else "server"
        raise FrameError(
            f"{where}: unsupported {side} command specifier {cs} (byte 0x{command:02X})") from None
    if kind is SdoKind.ABORT:
        return SdoFrame(kind, index, subindex, abort_code=struct.unpack("<I", body)[0])
    return SdoFrame(kind, index, subindex, _expedited_data(command, body, where) if carries_data else b"")


def decode_sdo_request(data: bytes | bytearray | memoryview) -> SdoFrame:
    """Decode a client -> server frame (COB-ID 0x600 + node)."""
    return _decode_sdo(data, "request")


def decode_sdo_response(data: bytes | bytearray | memoryview) -> SdoFrame:
    """Decode a server -> client frame (COB-ID 0x580 + node)."""
    return _decode_sdo(data, "response")


# --- signed SDO values (the codecs above carry unsigned bit patterns) ---


def to_unsigned(value: int, size: int) -> int:
    """Two's-complement bit pattern of a signed value of `size` bytes."""
    lo, hi = -(1 << (8 * size - 1)), (1 << (8 * size - 1)) - 1
    if not lo <= value <= hi:
        raise ValueError(f"value {value} does not fit a signed {size}-byte integer")
    return value & ((1 << (8 * size)) - 1)


def to_signed(value: int, size: int) -> int:
    """The signed value of an unsigned SDO payload of `size` bytes."""
    bits = 8 * size
    return value - (1 << bits) if value >> (bits - 1) & 1 else value
