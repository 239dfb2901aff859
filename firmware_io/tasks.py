# Stopping a device's background tasks: cancel them all, then wait for each to finish.
from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Iterable


async def cancel_and_wait(tasks: Iterable[asyncio.Task], *, swallow_errors: bool = False) -> None:
    """Cancel every task, then await each; with swallow_errors a task that died of an error is not re-raised
    (a driver being stopped has already reported its faults)."""
    tasks = list(tasks)
    for task in tasks:
        task.cancel()
    ignored = (asyncio.CancelledError, Exception) if swallow_errors else (asyncio.CancelledError,)
    for task in tasks:
        with contextlib.suppress(*ignored):
            await task
