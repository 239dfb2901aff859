# Shared helpers of the encoder tests.
from __future__ import annotations

import asyncio
import time

from firmware_io.encoder.base import EncoderSample
from firmware_io.errors import EncoderFault


async def collect(stream, duration_s: float) -> tuple[list[EncoderSample], list[EncoderFault]]:
    """Samples and faults (in stream order) for duration_s; the stream is re-entered after each fault."""
    samples: list[EncoderSample] = []
    faults: list[EncoderFault] = []
    deadline = time.monotonic() + duration_s
    while (remaining := deadline - time.monotonic()) > 0:
        try:
            samples.append(await asyncio.wait_for(stream.__anext__(), remaining))
        except TimeoutError:
            break
        except EncoderFault as fault:
            faults.append(fault)
    return samples, faults
