# The encoder driver's counters at one moment (CanEncoder.stats): a frozen, checked snapshot.
from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, fields

from firmware_io.runtime.checks import check_counters

# The unwrapping's counters (unwrap.Unwrapper): in the snapshot, not in the driver's own counting dict.
UNWRAP_KEYS = ("wraps_forward", "wraps_backward", "rebases", "rebases_continued")


@dataclass(frozen=True, slots=True)
class EncoderStats(Mapping[str, int]):
    """Counters over the driver's life. Read as attributes, or by name as a read-only mapping (the names
    are those the daemon logs and the trial reports: stats["faults_rx"], dict(stats))."""

    frames: int = 0  # every frame the reader handed over
    positions: int = 0
    heartbeats: int = 0
    sdo_responses: int = 0
    unknown_cob_id: int = 0
    error_frames: int = 0
    malformed_position: int = 0
    malformed_heartbeat: int = 0
    malformed_sdo: int = 0
    unexpected_sdo: int = 0  # well-formed SDO responses nobody asked for
    position_out_of_range: int = 0
    positions_before_range: int = 0  # before the measuring range was known
    positions_before_start: int = 0  # after a reset, before the node was started again
    handler_errors: int = 0
    sdo_timeouts: int = 0
    samples_dropped: int = 0  # samples a full subscriber stream did not take
    faults_stale: int = 0
    faults_heartbeat: int = 0
    faults_node_reset: int = 0
    faults_rx: int = 0
    reconnects: int = 0
    reconnect_failures: int = 0
    bringups: int = 0
    bringup_failures: int = 0
    watchdog_deferrals: int = 0  # supervisor checks put off because the loop was held up
    stamps_replaced: int = 0  # receive stamps not in host time, replaced at hand-over
    # the unwrapping
    wraps_forward: int = 0
    wraps_backward: int = 0
    rebases: int = 0  # count re-based across a gap (node reset, reconnect)
    rebases_continued: int = 0  # of those, exact: the position value itself continued the count

    def __post_init__(self) -> None:
        check_counters("encoder stats", self)

    @classmethod
    def counters(cls) -> dict[str, int]:
        """A fresh set of the driver's own counters, all 0 (the mutable dict it counts in)."""
        return {f.name: 0 for f in fields(cls) if f.name not in UNWRAP_KEYS}

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    def __getitem__(self, key: str) -> int:
        if key not in _NAMES:
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(_NAMES)

    def __len__(self) -> int:
        return len(_NAMES)


_NAMES = tuple(f.name for f in fields(EncoderStats))
