"""Models of how PX4's EKF2 and ArduPilot's EKF3 treat an external-vision yaw, rule by rule as
their sources have it (each rule names the file and function it comes from). They stand behind the
fake autopilot (:mod:`skynav.hil.fake_autopilot`), so that the MAVLink tests meet the autopilots'
real start conditions, timeouts, reset handling, innovation gates and ground clamps.

Each is a one-state model (the yaw and its variance), not an EKF: the yaw is propagated with the
vehicle's yaw rate plus the autopilot gyro's uncorrected bias, its variance grows with a gyro
noise, and each message is judged by the control logic of the profile's estimator.
"""

from .ardupilot_ekf3 import Ekf3YawModel
from .common import YawOutcome
from .px4_ekf2 import Ekf2YawModel

__all__ = ["Ekf2YawModel", "Ekf3YawModel", "YawOutcome"]
