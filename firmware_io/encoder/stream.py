# The encoder driver's faults and its per-subscriber sample streams (bounded, drop-oldest, faults in band).
from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass

from firmware_io.encoder.base import EncoderSample
from firmware_io.errors import EncoderFault


class EncoderFaultEvent(EncoderFault):
    """Base of the driver's faults: what happened (kind), when it was seen, and the edge of the gap."""

    kind = "fault"

    def __init__(self, message: str, *, t_s: float, last_good_t_s: float | None) -> None:
        super().__init__(message)
        self.t_s = t_s  # host time the fault was detected
        self.last_good_t_s = last_good_t_s  # t_s of the last sample before the gap (None: no sample yet)


class StaleEncoderFault(EncoderFaultEvent):
    kind = "stale"


class HeartbeatFault(EncoderFaultEvent):
    kind = "heartbeat"


class NodeResetFault(EncoderFaultEvent):
    kind = "node_reset"


class ReceivePathFault(EncoderFaultEvent):
    kind = "rx"


FAULT_CLASSES: dict[str, type[EncoderFaultEvent]] = {
    cls.kind: cls for cls in (StaleEncoderFault, HeartbeatFault, NodeResetFault, ReceivePathFault)
}


@dataclass(frozen=True, slots=True)
class FaultRecord:
    kind: str
    message: str
    t_s: float
    last_good_t_s: float | None

    def to_exception(self) -> EncoderFaultEvent:
        return FAULT_CLASSES[self.kind](self.message, t_s=self.t_s, last_good_t_s=self.last_good_t_s)


class SampleStream:
    """One subscriber's bounded stream of samples, with faults in band.

    Overflow policy: when the consumer falls `maxsize` items behind, the OLDEST item is dropped and counted
    in `dropped` (and, through on_drop, in the driver's stats["samples_dropped"]); a fault that would be
    dropped is kept aside and raised before the remaining samples, so a slow consumer still learns that a
    gap happened.
    """

    def __init__(self, maxsize: int, raise_faults: bool, *, on_drop: Callable[[], None],
                 on_close: Callable[[SampleStream], None]) -> None:
        if maxsize < 1:
            raise ValueError(f"sample stream maxsize must be >= 1, got {maxsize}")
        self._on_drop = on_drop
        self._on_close = on_close
        self._queue: asyncio.Queue[EncoderSample | FaultRecord | None] = asyncio.Queue(maxsize)
        self._raise_faults = raise_faults
        self._kept_fault: FaultRecord | None = None
        self._closed = False
        self.dropped = 0

    def _put(self, item: EncoderSample | FaultRecord | None) -> None:
        if isinstance(item, FaultRecord) and not self._raise_faults:
            return
        while True:
            try:
                self._queue.put_nowait(item)
                return
            except asyncio.QueueFull:
                oldest = self._queue.get_nowait()
                if isinstance(oldest, FaultRecord):
                    self._kept_fault = self._kept_fault or oldest
                else:
                    self.dropped += 1
                    self._on_drop()

    def close(self) -> None:
        """Unsubscribe; iteration ends after what is already queued."""
        if not self._closed:
            self._closed = True
            self._on_close(self)
            self._put(None)

    def __aiter__(self) -> SampleStream:
        return self

    async def __anext__(self) -> EncoderSample:
        if self._kept_fault is not None:
            fault, self._kept_fault = self._kept_fault, None
            raise fault.to_exception()
        item = await self._queue.get()
        if item is None:
            self._queue.put_nowait(None)  # stay ended for later calls
            raise StopAsyncIteration
        if isinstance(item, FaultRecord):
            raise item.to_exception()
        return item

    async def __aenter__(self) -> SampleStream:
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()
