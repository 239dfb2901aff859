# The robot link's counters at one moment (RobotLink.stats()): a frozen, checked snapshot.
from __future__ import annotations

from dataclasses import asdict, dataclass

from firmware_io.runtime.checks import check_counters


@dataclass(frozen=True, slots=True)
class RobotLinkStats:
    """Counters since the link was made, and the lengths of its queues when the snapshot was taken."""

    # transport and liveness
    resends: int = 0  # frames sent again because their ACK was overdue (or a NAK asked for it)
    polls: int = 0  # ACKed frames sent again because their DONE/ERR was overdue
    reconnects: int = 0
    reconnect_attempts: int = 0
    # replies
    naks: int = 0
    stray_replies: int = 0  # replies to sequence numbers the host did not send or expect, unknown verbs
    late_replies: int = 0  # replies to commands that had already failed (timed out, malformed reply)
    malformed_replies: int = 0  # replies to frames in flight (and PONGs) whose arguments do not read
    # the line decoder (firmware_io.robot.protocol.LineDecoder)
    frames: int = 0  # lines that decoded as frames
    garbage_lines: int = 0
    garbage_bytes: int = 0
    crc_errors: int = 0
    long_lines: int = 0
    # queue lengths now
    backlog: int = 0  # queued commands waiting for the window or a credit
    in_flight: int = 0  # sent, not yet finished
    retired: int = 0  # seqs of commands failed before their DONE/ERR, still remembered

    def __post_init__(self) -> None:
        check_counters("robot link stats", self)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)
