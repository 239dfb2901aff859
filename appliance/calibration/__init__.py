# Calibration of the cell: conveyor -> robot transform from targets, its file, and the procedures that run it.
from appliance.calibration.fit import Calibration, CalibrationError, RigidPart, fit, umeyama
from appliance.calibration.store import CalibrationStore, read_calibration_file

__all__ = ["Calibration", "CalibrationError", "CalibrationStore", "RigidPart", "fit", "read_calibration_file",
           "umeyama"]
