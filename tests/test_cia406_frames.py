# Byte-level tests of the CiA 406 framing: TPDO1 position, and the CiA 301 NMT, heartbeat, expedited SDO and
# COB-IDs (firmware_io.canopen.cia301) through the names cia406 re-exports.
from __future__ import annotations

import pytest

from firmware_io.canopen import cia301
from firmware_io.conveyor import cia402
from firmware_io.encoder import cia406
from firmware_io.encoder.cia406 import NmtCommand, NmtState, SdoKind
from firmware_io.errors import FrameError


def test_cob_ids_of_the_predefined_connection_set() -> None:
    assert cia406.tpdo1_cob_id(5) == 0x185
    assert cia406.sdo_response_cob_id(5) == 0x585
    assert cia406.sdo_request_cob_id(5) == 0x605
    assert cia406.heartbeat_cob_id(127) == 0x77F
    for bad in (0, 128, -1, True, 5.0):
        with pytest.raises(ValueError, match="node id"):
            cia406.tpdo1_cob_id(bad)


def test_both_profiles_share_one_cia301_layer() -> None:
    # The drivers and nodes compare NMT states and SDO kinds with `is`, across the encoder's and the drive's
    # modules: the re-exported names must be the very objects of cia301, not copies.
    assert cia406.NmtState is cia301.NmtState and cia406.NmtCommand is cia301.NmtCommand
    assert cia406.SdoKind is cia301.SdoKind and cia406.SdoFrame is cia301.SdoFrame
    assert cia406.decode_sdo_response is cia301.decode_sdo_response
    assert cia402.rpdo1_cob_id is cia301.rpdo1_cob_id and cia402.decode_emcy is cia301.decode_emcy
    assert cia402.to_signed is cia301.to_signed and cia402.EMCY_PDO_LENGTH == cia301.EMCY_PDO_LENGTH == 0x8210


def test_position_is_uint32_little_endian() -> None:
    assert cia406.encode_position(0x12345678) == b"\x78\x56\x34\x12"
    assert cia406.decode_position(b"\x78\x56\x34\x12") == 0x12345678
    assert cia406.decode_position(bytearray(b"\xff\xff\xff\xff")) == 0xFFFF_FFFF
    assert cia406.decode_position(b"\x01\x00\x00\x00") == 1
    with pytest.raises(ValueError, match="UNSIGNED32"):
        cia406.encode_position(-1)
    with pytest.raises(ValueError, match="UNSIGNED32"):
        cia406.encode_position(1 << 32)


@pytest.mark.parametrize("payload", [b"", b"\x01", b"\x01\x02\x03", b"\x01\x02\x03\x04\x05", bytes(8)])
def test_position_wrong_dlc_is_a_frame_error(payload: bytes) -> None:
    with pytest.raises(FrameError, match=f"DLC {len(payload)}, expected 4"):
        cia406.decode_position(payload)


def test_position_refuses_non_bytes() -> None:
    with pytest.raises(FrameError, match="expected bytes"):
        cia406.decode_position([1, 2, 3, 4])  # type: ignore[arg-type]


def test_nmt_frames() -> None:
    assert cia406.encode_nmt(NmtCommand.START, 5) == b"\x01\x05"
    assert cia406.encode_nmt(NmtCommand.STOP, 5) == b"\x02\x05"
    assert cia406.encode_nmt(NmtCommand.ENTER_PRE_OPERATIONAL, 0) == b"\x80\x00"  # all nodes
    assert cia406.encode_nmt(NmtCommand.RESET_NODE, 127) == b"\x81\x7f"
    assert cia406.encode_nmt(0x82, 1) == b"\x82\x01"
    assert cia406.decode_nmt(b"\x01\x05") == (NmtCommand.START, 5)
    assert cia406.decode_nmt(b"\x82\x00") == (NmtCommand.RESET_COMMUNICATION, 0)
    with pytest.raises(ValueError, match="unknown NMT command 0x03"):
        cia406.encode_nmt(3, 5)
    with pytest.raises(ValueError, match="node id"):
        cia406.encode_nmt(NmtCommand.START, 128)


@pytest.mark.parametrize(
    ("payload", "message"),
    [(b"\x01", "DLC 1, expected 2"), (b"\x01\x05\x00", "DLC 3"),
     (b"\x03\x05", "unknown command specifier 0x03"), (b"\x01\x80", "node id 128 out of range")],
)
def test_nmt_malformed(payload: bytes, message: str) -> None:
    with pytest.raises(FrameError, match=message):
        cia406.decode_nmt(payload)


def test_heartbeat_states() -> None:
    assert cia406.decode_heartbeat(b"\x00") is NmtState.BOOT_UP
    assert cia406.decode_heartbeat(b"\x04") is NmtState.STOPPED
    assert cia406.decode_heartbeat(b"\x05") is NmtState.OPERATIONAL
    assert cia406.decode_heartbeat(b"\x7f") is NmtState.PRE_OPERATIONAL
    assert cia406.decode_heartbeat(b"\x85") is NmtState.OPERATIONAL  # toggle bit ignored
    assert cia406.encode_heartbeat(NmtState.PRE_OPERATIONAL) == b"\x7f"
    assert cia406.encode_heartbeat(0) == b"\x00"


@pytest.mark.parametrize(
    ("payload", "message"),
    [(b"", "DLC 0, expected 1"), (b"\x05\x00", "DLC 2"), (b"\x42", "unknown NMT state 0x42"),
     (b"\x80", "0x80 is not a valid")],
)
def test_heartbeat_malformed(payload: bytes, message: str) -> None:
    with pytest.raises(FrameError, match=message):
        cia406.decode_heartbeat(payload)


