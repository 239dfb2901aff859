# Framing of the teach-button / LED panel, a CANopen digital I/O node after CiA 401: encode/decode, no I/O.
#
# The panel is a CANopen slave with the pre-defined connection set (CiA 301):
#   NMT         COB-ID 0x000          host -> nodes  [command, node_id]        (node_id 0 = all nodes)
#   TPDO1       COB-ID 0x180 + node   panel -> host  [6000h:01]                 1 byte, digital inputs
#   RPDO1       COB-ID 0x200 + node   host -> panel  [6200h:01, 6200h:02]       2 bytes, digital outputs
#   heartbeat   COB-ID 0x700 + node   panel -> host  [NMT state]                1 byte (0x00 = boot-up)
# Inputs (6000h:01, "read input 8-bit"): bit 0 TEACH button, bit 1 CANCEL/STOP button, bits 2..7 spare.
# Outputs (6200h:01, "write output 8-bit"): one bit per LED colour (bit 0 green, 1 amber, 2 red, 3 blue),
# 6200h:02: auxiliary outputs (bit 0 buzzer), otherwise 0. The panel does no blinking of its own: the host
# switches the LEDs on and off, so every pattern is visible on the wire and the same on any panel.
# The TPDO is sent on change (event-driven) and cyclically; the RPDO is sent on change and refreshed.
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, IntEnum

from firmware_io.errors import FrameError

NMT_COB_ID = 0x000
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
HEARTBEAT_BASE = 0x700
MIN_NODE_ID = 1
MAX_NODE_ID = 127

NMT_LEN = 2
INPUT_PDO_LEN = 1     # our TPDO1 mapping: 6000h:01 only
OUTPUT_PDO_LEN = 2    # our RPDO1 mapping: 6200h:01, 6200h:02
HEARTBEAT_LEN = 1

INPUT_OBJECT = (0x6000, 1)
OUTPUT_OBJECTS = ((0x6200, 1), (0x6200, 2))


class NmtCommand(IntEnum):
    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class Button(IntEnum):
    """Input bit of each button in 6000h:01."""

    TEACH = 0
    CANCEL = 1


class LedColour(IntEnum):
    """Output bit of each LED in 6200h:01."""

    GREEN = 0
    AMBER = 1
    RED = 2
    BLUE = 3


AUX_BUZZER_BIT = 0


class FrameKind(Enum):
    NMT = "nmt"
    TPDO1 = "tpdo1"
    RPDO1 = "rpdo1"
    HEARTBEAT = "heartbeat"


@dataclass(frozen=True, slots=True)
class Inputs:
    """Decoded 6000h:01. raw keeps the spare bits, so nothing on the wire is lost."""

    raw: int

    def pressed(self, button: Button) -> bool:
        return bool(self.raw >> int(button) & 1)


@dataclass(frozen=True, slots=True)
class Outputs:
    """Decoded 6200h:01 (LED bits) and 6200h:02 (auxiliary bits)."""

    leds: int
    aux: int = 0

    def lit(self, colour: LedColour) -> bool:
        return bool(self.leds >> int(colour) & 1)


def _check_node(node_id: int, *, allow_broadcast: bool = False) -> int:
    low = 0 if allow_broadcast else MIN_NODE_ID
    if not isinstance(node_id, int) or isinstance(node_id, bool) or not low <= node_id <= MAX_NODE_ID:
        raise ValueError(f"CANopen node id must be an integer {low}..{MAX_NODE_ID}, got {node_id!r}")
    return node_id


def _check_byte(name: str, value: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= 0xFF:
        raise ValueError(f"{name} must be an integer 0..255, got {value!r}")
    return value


def tpdo1_cob_id(node_id: int) -> int:
    return TPDO1_BASE + _check_node(node_id)


def rpdo1_cob_id(node_id: int) -> int:
    return RPDO1_BASE + _check_node(node_id)


def heartbeat_cob_id(node_id: int) -> int:
    return HEARTBEAT_BASE + _check_node(node_id)


def classify(cob_id: int) -> tuple[FrameKind, int] | None:
    """What a standard 11-bit COB-ID carries for the panel protocol, and for which node; None if nothing."""
    if cob_id == NMT_COB_ID:
        return FrameKind.NMT, 0
    for base, kind in ((TPDO1_BASE, FrameKind.TPDO1), (RPDO1_BASE, FrameKind.RPDO1),
                       (HEARTBEAT_BASE, FrameKind.HEARTBEAT)):
        node = cob_id - base
        if MIN_NODE_ID <= node <= MAX_NODE_ID:
            return kind, node
    return None


def _check_len(what: str, data: bytes | bytearray, expected: int) -> bytes:
    if len(data) != expected:
        shown = bytes(data).hex() or "empty"
        raise FrameError(f"{what}: expected {expected} data byte(s), got {len(data)} ({shown})")
    return bytes(data)


# ---------------------------------------------------------------- NMT


def encode_nmt(command: NmtCommand, node_id: int) -> bytes:
    """NMT command frame data (COB-ID 0x000); node_id 0 addresses every node."""
    return bytes((int(NmtCommand(command)), _check_node(node_id, allow_broadcast=True)))


def decode_nmt(data: bytes | bytearray) -> tuple[NmtCommand, int]:
    raw = _check_len("NMT", data, NMT_LEN)
    try:
        command = NmtCommand(raw[0])
    except ValueError:
        raise FrameError(f"NMT: unknown command specifier 0x{raw[0]:02x}") from None
    if raw[1] > MAX_NODE_ID:
        raise FrameError(f"NMT: node id {raw[1]} out of range 0..{MAX_NODE_ID}")
    return command, raw[1]


# ---------------------------------------------------------------- heartbeat


def encode_heartbeat(state: NmtState) -> bytes:
    return bytes((int(NmtState(state)),))


def decode_heartbeat(data: bytes | bytearray) -> NmtState:
    raw = _check_len("heartbeat", data, HEARTBEAT_LEN)
    # Bit 7 is the toggle bit of node guarding; it is never set in a heartbeat.
    try:
        return NmtState(raw[0])
    except ValueError:
        raise FrameError(f"heartbeat: unknown NMT state 0x{raw[0]:02x}") from None


# ---------------------------------------------------------------- PDOs


def encode_inputs(raw: int) -> bytes:
    """TPDO1 data: 6000h:01."""
    return bytes((_check_byte("input bits", raw),))


def decode_inputs(data: bytes | bytearray) -> Inputs:
    return Inputs(raw=_check_len("TPDO1 (inputs)", data, INPUT_PDO_LEN)[0])


def encode_outputs(leds: int, aux: int = 0) -> bytes:
    """RPDO1 data: 6200h:01 LED bits, 6200h:02 auxiliary bits."""
    return bytes((_check_byte("LED bits", leds), _check_byte("aux bits", aux)))


def decode_outputs(data: bytes | bytearray) -> Outputs:
    raw = _check_len("RPDO1 (outputs)", data, OUTPUT_PDO_LEN)
    return Outputs(leds=raw[0], aux=raw[1])


def input_bits(*pressed: Button) -> int:
    """The 6000h:01 value with the given buttons pressed."""
    bits = 0
    for button in pressed:
        bits |= 1 << int(Button(button))
    return bits


def led_bits(*lit: LedColour) -> int:
    """The 6200h:01 value with the given LEDs lit."""
    bits = 0
    for colour in lit:
        bits |= 1 << int(LedColour(colour))
    return bits
