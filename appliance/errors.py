# Exception family of the appliance layer; device errors from firmware_io are converted at the boundary.
from __future__ import annotations


class ApplianceError(Exception):
    """Base of every error the appliance raises on purpose."""


class ScanFileError(ApplianceError):
    """A scan file is missing, malformed or unsafe; the message names the file and the problem."""


class ImagingError(ApplianceError):
    """The imaging chain cannot produce a range image (empty scan, no substrate, bad parameters)."""


class AcquisitionError(ImagingError):
    """Encoder/camera pairing failed (no encoder coverage, clock cannot be tracked)."""


class TemplateError(ApplianceError):
    """A template is missing, corrupt, foreign or of a future format."""


class MatchError(ApplianceError):
    """Matching could not produce a placement (empty hole, empty component)."""


class ProfileError(ApplianceError):
    """A cell or product profile is malformed; the message names file, table and key."""
