# The CANopen encoder driver's configuration: validated once, frozen.
"""EncoderConfig: everything CanEncoder is told at construction, checked once in __post_init__ (a bad value is
a ValueError naming the option and the object it sets) and normalised (ticks_per_mm a float, bus_kwargs
read-only)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import KW_ONLY, dataclass, field
from types import MappingProxyType
from typing import Any

from firmware_io.canopen import cia301
from firmware_io.runtime.checks import check_positive, is_positive

__all__ = ["DEFAULT_HEARTBEAT_TIMEOUT_S", "EncoderConfig"]

DEFAULT_HEARTBEAT_TIMEOUT_S = 0.5
MEASURING_RANGE_MAX = 1 << 32  # 6002h is UNSIGNED32; 2**32 is a full 32-bit position value


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class EncoderConfig:
    """A CiA 406 encoder `node_id` on python-can `interface`:`channel` (bus_kwargs: further can.Bus arguments,
    e.g. can_filters).

    ticks_per_mm: position counts per mm of belt travel. cycle_ms: the TPDO1 period written to 6200h.
    stale_periods: cycles without a position before the stale fault. heartbeat_timeout_s: no heartbeat this
    long is the heartbeat fault; None: not supervised. heartbeat_producer_ms: written to the node's 1017h at
    bring-up; None: the node's own setting stays. measuring_range: the position value's modulus; None: read
    6002h from the node. listen_only: read a node another host brings up and restarts (no NMT, no SDO from
    this driver: either would stop the owner's positions); needs measuring_range, as it reads no 6002h.
    """

    channel: str
    interface: str = "virtual"
    _: KW_ONLY
    node_id: int
    ticks_per_mm: float
    cycle_ms: int = 2
    stale_periods: int = 5
    heartbeat_timeout_s: float | None = DEFAULT_HEARTBEAT_TIMEOUT_S
    heartbeat_producer_ms: int | None = None
    measuring_range: int | None = None
    listen_only: bool = False
    bus_kwargs: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # frozen: the normalised values are set once, here
        cia301.check_node_id(self.node_id)
        set_(self, "ticks_per_mm", check_positive("ticks_per_mm", self.ticks_per_mm))
        if not (_is_int(self.cycle_ms) and 1 <= self.cycle_ms <= cia301.UINT16_MAX):
            raise ValueError(f"cycle_ms (6200h, UNSIGNED16) must be an integer 1..65535, got "
                             f"{self.cycle_ms!r}")
        if not (_is_int(self.stale_periods) and self.stale_periods >= 1):
            raise ValueError(f"stale_periods must be an integer >= 1, got {self.stale_periods!r}")
        if self.heartbeat_timeout_s is not None:
            if not is_positive(self.heartbeat_timeout_s):
                raise ValueError(f"heartbeat_timeout_s must be a finite number > 0 or None, got "
                                 f"{self.heartbeat_timeout_s!r}")
            set_(self, "heartbeat_timeout_s", float(self.heartbeat_timeout_s))
        producer_ms = self.heartbeat_producer_ms
        if producer_ms is not None and not (_is_int(producer_ms) and 0 <= producer_ms <= cia301.UINT16_MAX):
            raise ValueError(f"heartbeat_producer_ms (1017h) must be 0..65535 or None, got {producer_ms!r}")
        span = self.measuring_range
        if span is not None and not (_is_int(span) and 2 <= span <= MEASURING_RANGE_MAX):
            raise ValueError(f"measuring_range must be an integer 2..2**32 or None, got {span!r}")
        if not isinstance(self.listen_only, bool):
            raise ValueError(f"listen_only must be True or False, got {self.listen_only!r}")
        if self.listen_only and span is None:
            raise ValueError("listen_only needs measuring_range: a listening driver reads no 6002h from the "
                             "node")
        set_(self, "bus_kwargs", MappingProxyType(dict(self.bus_kwargs)))

    @property
    def stale_timeout_s(self) -> float:
        """No position for this long is the stale fault."""
        return self.stale_periods * self.cycle_ms / 1000.0
