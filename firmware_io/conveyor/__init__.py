# The conveyor drive interface (belt speed commands); backends live beside it or under firmware_io.sim.
from firmware_io.conveyor.base import ConveyorDrive, ConveyorError

__all__ = ["ConveyorDrive", "ConveyorError"]
