# The shared belt and world as the devices of a station further down the line see them.
"""A line of stations shares one belt and what lies on it. Each station's devices (its laser, its arm, its
reject gate) measure the belt from their own station: the laser of a station ``offset_mm`` downstream of the
first falls on the belt-fixed points with x_b = p(t) - offset_mm, where p(t) is the belt position at the
first station's laser (firmware_io.sim.plant.ranger_optics). A :class:`StationBelt` is that view of the belt,
a :class:`StationWorld` that view of the world: every item, placement and removal is the shared world's, in
the shared belt frame; only "where is this station's laser on the belt now" differs. The devices built on a
view (SimRanger, SimRobot, SimRejectGate) need no change: they see the belt passing their own station.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from firmware_io.sim.plant.belt import Belt
from firmware_io.sim.plant.world import World


class StationBelt:
    """`belt` as seen from a station `offset_mm` downstream of the first (position_mm shifted; the rest is
    the belt's own: speed, its drive)."""

    def __init__(self, belt: Belt, offset_mm: float) -> None:
        if not np.isfinite(offset_mm) or offset_mm < 0:
            raise ValueError(f"a station's offset along the line must be finite and >= 0 mm, got {offset_mm}")
        self.belt = belt
        self.offset_mm = float(offset_mm)

    def position_mm(self, t_s: float | np.ndarray) -> float | np.ndarray:
        return self.belt.position_mm(t_s) - self.offset_mm

    def __getattr__(self, name: str) -> Any:
        return getattr(self.belt, name)


class StationWorld:
    """`world` as seen from a station `offset_mm` downstream of the first: its belt is a StationBelt; items,
    rendering and changes are the shared world's."""

    def __init__(self, world: World, offset_mm: float) -> None:
        self.world = world
        self.belt = StationBelt(world.belt, offset_mm)

    @property
    def offset_mm(self) -> float:
        return self.belt.offset_mm

    def __getattr__(self, name: str) -> Any:
        return getattr(self.world, name)
