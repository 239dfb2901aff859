# Panel framing byte by byte: COB-IDs, NMT, heartbeat, TPDO1 inputs (6000h), RPDO1 outputs (6200h), refusals.
from __future__ import annotations

import canopen.nmt
import pytest

from firmware_io.errors import FrameError
from firmware_io.panel import dio_frames as f
from firmware_io.panel.dio_frames import Button, FrameKind, LedColour, NmtCommand, NmtState


def test_cob_ids_follow_the_predefined_connection_set() -> None:
    assert f.tpdo1_cob_id(20) == 0x194
    assert f.rpdo1_cob_id(20) == 0x214
    assert f.heartbeat_cob_id(20) == 0x714
    assert f.tpdo1_cob_id(1) == 0x181 and f.heartbeat_cob_id(127) == 0x77F


@pytest.mark.parametrize("bad", [0, 128, -1, True, 20.0])
def test_bad_node_ids_are_refused(bad: object) -> None:
    with pytest.raises(ValueError, match="node id"):
        f.tpdo1_cob_id(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize(("cob_id", "expected"), [
    (0x000, (FrameKind.NMT, 0)),
    (0x194, (FrameKind.TPDO1, 20)),
    (0x214, (FrameKind.RPDO1, 20)),
    (0x714, (FrameKind.HEARTBEAT, 20)),
    (0x77F, (FrameKind.HEARTBEAT, 127)),
    (0x180, None),    # node 0 does not exist
    (0x080, None),    # SYNC
    (0x094, None),    # EMCY of node 20: not used by the panel protocol
    (0x594, None),    # SDO
])
def test_classify(cob_id: int, expected: tuple[FrameKind, int] | None) -> None:
    assert f.classify(cob_id) == expected


def test_nmt_bytes() -> None:
    assert f.encode_nmt(NmtCommand.START, 20) == b"\x01\x14"
    assert f.encode_nmt(NmtCommand.STOP, 20) == b"\x02\x14"
    assert f.encode_nmt(NmtCommand.ENTER_PRE_OPERATIONAL, 5) == b"\x80\x05"
    assert f.encode_nmt(NmtCommand.RESET_NODE, 0) == b"\x81\x00"        # broadcast
    assert f.encode_nmt(NmtCommand.RESET_COMMUNICATION, 127) == b"\x82\x7f"
    assert f.decode_nmt(b"\x01\x14") == (NmtCommand.START, 20)
    assert f.decode_nmt(bytearray(b"\x81\x00")) == (NmtCommand.RESET_NODE, 0)


@pytest.mark.parametrize(("data", "match"), [
    (b"\x01", "expected 2"), (b"\x01\x14\x00", "expected 2"), (b"", "empty"),
    (b"\x03\x14", "unknown command specifier 0x03"), (b"\x01\x80", "node id 128"),
])
def test_nmt_refusals(data: bytes, match: str) -> None:
    with pytest.raises(FrameError, match=match):
        f.decode_nmt(data)


def test_nmt_codes_agree_with_canopen() -> None:
    # canopen's own tables, written independently of ours.
    assert canopen.nmt.NMT_COMMANDS["OPERATIONAL"] == NmtCommand.START
    assert canopen.nmt.NMT_COMMANDS["STOPPED"] == NmtCommand.STOP
    assert canopen.nmt.NMT_COMMANDS["PRE-OPERATIONAL"] == NmtCommand.ENTER_PRE_OPERATIONAL
    assert canopen.nmt.NMT_COMMANDS["RESET"] == NmtCommand.RESET_NODE
    assert canopen.nmt.NMT_COMMANDS["RESET COMMUNICATION"] == NmtCommand.RESET_COMMUNICATION
    for state in (NmtState.STOPPED, NmtState.OPERATIONAL, NmtState.PRE_OPERATIONAL):
        assert canopen.nmt.NMT_STATES[int(state)].replace("-", "_") == state.name


def test_heartbeat_bytes() -> None:
    assert f.encode_heartbeat(NmtState.BOOT_UP) == b"\x00"
    assert f.encode_heartbeat(NmtState.OPERATIONAL) == b"\x05"
    assert f.encode_heartbeat(NmtState.PRE_OPERATIONAL) == b"\x7f"
    assert f.decode_heartbeat(b"\x04") is NmtState.STOPPED
    assert f.decode_heartbeat(b"\x05") is NmtState.OPERATIONAL


@pytest.mark.parametrize(("data", "match"), [
    (b"", "expected 1"), (b"\x05\x00", "expected 1"),
    (b"\x85", "unknown NMT state 0x85"),   # node-guarding toggle bit: never in a heartbeat
    (b"\x33", "unknown NMT state 0x33"),
])
def test_heartbeat_refusals(data: bytes, match: str) -> None:
    with pytest.raises(FrameError, match=match):
        f.decode_heartbeat(data)


def test_input_bits() -> None:
    assert f.encode_inputs(f.input_bits()) == b"\x00"
    assert f.encode_inputs(f.input_bits(Button.TEACH)) == b"\x01"
    assert f.encode_inputs(f.input_bits(Button.CANCEL)) == b"\x02"
    assert f.encode_inputs(f.input_bits(Button.TEACH, Button.CANCEL)) == b"\x03"
    inputs = f.decode_inputs(b"\xfd")   # spare bits set, CANCEL clear
    assert inputs.raw == 0xFD
    assert inputs.pressed(Button.TEACH) and not inputs.pressed(Button.CANCEL)


@pytest.mark.parametrize("data", [b"", b"\x01\x00", b"\x01" * 8])
def test_input_length_refused(data: bytes) -> None:
    with pytest.raises(FrameError, match=r"TPDO1 \(inputs\): expected 1 data byte"):
        f.decode_inputs(data)


def test_output_bits() -> None:
    assert f.encode_outputs(0) == b"\x00\x00"
    assert f.encode_outputs(f.led_bits(LedColour.GREEN)) == b"\x01\x00"
    assert f.encode_outputs(f.led_bits(LedColour.AMBER)) == b"\x02\x00"
    assert f.encode_outputs(f.led_bits(LedColour.GREEN, LedColour.RED)) == b"\x05\x00"
    assert f.encode_outputs(f.led_bits(LedColour.BLUE), 1 << f.AUX_BUZZER_BIT) == b"\x08\x01"
    out = f.decode_outputs(b"\x06\x01")
    assert (out.leds, out.aux) == (6, 1)
    assert out.lit(LedColour.AMBER) and out.lit(LedColour.RED) and not out.lit(LedColour.GREEN)


def test_output_refusals() -> None:
    with pytest.raises(FrameError, match=r"RPDO1 \(outputs\): expected 2 data byte"):
        f.decode_outputs(b"\x01")
    with pytest.raises(ValueError, match=r"LED bits must be an integer 0\.\.255"):
        f.encode_outputs(256)
    with pytest.raises(ValueError, match="aux bits"):
        f.encode_outputs(0, -1)
    with pytest.raises(ValueError, match="input bits"):
        f.encode_inputs(0x100)


def test_round_trips_over_every_byte() -> None:
    for raw in range(256):
        assert f.decode_inputs(f.encode_inputs(raw)).raw == raw
        assert f.decode_outputs(f.encode_outputs(raw, 255 - raw)) == f.Outputs(raw, 255 - raw)