def test_sdo_expedited_download_request_bytes() -> None:
    # Write 6200h:00 = 2 ms (UNSIGNED16): ccs=1, n=2 unused bytes, e=1, s=1 -> 0x2B
    frame = cia406.encode_sdo_download_request(0x6200, 0, 2, 2)
    assert frame == bytes([0x2B, 0x00, 0x62, 0x00, 0x02, 0x00, 0x00, 0x00])
    assert cia406.encode_sdo_download_request(0x1017, 0, 100, 2)[:6] == bytes([0x2B, 0x17, 0x10, 0, 100, 0])
    assert cia406.encode_sdo_download_request(0x2000, 3, 0xAABBCCDD, 4) == bytes(
        [0x23, 0x00, 0x20, 0x03, 0xDD, 0xCC, 0xBB, 0xAA]
    )
    assert cia406.encode_sdo_download_request(0x2000, 1, 7, 1)[0] == 0x2F
    decoded = cia406.decode_sdo_request(frame)
    assert (decoded.kind, decoded.index, decoded.subindex, decoded.data, decoded.value) == (
        SdoKind.DOWNLOAD_REQUEST, 0x6200, 0, b"\x02\x00", 2)


def test_sdo_upload_request_and_response_bytes() -> None:
    request = cia406.encode_sdo_upload_request(0x6002, 0)
    assert request == bytes([0x40, 0x02, 0x60, 0x00, 0, 0, 0, 0])
    assert cia406.decode_sdo_request(request).kind is SdoKind.UPLOAD_REQUEST
    # 6002h = 2**24 as UNSIGNED32: scs=2, n=0, e=1, s=1 -> 0x43
    response = cia406.encode_sdo_upload_response(0x6002, 0, 1 << 24, 4)
    assert response == bytes([0x43, 0x02, 0x60, 0x00, 0x00, 0x00, 0x00, 0x01])
    decoded = cia406.decode_sdo_response(response)
    assert (decoded.kind, decoded.index, decoded.value) == (SdoKind.UPLOAD_RESPONSE, 0x6002, 1 << 24)
    # UNSIGNED16 response 0x4B keeps only 2 bytes, garbage in the unused bytes is ignored
    u16 = bytes([0x4B, 0x00, 0x62, 0x00, 0x05, 0x00, 0xEE, 0xEE])
    assert cia406.decode_sdo_response(u16).data == b"\x05\x00"
    # expedited without size indicated (0x42): all 4 bytes
    assert cia406.decode_sdo_response(bytes([0x42, 0x04, 0x60, 0x00, 1, 2, 3, 4])).value == 0x04030201


def test_sdo_download_response_and_abort_bytes() -> None:
    response = cia406.encode_sdo_download_response(0x6200, 0)
    assert response == bytes([0x60, 0x00, 0x62, 0x00, 0, 0, 0, 0])
    assert cia406.decode_sdo_response(response).kind is SdoKind.DOWNLOAD_RESPONSE
    abort = cia406.encode_sdo_abort(0x6002, 0, cia406.SDO_ABORT_READ_ONLY)
    assert abort == bytes([0x80, 0x02, 0x60, 0x00, 0x02, 0x00, 0x01, 0x06])
    decoded = cia406.decode_sdo_response(abort)
    assert (decoded.kind, decoded.abort_code) == (SdoKind.ABORT, 0x06010002)
    assert cia406.decode_sdo_request(abort).kind is SdoKind.ABORT
    with pytest.raises(FrameError, match="no value"):
        _ = decoded.value


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (bytes([0x43, 0x02, 0x60, 0x00]), "DLC 4, expected 8"),
        (bytes(9), "DLC 9"),
        (bytes([0x41, 0x02, 0x60, 0x00, 10, 0, 0, 0]), "segmented SDO transfer"),  # initiate segmented upload
        (bytes([0x00, 0x02, 0x60, 0x00, 0, 0, 0, 0]), "unsupported server command specifier 0"),  # segment
        (bytes([0xC0, 0x02, 0x60, 0x00, 0, 0, 0, 0]), "unsupported server command specifier 6"),  # block
    ],
)
def test_sdo_response_malformed(payload: bytes, message: str) -> None:
    with pytest.raises(FrameError, match=message):
        cia406.decode_sdo_response(payload)


def test_sdo_request_malformed_and_encode_range_checks() -> None:
    with pytest.raises(FrameError, match="segmented"):
        cia406.decode_sdo_request(bytes([0x21, 0x00, 0x62, 0x00, 2, 0, 0, 0]))
    with pytest.raises(FrameError, match="unsupported client command specifier 3"):
        cia406.decode_sdo_request(bytes([0x60, 0x00, 0x62, 0x00, 0, 0, 0, 0]))
    with pytest.raises(ValueError, match="does not fit in 2"):
        cia406.encode_sdo_download_request(0x6200, 0, 70000, 2)
    with pytest.raises(ValueError, match=r"1\.\.4 bytes"):
        cia406.encode_sdo_download_request(0x6200, 0, 1, 5)
    with pytest.raises(ValueError, match="index"):
        cia406.encode_sdo_upload_request(0x10000, 0)
    with pytest.raises(ValueError, match="subindex"):
        cia406.encode_sdo_upload_request(0x6000, 256)
