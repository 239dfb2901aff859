# The trial's substrate supply: each substrate made ahead in a worker thread from its own seed, off the loop.
"""SubstrateSupply, the feeder's `make_substrate` for a trial.

Making a natural substrate is tens of milliseconds of NumPy (a salad container's lettuce, a bread slice's
crumb), and its truth summaries (the convex hull behind every bounding box, the outline, the moments) are a
hundred more the first time anything asks. The feeder makes its substrate on the event loop that paces the
whole plant and the daemon, so at a time scale of 5 each one stalled the loop for a tenth of a second.

Here substrate k is made from its own generator ([seed, SUPPLY_TAG, k]), AHEAD of them in one worker thread
with their summaries computed there, so the feeder only takes the next finished one. The substrates do not
depend on when they are made, nor on the feeder's own draws (its generator still places them: position and
turn), so a trial gives the same substrates however busy the machine is.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
from collections.abc import Callable

import numpy as np

from firmware_io.sim.plant.cell import Substrate
from firmware_io.sim.plant.items import Item

SUPPLY_TAG = 0x5B57
AHEAD = 2  # substrates made ahead of the feeder: one at the laser's pace is enough, two rides out a stall
# What World and the scoring ask of an item, computed where it is made (Item.release_rasters' list).
SUMMARIES = ("area_mm2", "moments_uv", "major_axis_uv_deg", "ellipse_axes_mm", "outline_uv_mm", "hull_uv_mm",
             "bbox_uv_mm", "edge")


class SupplyError(RuntimeError):
    """The supply was used after close()."""


def finished(item: Item) -> Item:
    """The item with its truth summaries computed (cached on it): nothing asks for them on the loop."""
    for name in SUMMARIES:
        getattr(item, name)
    return item


class SubstrateSupply:
    """make(rng) -> Item | Substrate, called for substrate k = 0, 1, ... with its own generator in a worker
    thread; an instance is the feeder's make_substrate (the feeder's generator it is called with is unused).
    close() when the trial is done (it stops the thread; made substrates not fed are dropped)."""

    def __init__(self, make: Callable[[np.random.Generator], Item | Substrate], seed: int, *,
                 ahead: int = AHEAD) -> None:
        if ahead < 1:
            raise ValueError(f"substrate supply: ahead must be at least 1, got {ahead}")
        self._make = make
        self._seed = int(seed)
        self._pool: cf.ThreadPoolExecutor | None = cf.ThreadPoolExecutor(1, thread_name_prefix="trial-supply")
        self._ahead: collections.deque[cf.Future[Substrate]] = collections.deque()
        self._next = 0
        self.taken = 0
        self.waited = 0  # substrates the feeder had to wait for (made on demand: a stall of the loop)
        for _ in range(ahead):
            self._submit()

    def _submit(self) -> None:
        assert self._pool is not None
        k, self._next = self._next, self._next + 1
        self._ahead.append(self._pool.submit(self._one, k))

    def _one(self, k: int) -> Substrate:
        made = self._make(np.random.default_rng([self._seed, SUPPLY_TAG, k]))
        spec = made if isinstance(made, Substrate) else Substrate(made)
        finished(spec.base)
        for layer in spec.layers:
            finished(layer.item)
        return spec

    def __call__(self, rng: np.random.Generator | None = None) -> Substrate:
        if self._pool is None:
            raise SupplyError("substrate supply: used after close()")
        fut = self._ahead.popleft()
        self._submit()
        if not fut.done():
            self.waited += 1
        self.taken += 1
        return fut.result()

    def close(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            for fut in self._ahead:
                fut.cancel()
            pool.shutdown(wait=True)
            self._ahead.clear()

    def __enter__(self) -> SubstrateSupply:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
