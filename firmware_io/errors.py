# Exception family of the device layer (python-can style): foreign errors are wrapped with `raise ... from`.
from __future__ import annotations


class DeviceError(Exception):
    """Base of every device-layer error."""


class DeviceInitError(DeviceError):
    """A device could not be opened or configured."""


class DeviceOperationError(DeviceError):
    """A device failed while in use (lost link, dead reader, protocol fault)."""


class DeviceTimeoutError(DeviceOperationError, TimeoutError):
    """A device did not answer in time."""


class FrameError(DeviceError):
    """A frame on a wire could not be decoded (bad length, CRC, unexpected content)."""


class EncoderFault(DeviceOperationError):
    """The conveyor encoder is stale, reset or silent; positions can no longer be trusted."""


class CameraError(DeviceOperationError):
    """The range camera stream failed or delivered malformed data."""
