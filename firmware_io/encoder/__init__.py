"""CiA 406 conveyor encoder over CANopen: framing, driver."""
