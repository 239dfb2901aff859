# Robot motion: pick-and-place jobs in belt coordinates and the time-bounded queue that feeds the arm.
from appliance.motion.jobs import JobError, PickPlaceJob, deadline_s, job_for, reach_u_max_mm
from appliance.motion.queue import MotionQueue, MotionQueueClosed, MotionStats, PickAhead

__all__ = ["JobError", "MotionQueue", "MotionQueueClosed", "MotionStats", "PickAhead", "PickPlaceJob",
           "deadline_s", "job_for", "reach_u_max_mm"]
