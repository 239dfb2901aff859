# CANopen CiA 406 encoder framing: TPDO1 position value and the encoder's objects; no I/O.
"""Byte-level encode/decode for the frames a CiA 406 conveyor encoder exchanges with its host.

The CiA 406 part is the TPDO1 carrying the position value (6004h, UNSIGNED32 little-endian, 4 bytes: the
CiA 406 default mapping) and the objects the driver uses (6200h cyclic timer, 6002h total measuring range,
6004h). NMT, heartbeat, expedited SDO (enough for those objects and 1017h) and the COB-IDs are CiA 301 and
live in firmware_io.canopen.cia301; they are re-exported here under their old names, so
`cia406.NmtState`, `cia406.encode_sdo_upload_request` and the like keep working.
"""

from __future__ import annotations

import struct

from firmware_io.canopen.cia301 import (
    EMCY_BASE,
    HEARTBEAT_BASE,
    NMT_COB_ID,
    NODE_ID_MAX,
    NODE_ID_MIN,
    OD_PRODUCER_HEARTBEAT_TIME,
    SDO_ABORT_COMMAND_INVALID,
    SDO_ABORT_GENERAL,
    SDO_ABORT_LENGTH_MISMATCH,
    SDO_ABORT_OBJECT_NOT_FOUND,
    SDO_ABORT_READ_ONLY,
    SDO_ABORT_SUBINDEX_NOT_FOUND,
    SDO_ABORT_VALUE_RANGE,
    SDO_ABORT_WRITE_ONLY,
    SDO_DLC,
    SDO_REQUEST_BASE,
    SDO_RESPONSE_BASE,
    TPDO1_BASE,
    UINT32_MAX,
    NmtCommand,
    NmtState,
    SdoFrame,
    SdoKind,
    as_bytes,
    check_node_id,
    decode_heartbeat,
    decode_nmt,
    decode_sdo_request,
    decode_sdo_response,
    encode_heartbeat,
    encode_nmt,
    encode_sdo_abort,
    encode_sdo_download_request,
    encode_sdo_download_response,
    encode_sdo_upload_request,
    encode_sdo_upload_response,
    heartbeat_cob_id,
    sdo_request_cob_id,
    sdo_response_cob_id,
    tpdo1_cob_id,
)
from firmware_io.errors import FrameError

# The CiA 406 names, and the CiA 301 ones re-exported from firmware_io.canopen.cia301 for older importers.
__all__ = [
    "EMCY_BASE",
    "HEARTBEAT_BASE",
    "NMT_COB_ID",
    "NODE_ID_MAX",
    "NODE_ID_MIN",
    "OD_CYCLIC_TIMER",
    "OD_POSITION_VALUE",
    "OD_PRODUCER_HEARTBEAT_TIME",
    "OD_TOTAL_MEASURING_RANGE",
    "POSITION_DLC",
    "SDO_ABORT_COMMAND_INVALID",
    "SDO_ABORT_GENERAL",
    "SDO_ABORT_LENGTH_MISMATCH",
    "SDO_ABORT_OBJECT_NOT_FOUND",
    "SDO_ABORT_READ_ONLY",
    "SDO_ABORT_SUBINDEX_NOT_FOUND",
    "SDO_ABORT_VALUE_RANGE",
    "SDO_ABORT_WRITE_ONLY",
    "SDO_DLC",
    "SDO_REQUEST_BASE",
    "SDO_RESPONSE_BASE",
    "TPDO1_BASE",
    "UINT32_MAX",
    "NmtCommand",
    "NmtState",
    "SdoFrame",
    "SdoKind",
    "check_node_id",
    "decode_heartbeat",
    "decode_nmt",
    "decode_position",
    "decode_sdo_request",
    "decode_sdo_response",
    "encode_heartbeat",
    "encode_nmt",
    "encode_position",
    "encode_sdo_abort",
    "encode_sdo_download_request",
    "encode_sdo_download_response",
    "encode_sdo_upload_request",
    "encode_sdo_upload_response",
    "heartbeat_cob_id",
    "sdo_request_cob_id",
    "sdo_response_cob_id",
    "tpdo1_cob_id",
]

# --- Object dictionary entries of the encoder profile (CiA 406) ---
OD_TOTAL_MEASURING_RANGE = 0x6002  # UNSIGNED32, measuring steps; the position wraps to 0 at this value
OD_POSITION_VALUE = 0x6004  # UNSIGNED32, measuring steps
OD_CYCLIC_TIMER = 0x6200  # UNSIGNED16, ms; period of the cyclic TPDO1, 0 = cyclic transmission off

POSITION_DLC = 4  # TPDO1 maps exactly 6004h (32 bits)


# --- TPDO1: position value ---


def encode_position(raw_count: int) -> bytes:
    """TPDO1 payload: the position value 6004h as UNSIGNED32 little-endian."""
    if not 0 <= raw_count <= UINT32_MAX:
        raise ValueError(f"position value must be 0..{UINT32_MAX} (UNSIGNED32), got {raw_count}")
    return struct.pack("<I", raw_count)


def decode_position(data: bytes | bytearray | memoryview) -> int:
    """Position value from a TPDO1 payload; FrameError unless it is exactly 4 bytes."""
    payload = as_bytes(data, "TPDO1 position")
    if len(payload) != POSITION_DLC:
        raise FrameError(
            f"TPDO1 position: DLC {len(payload)}, expected {POSITION_DLC} (6004h UNSIGNED32); "
            f"data {payload.hex()}"
        )
    return struct.unpack("<I", payload)[0]
