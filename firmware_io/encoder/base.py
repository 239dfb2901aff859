# What the conveyor encoder driver hands to the rest of the system.
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class EncoderSample:
    """One position report.

    t_s:   host timestamp of the frame (python-can's Message.timestamp base: clock.now_s() on the virtual bus,
           the kernel receive time on socketcan).
    count: position in encoder ticks, unwrapped past the measuring range into a continuous count (it falls
           when the belt runs backwards).
    """

    t_s: float
    count: int
